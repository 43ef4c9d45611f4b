"""BOP pose errors and symmetries against values computed by the BOP toolkit itself."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from refpose_cv.bop.pose_error import (
    add, adi, depth_to_dist, mspd, mssd, re, sphere_projections_overlap, te, VsdParams, vsd, vsd_render,
)
from refpose_cv.bop.symmetry import get_symmetry_transformations
from refpose_cv.errors import InputError, InputTypeError
from refpose_cv.geometry import make_pose

VECTORS = Path(__file__).resolve().parents[1] / ".." / "shared" / "testvectors"
needs_vectors = pytest.mark.skipif(
    not VECTORS.is_dir(), reason=f"BOP toolkit test vectors not found at {VECTORS.resolve()}"
)
RTOL = 1e-6
ATOL_ZERO = 1e-6  # for expected values of exactly 0 (symmetric twins)


def _close(got, expected):
    return got == pytest.approx(expected, rel=RTOL, abs=ATOL_ZERO if expected == 0 else 0.0)


@pytest.fixture(scope="module")
def pose_vectors():
    with open(VECTORS / "bop_pose_errors.json") as f:
        return json.load(f)


def _case_ids():
    path = VECTORS / "bop_pose_errors.json"
    if not path.is_file():
        return []
    with open(path) as f:
        return list(range(len(json.load(f)["cases"])))


@needs_vectors
@pytest.mark.parametrize("i", _case_ids())
def test_pose_errors_match_bop_toolkit(pose_vectors, i):
    case = pose_vectors["cases"][i]
    model = pose_vectors["models"][case["model"]]
    K = np.array(pose_vectors["K"]).reshape(3, 3)
    pts = np.array(model["points"])
    syms = get_symmetry_transformations(model["model_info"], max_sym_disc_step=0.01)
    R_e, t_e = np.array(case["R_est"]).reshape(3, 3), np.array(case["t_est"])
    R_g, t_g = np.array(case["R_gt"]).reshape(3, 3), np.array(case["t_gt"])
    got = {
        "mssd": mssd(R_e, t_e, R_g, t_g, pts, syms),
        "mspd": mspd(R_e, t_e, R_g, t_g, K, pts, syms),
        "add": add(R_e, t_e, R_g, t_g, pts),
        "adi": adi(R_e, t_e, R_g, t_g, pts),
        "re_deg": re(R_e, R_g),
        "te_mm": te(t_e, t_g),
    }
    for name, value in got.items():
        assert _close(value, case[name]), f"case {i} ({case['model']}) {name}: {value} != {case[name]}"


@needs_vectors
@pytest.mark.parametrize("i", range(4))
def test_vsd_matches_bop_toolkit(i):
    z = np.load(VECTORS / "bop_vsd.npz")
    params = VsdParams(delta=float(z["delta"]), taus=z["taus"], normalized_by_diameter=True, cost_type="step")
    got = vsd(z[f"case{i}_depth_est"], z[f"case{i}_depth_gt"], z[f"case{i}_depth_test"], z["K"], params,
              diameter=float(z["diameter"]))
    assert got.shape == z[f"case{i}_vsd"].shape
    np.testing.assert_allclose(got, z[f"case{i}_vsd"], rtol=RTOL, atol=0)


# -- symmetries ------------------------------------------------------------------------------
def test_symmetries_identity_only():
    R, t = get_symmetry_transformations({"diameter": 10.0})
    assert R.shape == (1, 3, 3) and t.shape == (1, 3)
    np.testing.assert_array_equal(R[0], np.eye(3))
    np.testing.assert_array_equal(t[0], 0)


def test_symmetries_discrete_and_continuous_counts_and_order():
    flip = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 5.0, 0, 0, 0, 1]
    info = {"symmetries_discrete": [flip], "symmetries_continuous": [{"axis": [0, 0, 2], "offset": [1.0, 2.0, 0]}]}
    R, t = get_symmetry_transformations(info, max_sym_disc_step=0.01)
    n = int(np.ceil(np.pi / 0.01))
    assert n == 315 and R.shape == (2 * n, 3, 3) and t.shape == (2 * n, 3)
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-15)  # identity x first continuous step (angle 0)
    np.testing.assert_allclose(t[0], 0, atol=1e-12)
    # Outer loop over the discrete set: entry n is (continuous step 0) o flip = flip.
    np.testing.assert_allclose(R[n], np.reshape(flip, (4, 4))[:3, :3], atol=1e-15)
    np.testing.assert_allclose(t[n], [0, 0, 5.0], atol=1e-12)
    # Step k rotates by k * 2 pi / n about the line through the offset, which stays fixed.
    k = 7
    a = k * 2 * np.pi / n
    np.testing.assert_allclose(R[k], [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(R[k] @ [1.0, 2.0, 0] + t[k], [1.0, 2.0, 0], atol=1e-12)
    for Ri in R:
        np.testing.assert_allclose(Ri @ Ri.T, np.eye(3), atol=1e-12)


def test_symmetries_bad_input():
    with pytest.raises(InputError, match="max_sym_disc_step"):
        get_symmetry_transformations({}, max_sym_disc_step=0)
    with pytest.raises(InputError, match="symmetries_discrete"):
        get_symmetry_transformations({"symmetries_discrete": [[1, 2, 3]]})
    with pytest.raises(InputError, match="axis"):
        get_symmetry_transformations({"symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]})


# -- analytic properties -----------------------------------------------------------------------
def _box_points():
    return np.array([[x, y, z] for x in (-30, 30) for y in (-20, 20) for z in (-10, 10)], dtype=float)


def test_pure_translation_errors_are_the_shift():
    pts = _box_points()
    R = np.eye(3)
    t_gt = np.array([0.0, 0.0, 300.0])
    shift = np.array([3.0, -4.0, 0.0])  # 5 mm
    assert mssd(R, t_gt + shift, R, t_gt, pts) == pytest.approx(5.0)
    assert add(R, t_gt + shift, R, t_gt, pts) == pytest.approx(5.0)
    assert te(t_gt + shift, t_gt) == pytest.approx(5.0)
    assert re(R, R) == 0.0
    K = np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]])
    # Lateral shift at depth Z moves every projection by f * 5 / Z; the nearest vertices (Z = 290) move most.
    assert mspd(R, t_gt + shift, R, t_gt, K, pts) == pytest.approx(400.0 * 5.0 / 290.0)
    # t given as (3, 1) columns is accepted too.
    assert mssd(R, (t_gt + shift)[:, None], R, t_gt[:, None], pts) == pytest.approx(5.0)


def test_symmetric_twin_has_zero_mssd_and_adi():
    pts = _box_points()
    flip_z = np.diag([-1.0, -1.0, 1.0])  # the box maps onto itself under a half-turn about z
    flip_4x4 = np.eye(4)
    flip_4x4[:3, :3] = flip_z
    syms = get_symmetry_transformations({"symmetries_discrete": [flip_4x4.ravel().tolist()]})
    t = np.array([10.0, 0.0, 400.0])
    assert mssd(flip_z, t, np.eye(3), t, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert adi(flip_z, t, np.eye(3), t, pts) == pytest.approx(0.0, abs=1e-9)
    assert mssd(flip_z, t, np.eye(3), t, pts) > 10  # without the symmetry it is a large error
    assert re(flip_z, np.eye(3)) == pytest.approx(180.0)


def test_vsd_identical_and_disjoint():
    K = np.array([[100.0, 0, 20], [0, 100.0, 15], [0, 0, 1]])
    d = np.zeros((30, 40), np.float32)
    d[5:15, 5:15] = 500.0
    taus = VsdParams(delta=15, taus=[0.05, 0.2])
    np.testing.assert_array_equal(vsd(d, d, d, K, taus, diameter=100.0), [0.0, 0.0])
    other = np.roll(d, 20, axis=1)
    np.testing.assert_array_equal(vsd(other, d, d, K, taus, diameter=100.0), [1.0, 1.0])
    empty = np.zeros_like(d)
    np.testing.assert_array_equal(vsd(empty, empty, d, K, taus, diameter=100.0), [1.0, 1.0])
    # A 10 mm offset in depth fails tau = 0.05 (5 mm) and passes tau = 0.2 (20 mm).
    np.testing.assert_array_equal(vsd(d + 10 * (d > 0), d, np.zeros_like(d), K, taus, diameter=100.0),
                                  [1.0, 0.0])


def test_vsd_bad_input():
    K = np.eye(3)
    d = np.zeros((4, 4), np.float32)
    params = VsdParams(delta=15, taus=[0.1])
    with pytest.raises(InputError, match="diameter"):
        vsd(d, d, d, K, params)
    with pytest.raises(InputError, match="shape"):
        vsd(d, d, np.zeros((3, 4)), K, params, diameter=1.0)
    with pytest.raises(InputError, match="cost_type"):
        VsdParams(delta=15, taus=[0.1], cost_type="linear")
    with pytest.raises(InputError, match="taus"):
        VsdParams(delta=15, taus=[])
    with pytest.raises(InputError, match="delta"):
        VsdParams(delta=-1.0, taus=[0.1])
    with pytest.raises(InputTypeError, match="params"):
        vsd(d, d, d, K, {"delta": 15, "taus": [0.1]}, diameter=1.0)


def test_depth_to_dist():
    K = np.array([[100.0, 0, 1], [0, 100.0, 1], [0, 0, 1]])
    d = np.full((3, 3), 200.0, np.float32)
    dist = depth_to_dist(d, K)
    assert dist.dtype == np.float64
    assert dist[1, 1] == pytest.approx(200.0)
    assert dist[0, 0] == pytest.approx(200.0 * np.sqrt(1 + 2 * 0.01 ** 2))


def test_sphere_projections_overlap():
    assert sphere_projections_overlap(50.0, [0, 0, 500], [10, 0, 500])
    assert not sphere_projections_overlap(50.0, [0, 0, 500], [200, 0, 500])
    assert not sphere_projections_overlap(50.0, [0, 0, 0], [0, 0, 500])


def test_metric_input_errors():
    pts = _box_points()
    with pytest.raises(InputError, match="R_est"):
        mssd(np.eye(2), np.zeros(3), np.eye(3), np.zeros(3), pts)
    with pytest.raises(InputError, match="pts"):
        add(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros((0, 3)))


def test_vsd_render_of_gt_is_zero():
    renderer_mod = pytest.importorskip("refpose_cv.render")
    import trimesh

    from refpose_cv.mesh import mesh_from_arrays

    box = trimesh.creation.box(extents=(60, 40, 20))
    mesh = mesh_from_arrays(box.vertices, box.faces)
    K = np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]])
    R, t = np.eye(3), np.array([0.0, 0.0, 400.0])
    try:
        renderer = renderer_mod.Renderer()
    except Exception as exc:  # no EGL on this machine
        pytest.skip(f"no off-screen renderer: {exc}")
    with renderer:
        depth = renderer.render(mesh, np.block([[R, t[:, None]], [0, 0, 0, 1]]), K, (120, 160), color=False).depth
        params = VsdParams(delta=15, taus=[0.05, 0.5])
        e0 = vsd_render((R, t), (R, t), depth, K, mesh, renderer, params)
        e1 = vsd_render(make_pose(R, t + [200.0, 0, 0]), make_pose(R, t), depth, K, mesh, renderer, params)
    np.testing.assert_array_equal(e0, [0.0, 0.0])
    np.testing.assert_array_equal(e1, [1.0, 1.0])


def test_symmetric_search_with_bounds_is_exact():
    # Many points and many symmetries take the bounded search path; it must equal brute force.
    import cv2

    from refpose_cv.bop.pose_error import _gt_sym_poses, _max_sq_dist, _project_cam

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(3000, 3)) * [40.0, 40.0, 15.0]
    syms = get_symmetry_transformations({
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
        "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]],
    })
    assert len(syms[0]) == 630
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    for _ in range(3):
        R_e, _ = cv2.Rodrigues(rng.normal(size=3) * 0.5)
        R_g, _ = cv2.Rodrigues(rng.normal(size=3) * 0.5)
        t_e, t_g = np.array([0, 0, 700.0]) + rng.normal(size=3) * 10, np.array([0, 0, 700.0])
        R, t = _gt_sym_poses(R_g, t_g, *syms)
        x_est = pts @ R_e.T + t_e
        brute = np.sqrt(_max_sq_dist(x_est, pts, R, t, None).min())
        brute_px = np.sqrt(_max_sq_dist(_project_cam(x_est, K), pts, R, t, K).min())
        assert mssd(R_e, t_e, R_g, t_g, pts, syms) == brute
        assert mspd(R_e, t_e, R_g, t_g, K, pts, syms) == brute_px
