"""Flow methods (issue 9 item 4): the choice is validated, each method recovers a known motion under a lighting
change, the SQPnP RANSAC path recovers a pose, and the refinement's early stop neither misses nor jumps the gun."""

import cv2
import numpy as np
import pytest

from refpose_cv import EstimatorConfig
from refpose_cv.errors import InputError
from refpose_cv.flow import FLOW_METHODS, FlowEstimator, warp_geometry
from refpose_cv.geometry import make_pose, rotation_angle_deg
from refpose_cv.photometric import local_normalize
from refpose_cv.pnp import RansacParams, solve_pnp
from refpose_cv.refine import RefineState, _is_converged, refine_classical
from refpose_cv.crop import ImageQuery

from helpers import random_rotation

SHIFT = (3.3, -2.1)
"""Known motion of the synthetic pair, pixels (dx, dy)."""

TOLERANCE_PX = {"dis": 0.6, "dis_var": 0.6, "deepflow": 0.4, "deepflow_half": 0.6}
"""Median end-point error allowed per method on the pair below (measured 0.1-0.3 px for all; DIS fast is the
coarsest)."""


def _texture(rng, size=320):
    """A smooth random texture (uint8 (size, size)): noise blurred at three scales."""
    img = sum(cv2.GaussianBlur(rng.normal(size=(size, size)).astype(np.float32), (0, 0), s) * s for s in (1.5, 4, 10))
    img = (img - img.min()) / (img.max() - img.min())
    return (255 * img).astype(np.uint8)


def _pair(rng):
    """(a, b, true flow a -> b (256, 256, 2)): ``b`` is ``a`` moved by SHIFT, brighter, with a gamma change,
    both locally normalised as the pipeline does before flow."""
    tex = _texture(rng)
    A = np.float32([[1, 0, SHIFT[0]], [0, 1, SHIFT[1]]])
    moved = cv2.warpAffine(tex, A, tex.shape[::-1], flags=cv2.INTER_CUBIC)
    lit = np.clip(255 * (moved / 255.0) ** 0.7 * 1.2 + 20, 0, 255).astype(np.uint8)
    a, b = tex[32:288, 32:288], lit[32:288, 32:288]
    truth = np.broadcast_to(np.float32(SHIFT), (256, 256, 2))
    norm = lambda x: local_normalize(x.astype(np.float32) / 255.0)  # noqa: E731
    return norm(a), norm(b), truth


@pytest.mark.parametrize("method", FLOW_METHODS)
def test_each_flow_method_recovers_a_known_shift_under_a_lighting_change(method):
    a, b, truth = _pair(np.random.default_rng(3))
    est = FlowEstimator(preset="fast", method=method)
    f, ok = est.flow_checked(a, b)
    assert f.shape == (256, 256, 2) and f.dtype == np.float32 and ok.dtype == bool
    inner = (slice(24, -24), slice(24, -24))
    epe = np.linalg.norm(f - truth, axis=2)[inner]
    assert np.median(epe) < TOLERANCE_PX[method], f"{method}: median EPE {np.median(epe):.3f} px"
    assert ok[inner].mean() > 0.8, f"{method}: only {ok[inner].mean():.2f} pass the forward-backward check"


def test_warp_geometry_follows_the_flow_and_drops_pixels_outside():
    """G carried along a constant integer flow is G shifted; pixels mapped outside or off the mask are invalid."""
    g = np.random.default_rng(0).normal(size=(40, 50, 3)).astype(np.float32)
    mask = np.ones((40, 50), bool)
    mask[:, 30:] = False
    flow = np.broadcast_to(np.float32([2, 1]), (40, 50, 2))
    out, valid = warp_geometry(g, mask, flow, np.ones((40, 50), bool))
    assert np.array_equal(out[5, 10], g[6, 12]) and valid[5, 10]
    assert not valid[39].any()  # y + 1 is outside
    assert not valid[:, 28:].any() and valid[:39, :28].all()  # x + 2 falls off the mask from column 28
    assert np.all(out[~valid] == 0)


@pytest.mark.parametrize("field", ["flow_method_warp", "flow_method_refine"])
def test_flow_method_choice_is_validated(field):
    assert getattr(EstimatorConfig().with_(**{field: "deepflow"}), field) == "deepflow"
    with pytest.raises(InputError, match=field + r": expected one of 'dis', 'dis_var', 'deepflow'"):
        EstimatorConfig().with_(**{field: "raft"})


def test_other_new_choices_are_validated():
    with pytest.raises(InputError, match="method"):
        FlowEstimator(method="farneback")
    with pytest.raises(InputError, match="refine_pnp"):
        EstimatorConfig(refine_pnp="epnp")
    with pytest.raises(InputError, match="refine_pnp_points"):
        EstimatorConfig(refine_pnp_points=-1)
    with pytest.raises(InputError, match="flow_refine_last_only"):
        EstimatorConfig(flow_refine_last_only="yes")


