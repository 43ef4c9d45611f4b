"""Point pairs plus point-to-line matches (thirteenth session, branch conv13):
:func:`refpose_cv.pnp_weighted.refine_point_line_lm` and ``EstimatorConfig.silhouette_normal``."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from refpose_cv import EstimatorConfig
from refpose_cv.errors import InputError
from refpose_cv.geometry import make_pose, project_points, rotation_angle_deg
from refpose_cv.pnp_weighted import refine_point_line_lm
from refpose_cv.pnp_weighted import refine_weighted_lm

K = np.array([[1200.0, 0.0, 128.0], [0.0, 1200.0, 128.0], [0.0, 0.0, 1.0]])


def _scene(rng):
    """A pose, 400 flow points inside a 80 x 50 x 30 mm box and 100 silhouette points on a ring around it, with the
    ring's outward image normals."""
    T = make_pose(cv2.Rodrigues(np.array([0.4, -0.3, 0.2]))[0], np.array([5.0, -8.0, 600.0]))
    flow_obj = rng.uniform([-40, -25, -15], [40, 25, 15], (400, 3))
    a = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    sil_obj = np.stack([45 * np.cos(a), 30 * np.sin(a), 15 * np.sign(np.sin(3 * a))], 1)
    centre = project_points(np.zeros((1, 3)), T, K)[0]
    uv = project_points(sil_obj, T, K)
    normals = (uv - centre) / np.linalg.norm(uv - centre, axis=1, keepdims=True)
    return T, flow_obj, sil_obj, uv, normals


def test_exact_matches_give_the_pose_back():
    """Exact correspondences, a start 2 deg and 5 mm off: the pose itself (point pairs and lines together, and lines
    with a few point pairs)."""
    rng = np.random.default_rng(0)
    T, flow_obj, sil_obj, sil_uv, normals = _scene(rng)
    start_R = cv2.Rodrigues(np.array([0.02, -0.02, 0.01]))[0] @ T[:3, :3]
    for n_flow in (400, 6):
        points = (flow_obj[:n_flow], project_points(flow_obj[:n_flow], T, K), np.ones(n_flow))
        lines = (sil_obj, sil_uv, normals, np.full(len(sil_obj), 20.0))
        R, t = refine_point_line_lm(points, lines, K, start_R, T[:3, 3] + [3.0, -2.0, 5.0])
        assert rotation_angle_deg(R, T[:3, :3]) < 1e-4 and np.linalg.norm(t - T[:3, 3]) < 1e-5


def test_lines_ignore_what_is_moved_along_them():
    """The flow biased by 1 px in u, the silhouette's targets moved along the contour by that bias (the slide):
    as point pairs of 5x the flow's weight they hold that bias (the silhouette ~0.27 px off its true place); along their normals
    only, their targets slid or not give the same pose, and one about half as far off (0.14 px)."""
    rng = np.random.default_rng(1)
    T, flow_obj, sil_obj, sil_uv, normals = _scene(rng)
    bias = np.array([1.0, 0.0])
    flow_uv = project_points(flow_obj, T, K) + bias
    tangents = np.stack([-normals[:, 1], normals[:, 0]], 1)
    slid = sil_uv + (tangents @ bias)[:, None] * tangents
    w_sil = np.full(len(sil_obj), 5.0 * len(flow_obj) / len(sil_obj))
    R0, t0 = T[:3, :3], T[:3, 3]
    Rp, tp = refine_weighted_lm(np.vstack([flow_obj, sil_obj]), np.vstack([flow_uv, slid]),
                                np.concatenate([np.ones(len(flow_obj)), w_sil]), K, R0, t0)
    points = (flow_obj, flow_uv, np.ones(len(flow_obj)))
    Rl, tl = refine_point_line_lm(points, (sil_obj, slid, normals, w_sil), K, R0, t0)
    Rs, ts = refine_point_line_lm(points, (sil_obj, sil_uv, normals, w_sil), K, R0, t0)
    assert np.allclose(tl, ts, atol=1e-6) and rotation_angle_deg(Rl, Rs) < 1e-4
    shift = lambda R, t: np.abs(project_points(sil_obj, make_pose(R, t), K) - sil_uv).mean()  # noqa: E731
    assert shift(Rp, tp) > 0.2
    assert shift(Rl, tl) < 0.6 * shift(Rp, tp), (shift(Rl, tl), shift(Rp, tp))


def test_silhouette_normal_field():
    with pytest.raises(InputError, match="silhouette_normal"):
        EstimatorConfig(silhouette_normal="all")
    c = EstimatorConfig(silhouette_normal="mask")
    assert c.refine_params(with_mask=True).silhouette_normal and not c.refine_params(with_mask=False).silhouette_normal
    assert not c.estimated_mask_refine_params().silhouette_normal
    assert c.hypothesis_refine_params(c.refine_params(with_mask=True)).silhouette_normal
    assert EstimatorConfig().refine_params(with_mask=True).silhouette_normal  # "mask", the default
    assert not EstimatorConfig(silhouette_normal="off").refine_params(with_mask=True).silhouette_normal


def test_refinement_finishes_on_the_lines(renderer, box_mesh):
    """One refinement iteration from the true pose of a synthetic query with its mask: ``silhouette_normal`` changes
    the pose (the LM on the lines runs), without a mask it changes nothing."""
    from helpers import synthetic_query
    from refpose_cv.crop import ImageQuery
    from refpose_cv.flow import FlowEstimator
    from refpose_cv.refine import RefineState, refine_classical

    img, K_img, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(3))
    poses = {}
    for mode in ("off", "mask"):
        for m in (mask, None):
            params = EstimatorConfig(silhouette_normal=mode).refine_params(with_mask=m is not None)
            out = refine_classical(ImageQuery(img, K_img, m), RefineState(T), box_mesh, renderer, FlowEstimator(),
                                   params, iterations=1, rng=np.random.default_rng(0))
            assert out.iterations == 1
            poses[mode, m is None] = out.cam_from_obj
    assert not np.array_equal(poses["off", False], poses["mask", False])
    assert np.array_equal(poses["off", True], poses["mask", True])
