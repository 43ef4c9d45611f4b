"""Helpers shared by the tests (importable: ``from helpers import ...``): a procedural mesh, random
rotations and a synthetic query with a known pose. The fixtures built on them are in ``conftest.py``."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from refpose_cv.geometry import make_pose
from refpose_cv.mesh import mesh_from_arrays

__all__ = ["SHARED", "ROOT", "textured_box", "box_with_a_red_top", "random_rotation", "synthetic_query", "spawn_bop_estimate",
           "wait_for_journal"]

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def textured_box(size=(80.0, 50.0, 30.0), *, seed=0):
    """An asymmetric box (mm): its shape has symmetries, its colours do not (the pose is unique)."""
    import trimesh

    box = trimesh.creation.box(extents=size)
    box = box.subdivide().subdivide().subdivide()
    rng = np.random.default_rng(seed)
    v = np.asarray(box.vertices)
    # Smooth colour blobs at random places, a gradient along x and phase-shifted stripes: no
    # rotation of the box maps the colouring onto itself.
    centres = rng.uniform(-40, 40, (12, 3))
    cols = rng.uniform(0.1, 1.0, (12, 3))
    w = np.exp(-((v[:, None, :] - centres[None]) ** 2).sum(-1) / (2 * 15.0**2))
    blobs = (w @ cols) / np.maximum(w.sum(1, keepdims=True), 1e-6)
    ramp = ((v[:, 0:1] - v[:, 0].min()) / np.ptp(v[:, 0])) * np.array([[0.9, 0.2, -0.5]])
    stripes = (np.sin(v[:, :1] / 6.0 + 1.3) * np.cos(v[:, 1:2] / 5.0 + 0.4) > 0.3) * 0.35
    c = 0.5 * blobs + 0.4 * ramp + stripes + 0.1
    return mesh_from_arrays(v, box.faces, vertex_colors=np.clip(c, 0, 1), name="box")


def box_with_a_red_top():
    """A (60, 80, 100) mm procedural box whose +z face is red, the rest gray (vertex colours): its shape has the
    three half turns, its appearance only the half turn about z."""
    from refpose_cv.synth.procedural import procedural_object

    obj = procedural_object(5, shape="box", appearance="uniform")
    v = obj.mesh.vertices * (np.array([60.0, 80.0, 100.0]) / np.ptp(obj.mesh.vertices, axis=0))
    colors = np.full((len(v), 3), 0.6, dtype=np.float32)
    colors[v[:, 2] > v[:, 2].max() - 1e-6] = (0.9, 0.1, 0.1)
    return mesh_from_arrays(v, obj.mesh.faces, vertex_colors=colors)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def synthetic_query(renderer, mesh, rng, *, size=(480, 640), K=None):
    """(image uint8 BGR, K, cam_from_obj, mask) of ``mesh`` at a random pose over a textured background."""
    from skimage import data

    K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]]) if K is None else K
    R = random_rotation(rng)
    t = np.array([rng.uniform(-50, 50), rng.uniform(-40, 40), rng.uniform(450, 650)])
    T = make_pose(R, t)
    o = renderer.render(mesh, T, K, size)
    bg = cv2.resize(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR), (size[1], size[0]))
    img = np.where(o.mask[..., None], o.rgb, bg).astype(np.uint8)
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    return img, K, T, o.mask


def centre_distance(pose, mesh):
    """Distance (mm) of the object's centre from the camera at ``pose``."""
    return float(np.linalg.norm(pose[:3, :3] @ mesh.center + pose[:3, 3]))


def moved_along_ray(pose, mesh, factor):
    """``pose`` with the object's centre moved along its viewing ray to ``factor`` times its distance."""
    out = pose.copy()
    out[:3, 3] += (factor - 1.0) * (pose[:3, :3] @ mesh.center + pose[:3, 3])
    return out


def spawn_bop_estimate(ds, out, cache, *args) -> subprocess.Popen:
    """``refpose bop estimate DS --out OUT --cache CACHE ARGS...`` of this checkout, in its own process."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "cli", "bop", "estimate", str(ds), "--out", str(out), "--cache",
                             str(cache), *args], cwd=str(ROOT), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_journal(proc, journal: Path, n: int, timeout: float = 240.0) -> None:
    """Wait until ``n`` images are journalled (the journal's first line holds the settings)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if journal.is_file() and len(journal.read_text().splitlines()) >= n + 1:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError("the run did not journal its images in time")
