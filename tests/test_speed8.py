"""Speed, eighth session: refinement's PnP on unique correspondences with a weight each
(:mod:`refpose_cv.pnp_weighted`) against the repeated points' ``cv2`` solve, on synthetic correspondences with
a known pose."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from refpose_cv import EstimatorConfig
from refpose_cv.errors import RefPoseError
from refpose_cv.geometry import make_pose, project_points, rotation_angle_deg, rvec_tvec_from_pose, \
    pose_from_rvec_tvec
from refpose_cv.pnp import RansacParams, solve_pnp
from refpose_cv.pnp_weighted import KERNELS, ransac_iterations_needed, refine_weighted_lm, solve_pnp_weighted
from refpose_cv.refine import _add_contour, _contour_weights

from helpers import random_rotation

K = np.array([[600.0, 0.0, 128.0], [0.0, 610.0, 120.0], [0.0, 0.0, 1.0]])


def _problem(rng, n=600, outliers=0.3, noise=0.4):
    """(true pose, object points (n, 3) mm, image points (n, 2) px, outlier mask): a 150 mm object at 700 mm."""
    pose = make_pose(random_rotation(rng), [15.0, -10.0, 700.0])
    obj = rng.uniform(-75.0, 75.0, (n, 3))
    img = project_points(obj, pose, K) + rng.normal(0.0, noise, (n, 2))
    bad = rng.random(n) < outliers
    img[bad] = rng.uniform(0.0, 256.0, (int(bad.sum()), 2))
    return pose, obj, img, bad


def _near(pose, rng, deg=3.0, mm=10.0):
    """``pose`` moved by a rotation of ``deg`` about a random axis and a translation of ``mm``."""
    axis = rng.normal(size=3)
    R = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.deg2rad(deg))[0] @ pose[:3, :3]
    d = rng.normal(size=3)
    return make_pose(R, pose[:3, 3] + d / np.linalg.norm(d) * mm)


def _errors(a, b):
    return rotation_angle_deg(a[:3, :3], b[:3, :3]), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def test_weighted_lm_has_the_minimum_of_the_repeated_points_lm():
    """With integer weights, the weighted LM from a start 3 degrees off ends where OpenCV's LM on the points
    repeated that many times ends (1e-4 degrees, 1e-3 mm), and both are near the truth."""
    rng = np.random.default_rng(3)
    pose, obj, img, _ = _problem(rng, n=400, outliers=0.0, noise=0.5)
    w = rng.integers(1, 6, len(obj)).astype(np.float64)
    start = _near(pose, rng)
    R, t = refine_weighted_lm(obj, img, w, K, start[:3, :3], start[:3, 3])
    rep = np.repeat(np.arange(len(obj)), w.astype(int))
    rvec, tvec = rvec_tvec_from_pose(start)
    rvec, tvec = cv2.solvePnPRefineLM(obj[rep], img[rep], K, None, rvec, tvec,
                                      criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12))
    d_rot, d_t = _errors(make_pose(R, t), pose_from_rvec_tvec(rvec, tvec))
    assert d_rot < 1e-4 and d_t < 1e-3
    assert _errors(make_pose(R, t), pose)[0] < 0.2


@pytest.mark.parametrize("kernel", KERNELS)
def test_weighted_pnp_recovers_a_known_pose_and_agrees_with_the_repeated_solve(kernel):
    """30 % outliers, integer weights 1-8 on a fifth of the points: the weighted solve and ``solve_pnp`` on the
    repeated points both find the true pose (0.3 degrees, 3 mm) and agree with each other to 0.05 degrees;
    the weighted inlier share matches the repeated one's to 0.01."""
    rng = np.random.default_rng(11)
    for _ in range(3):
        pose, obj, img, bad = _problem(rng)
        w = np.ones(len(obj))
        heavy = rng.random(len(obj)) < 0.2
        w[heavy] = rng.integers(1, 9, int(heavy.sum()))
        start = _near(pose, rng)
        a = solve_pnp_weighted(img, obj, w, K, initial=start, reproj_px=3.0, rng=np.random.default_rng(0),
                               ransac=RansacParams(weighted_kernel=kernel))
        rep = np.repeat(np.arange(len(obj)), w.astype(int))
        b = solve_pnp(img[rep], obj[rep], K, reproj_px=3.0, initial=start, rng=np.random.default_rng(0))
        assert a.success and b.success
        assert _errors(a.cam_from_obj, pose)[0] < 0.3 and _errors(a.cam_from_obj, pose)[1] < 3.0
        assert _errors(a.cam_from_obj, b.cam_from_obj)[0] < 0.05
        assert abs(a.inlier_ratio - b.inlier_ratio) < 0.01
        assert a.n_points == b.n_points == len(rep)


