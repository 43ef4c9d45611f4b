"""Issue 8, item 8: the mesh diameter in bounded memory, exact on ordinary shapes, and within 0.1 % always."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from refpose_cv.mesh import _diameter, _directions

ROOT = Path(__file__).resolve().parents[1]


def _brute(p: np.ndarray) -> float:
    best = 0.0
    for i in range(0, len(p), 256):
        best = max(best, float(np.linalg.norm(p[i:i + 256, None] - p[None], axis=2).max()))
    return best


def test_directions_cover_the_sphere_within_the_stated_radius():
    U, theta = _directions(5)
    assert 1.0 - np.cos(theta) < 1e-3  # the fallback's tolerance: 0.1 %
    d = np.random.default_rng(0).normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    nearest = np.arccos(np.clip(np.abs(d @ U.T).max(axis=1), -1, 1))
    assert nearest.max() <= theta + 1e-12


@pytest.mark.parametrize("kind", ["blob", "shell", "grid", "needle"])
def test_diameter_equals_brute_force_on_random_point_sets(kind):
    rng = np.random.default_rng(len(kind))
    n = 3000
    if kind == "blob":
        p = rng.normal(size=(n, 3)) * [50, 20, 5]
    elif kind == "shell":  # every point on the hull
        p = rng.normal(size=(n, 3))
        p = p / np.linalg.norm(p, axis=1, keepdims=True) * [40, 39.99, 39.98]
    elif kind == "grid":  # many ties and duplicates
        p = rng.integers(0, 5, size=(n, 3)).astype(float) * 10.0
    else:
        p = rng.normal(size=(n, 3)) * [0.01, 0.01, 300.0]
    assert _diameter(p) == pytest.approx(_brute(p), rel=1e-12)


_CHILD = textwrap.dedent("""
    import json, resource, sys, time, tracemalloc
    import numpy as np, trimesh
    resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))  # the old O(V^2) blocks needed 4 GB and more
    sys.path.insert(0, sys.argv[1])
    from refpose_cv.mesh import _diameter
    ico = trimesh.creation.icosphere(subdivisions=int(sys.argv[2]))
    v = np.array(ico.vertices, dtype=np.float64)
    a = v[0] / np.linalg.norm(v[0])  # rotate vertex 0 (and its antipode) onto +x: the major axis
    k = np.cross(a, [1.0, 0, 0]); s = np.linalg.norm(k); c = a[0]; k = k / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + s * Kx + (1 - c) * Kx @ Kx
    v = (v @ R.T) * json.loads(sys.argv[3])
    tracemalloc.start()
    t = time.perf_counter()
    d = _diameter(v)
    out = dict(d=d, seconds=time.perf_counter() - t, peak_mb=tracemalloc.get_traced_memory()[1] / 2**20,
               faces=len(ico.faces), sub=_diameter(v[::61]), brute_input=v[::61].tolist())
    print(json.dumps(out))
""")


def _run_child(subdivisions: int, axes) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT), str(subdivisions), json.dumps(axes)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)


def test_200k_face_mesh_all_on_its_hull_in_bounded_memory():
    """327,680 faces, every vertex on the convex hull (an ellipsoid): exact, and under 400 MB of arrays
    (the O(V^2) version asked for 4 GB blocks and, with the 3 GB address-space limit, fails)."""
    r = _run_child(7, [60.0, 45.0, 30.0])
    assert r["faces"] == 327680
    assert r["d"] == pytest.approx(120.0, rel=1e-12)  # the major axis, 2 x 60 mm
    sub = np.array(r["brute_input"])
    assert r["sub"] == pytest.approx(_brute(sub), rel=1e-12)  # brute force on a 1/61 subsample
    assert r["d"] >= r["sub"]
    assert r["peak_mb"] < 400, r


def test_sphere_worst_case_is_within_the_stated_tolerance():
    """All vertices on a sphere: every direction has a band, the bounded estimate is returned, 0.03 % at most."""
    r = _run_child(6, [50.0, 50.0, 50.0])
    assert 100.0 * (1 - 3e-4) <= r["d"] <= 100.0 + 1e-9
    assert r["peak_mb"] < 400, r