def test_faster_ransac_options_recover_a_pose_with_outliers():
    rng = np.random.default_rng(5)
    K = np.array([[600.0, 0, 128], [0, 600.0, 128], [0, 0, 1]])
    T = make_pose(random_rotation(rng), np.array([10.0, -5.0, 600.0]))
    obj = rng.uniform(-50, 50, (800, 3))
    cam = obj @ T[:3, :3].T + T[:3, 3]
    img = (cam @ K.T)[:, :2] / cam[:, 2:]
    img[:200] += rng.uniform(-40, 40, (200, 2))  # a quarter are outliers
    start = make_pose(T[:3, :3] @ cv2.Rodrigues(np.array([0.05, 0.0, 0.03]))[0], T[:3, 3] + [5, 0, 20])
    for ransac in (RansacParams(solver="sqpnp"), RansacParams(max_points=100), RansacParams(solver="sqpnp", max_points=100)):
        res = solve_pnp(img, obj, K, initial=start, rng=rng, ransac=ransac)
        assert res.success, ransac
        assert rotation_angle_deg(res.cam_from_obj[:3, :3], T[:3, :3]) < 0.1, ransac
        assert np.linalg.norm(res.cam_from_obj[:3, 3] - T[:3, 3]) < 0.5, ransac
        assert 0.7 < res.inlier_ratio < 0.8, ransac  # counted on all 800, not on the RANSAC subset


def test_convergence_rule_on_constructed_updates():
    """The rule stops on an update below both thresholds, and not when either is above."""
    params = EstimatorConfig().refine_params(with_mask=True)  # 0.1 deg, 0.1 % of the distance
    pose = make_pose(np.eye(3), np.array([0.0, 0.0, 500.0]))
    tiny = make_pose(cv2.Rodrigues(np.array([0.0, np.radians(0.05), 0.0]))[0], np.array([0.0, 0.2, 500.0]))
    turned = make_pose(cv2.Rodrigues(np.array([0.0, np.radians(0.3), 0.0]))[0], np.array([0.0, 0.2, 500.0]))
    moved = make_pose(tiny[:3, :3], np.array([0.0, 1.0, 500.0]))  # 0.2 % of the distance
    assert _is_converged(pose, tiny, params)
    assert not _is_converged(pose, turned, params)
    assert not _is_converged(pose, moved, params)


def test_refinement_stops_at_the_truth_and_not_before_it_gets_there(renderer, box_mesh):
    """From the true pose the first update is below the thresholds: refinement stops early. From 6 degrees off,
    it does not stop after the first update, and ends closer to the truth."""
    from helpers import synthetic_query

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(21))
    params = EstimatorConfig(converge_deg=0.3, converge_rel=0.003).refine_params(with_mask=True)
    query = ImageQuery(img, K, mask)
    flow = FlowEstimator(preset="medium")
    at_truth = refine_classical(query, RefineState(T), box_mesh, renderer, flow, params, iterations=5, rng=np.random.default_rng(0))
    assert at_truth.converged and at_truth.iterations < 5
    off = make_pose(T[:3, :3] @ cv2.Rodrigues(np.radians([4.0, -4.0, 2.0]))[0], T[:3, 3] + [4.0, -3.0, 10.0])
    start_err = rotation_angle_deg(off[:3, :3], T[:3, :3])
    one = refine_classical(query, RefineState(off), box_mesh, renderer, flow, params, iterations=1, rng=np.random.default_rng(0))
    assert not one.converged
    full = refine_classical(query, RefineState(off), box_mesh, renderer, flow, params, iterations=5, rng=np.random.default_rng(0))
    assert full.iterations >= 2
    assert rotation_angle_deg(full.cam_from_obj[:3, :3], T[:3, :3]) < min(1.0, start_err / 3)


def test_sqpnp_on_a_degenerate_sample_falls_back_instead_of_raising():
    """OpenCV's SQPnP asserts on points with (almost) no spread; solve_pnp then uses the iterative solver."""
    K = np.array([[600.0, 0, 128], [0, 600.0, 128], [0, 0, 1]])
    obj = np.random.default_rng(0).normal(0, 1e-6, (50, 3))
    img = 128.0 + np.random.default_rng(1).normal(0, 0.1, (50, 2))
    with pytest.raises(cv2.error):
        cv2.solvePnPRansac(obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP)
    start = make_pose(np.eye(3), np.array([0.0, 0.0, 500.0]))
    res = solve_pnp(img, obj, K, initial=start, rng=0, ransac=RansacParams(solver="sqpnp"))
    assert res.cam_from_obj is None or np.all(np.isfinite(res.cam_from_obj))