@pytest.mark.parametrize("kernel", KERNELS)
def test_ransac_consensus_counts_weights_not_points(kernel):
    """Two consistent groups: 100 points of weight 10 seen at pose A, 300 of weight 1 at pose B (6 degrees
    apart). By weight A wins (the solve ends within 1 degree of A); with all weights 1 the larger group B wins."""
    rng = np.random.default_rng(5)
    pose_a = make_pose(random_rotation(rng), [0.0, 0.0, 700.0])
    pose_b = _near(pose_a, rng, deg=6.0, mm=0.0)
    obj = rng.uniform(-75.0, 75.0, (400, 3))
    img = np.vstack([project_points(obj[:100], pose_a, K), project_points(obj[100:], pose_b, K)])
    img += rng.normal(0.0, 0.3, img.shape)
    start = _near(pose_a, rng, deg=3.0, mm=0.0)  # between the two
    w = np.r_[np.full(100, 10.0), np.ones(300)]
    ransac = RansacParams(weighted_kernel=kernel)
    by_weight = solve_pnp_weighted(img, obj, w, K, initial=start, rng=1, ransac=ransac)
    by_count = solve_pnp_weighted(img, obj, np.ones(400), K, initial=start, rng=1, ransac=ransac)
    # (B's points near the rotation axis are inliers of A too and pull its LM a little: ends near A, not at it)
    assert _errors(by_weight.cam_from_obj, pose_a)[0] < 1.0 < 4.0 < _errors(by_weight.cam_from_obj, pose_b)[0]
    assert _errors(by_count.cam_from_obj, pose_b)[0] < 1.0 < 4.0 < _errors(by_count.cam_from_obj, pose_a)[0]


def test_the_callers_stream_advances_as_solve_pnps_and_failures_are_values():
    """Both solves take one integer from the caller's generator; too few points (by weight sum) or weights all
    zero fail with a reason instead of raising."""
    rng = np.random.default_rng(2)
    pose, obj, img, _ = _problem(rng, n=200, outliers=0.1)
    g1, g2 = np.random.default_rng(9), np.random.default_rng(9)
    solve_pnp_weighted(img, obj, np.ones(len(obj)), K, initial=pose, rng=g1)
    solve_pnp(img, obj, K, initial=pose, rng=g2)
    assert g1.integers(1 << 30) == g2.integers(1 << 30)
    few = solve_pnp_weighted(img[:8], obj[:8], np.ones(8), K, initial=pose, rng=0)
    assert not few.success and "correspondences" in few.reason
    zero = solve_pnp_weighted(img, obj, np.zeros(len(obj)), K, initial=pose, rng=0)
    assert not zero.success
    with pytest.raises(RefPoseError):
        solve_pnp_weighted(img, obj, np.ones(len(obj)), K, initial=pose, rng=0,
                           ransac=RansacParams(weighted_kernel="p3p"))
    assert ransac_iterations_needed(1.0, 5, 150) == 0 and ransac_iterations_needed(0.0, 5, 150) == 150
    assert ransac_iterations_needed(0.7, 5, 150) == int(round(np.log(0.001) / np.log(1 - 0.7 ** 5)))


class _View:  # what _add_contour / _contour_weights read of a view when the silhouette is given
    pass


