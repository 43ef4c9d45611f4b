"""Appearance agreement tells a pose from its silhouette twin on a textured box."""

import numpy as np

from refpose_cv.appearance import gradient_ncc, pose_appearance
from refpose_cv.geometry import make_pose
from refpose_cv.refine import projected_bbox

from helpers import synthetic_query


def test_the_truth_beats_its_silhouette_twin(renderer, box_mesh):
    """The box turned 180 degrees about its own z axis has the same outline; the texture differs."""
    rng = np.random.default_rng(8)
    wins = 0
    for _ in range(4):
        img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
        twin = T @ make_pose(np.diag([-1.0, -1.0, 1.0]), np.zeros(3))
        box = projected_bbox(box_mesh, T, K)
        a_true = pose_appearance(img, K, mask, box_mesh, renderer, T, box)
        a_twin = pose_appearance(img, K, mask, box_mesh, renderer, twin, box)
        assert -1.0 <= a_twin <= 1.0 and a_true > 0.5
        wins += a_true > a_twin + 0.1
    assert wins == 4


def test_gradient_ncc_basic_cases():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 255, (64, 64)).astype(np.uint8)
    region = np.ones((64, 64), bool)
    assert gradient_ncc(img, img, region) > 0.999
    assert gradient_ncc(img, (img * 0.5 + 60).astype(np.uint8), region) > 0.99  # contrast and offset change
    assert gradient_ncc(img, img, np.zeros_like(region)) == 0.0


def test_estimator_with_appearance_weight_and_a_trace(renderer, box_mesh, tmp_path):
    """The estimator's trace hook and its appearance-weighted choice, box only (the GrabCut mask is used)."""
    from refpose_cv import EstimatorConfig, PoseEstimator
    from refpose_cv.crop import bbox_from_mask
    from refpose_cv.geometry import rotation_angle_deg

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(5))
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path,
                       config=EstimatorConfig(appearance_weight=0.5)) as est:
        trace = {}
        res = est.estimate(img, K, bbox=bbox_from_mask(mask), trace=trace)
    assert res.success and rotation_angle_deg(T[:3, :3], res.R) < 10.0
    assert "box_mask" in res.timings
    h = len(trace["hypotheses"])
    assert trace["ranked_R"].shape == (16, 3, 3) and trace["seeds_R"].shape == (h, 3, 3)
    assert trace["coarse"].shape == (h, 4, 4) and 0 <= trace["best"] < h
    np.testing.assert_allclose(trace["coarse"][trace["best"]], res.coarse_cam_from_obj)