def test_contour_weights_are_the_copies_of_add_contour():
    """Repeating every point by its weight gives the multiset of ``_add_contour``'s points; a third
    silhouette array (per-point trust in [0, 1]) scales the silhouette weights."""
    rng = np.random.default_rng(4)
    f_img, f_obj = rng.uniform(0, 256, (90, 2)), rng.uniform(-50, 50, (90, 3))
    c_img, c_obj = rng.uniform(0, 256, (17, 2)), rng.uniform(-50, 50, (17, 3))
    rep_img, rep_obj = _add_contour(_View(), f_img, f_obj, 5.0, (c_img, c_obj))
    w_img, w_obj, w = _contour_weights(_View(), f_img, f_obj, 5.0, (c_img, c_obj))
    assert len(rep_img) == int(w.sum()) and np.all(w[:90] == 1.0)
    idx = np.repeat(np.arange(len(w)), w.astype(int))

    def rows(a, b):
        return sorted(map(tuple, np.hstack([a, b]).round(9)))

    assert rows(w_img[idx], w_obj[idx]) == rows(rep_img, rep_obj)
    trust = rng.uniform(0, 1, 17)
    _, _, w2 = _contour_weights(_View(), f_img, f_obj, 5.0, (c_img, c_obj, trust))
    np.testing.assert_allclose(w2[90:], w[90:] * trust)


def test_config_flag():
    """``refine_pnp_weighted`` reaches the refinement parameters (both query kinds) and must be a bool."""
    cfg = EstimatorConfig(refine_pnp_weighted=True)
    assert cfg.refine_params(with_mask=True).pnp_weighted and cfg.refine_params(with_mask=False).pnp_weighted
    assert not EstimatorConfig().refine_params(with_mask=True).pnp_weighted
    with pytest.raises(RefPoseError):
        EstimatorConfig(refine_pnp_weighted="yes")
    with pytest.raises(RefPoseError):
        EstimatorConfig(refine_pnp_weighted_kernel="p3p")


def test_refinement_with_weighted_pnp_converges_as_with_the_copies(renderer, box_mesh):
    """Real renders and DIS flow, a synthetic photo of the box: five classical refinement iterations from a start
    5 degrees off end under half of it from the truth with the weighted PnP (either kernel), within 0.5 degrees of
    the repeated points' result (the silhouette term on: contour weight 5, as with a given mask)."""
    from refpose_cv.crop import ImageQuery
    from refpose_cv.flow import FlowEstimator
    from refpose_cv.refine import RefineState, refine_classical

    from helpers import synthetic_query

    image, K_q, truth, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(11))
    R = cv2.Rodrigues(np.deg2rad(5.0) * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0))[0]
    start = make_pose(truth[:3, :3] @ R, truth[:3, 3] * np.array([1.0, 1.0, 1.02]))
    query, flow = ImageQuery(image, K_q, mask), FlowEstimator()
    ends = {}
    for weighted, kernel in ((False, "epnp"), (True, "epnp"), (True, "gauss_newton")):
        cfg = EstimatorConfig(refine_pnp_weighted=weighted, refine_pnp_weighted_kernel=kernel)
        params = cfg.refine_params(with_mask=True)
        assert params.contour_weight > 0 and params.pnp_weighted_kernel == kernel
        ends[weighted, kernel] = refine_classical(query, RefineState(start), box_mesh, renderer, flow, params,
                                          iterations=5, rng=np.random.default_rng(0))
    err = {k: rotation_angle_deg(s.cam_from_obj[:3, :3], truth[:3, :3]) for k, s in ends.items()}
    for kernel in KERNELS:
        assert ends[True, kernel].iterations >= 3
        assert err[True, kernel] < 2.5 and abs(err[True, kernel] - err[False, "epnp"]) < 0.5, err
        assert np.linalg.norm(ends[True, kernel].cam_from_obj[:3, 3] - truth[:3, 3]) < 0.01 * truth[2, 3]
