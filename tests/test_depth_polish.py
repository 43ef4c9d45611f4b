"""The depth polish of box-only estimates (refpose_cv.depth_polish): a rendered object over a photograph, known truth."""

import numpy as np
import pytest

from helpers import centre_distance, moved_along_ray, synthetic_query
from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import bbox_from_mask
from refpose_cv.depth_polish import DepthPolishParams, polish_depth
from refpose_cv.errors import InputError


@pytest.mark.parametrize("edges", ["all", "outline"])
def test_a_wrong_depth_is_brought_back(renderer, box_mesh, edges):
    """Known truth: the textured box over the astronaut photograph at random poses, the true pose moved to 1.04
    and 0.96 times its distance. With the whole change applied (weight 1) the polish brings the distance to
    within 1 % of the truth (from 4 %) in every case, moves it along the ray only (the rotation and the centre's
    ray are kept), and says it moved it; with the default weight 0.5 it goes half of that way."""
    rng = np.random.default_rng(3)
    for _ in range(3):
        img, K, T, _ = synthetic_query(renderer, box_mesh, rng)
        truth = centre_distance(T, box_mesh)
        for factor in (1.04, 0.96):
            start = moved_along_ray(T, box_mesh, factor)
            done = polish_depth(img, K, start, box_mesh, renderer, DepthPolishParams(edges=edges, weight=1.0))
            assert done.applied
            assert abs(centre_distance(done.cam_from_obj, box_mesh) / truth - 1.0) < 0.01, (factor, done)
            half = polish_depth(img, K, start, box_mesh, renderer, DepthPolishParams(edges=edges))
            assert half.scale == done.scale
            mid = 0.5 * (centre_distance(start, box_mesh) + centre_distance(done.cam_from_obj, box_mesh))
            assert abs(centre_distance(half.cam_from_obj, box_mesh) / mid - 1.0) < 1e-9
            np.testing.assert_allclose(done.cam_from_obj[:3, :3], start[:3, :3])
            c0 = start[:3, :3] @ box_mesh.center + start[:3, 3]
            c1 = done.cam_from_obj[:3, :3] @ box_mesh.center + done.cam_from_obj[:3, 3]
            np.testing.assert_allclose(np.cross(c0, c1) / (np.linalg.norm(c0) * np.linalg.norm(c1)), 0, atol=1e-9)


def test_a_correct_depth_is_left_alone(renderer, box_mesh):
    """At the true pose the polish (whole change applied) moves nothing, or by at most 0.5 % of the distance."""
    rng = np.random.default_rng(5)
    for _ in range(3):
        img, K, T, _ = synthetic_query(renderer, box_mesh, rng)
        done = polish_depth(img, K, T, box_mesh, renderer, DepthPolishParams(weight=1.0))
        assert not done.applied or abs(done.scale - 1.0) <= 0.005, done
        assert abs(centre_distance(done.cam_from_obj, box_mesh) / centre_distance(T, box_mesh) - 1.0) <= 0.005


def test_a_plain_background_and_a_big_margin_keep_the_pose(renderer, box_mesh):
    """No edges in the query (a grey image): nothing is measured and the pose comes back unchanged; and a margin
    above any possible cost drop (costs lie in [0, 1]) never applies a move."""
    rng = np.random.default_rng(7)
    img, K, T, _ = synthetic_query(renderer, box_mesh, rng)
    start = moved_along_ray(T, box_mesh, 1.04)
    grey = np.full_like(img, 128)
    done = polish_depth(grey, K, start, box_mesh, renderer)
    assert not done.applied
    np.testing.assert_array_equal(done.cam_from_obj, start)
    done = polish_depth(img, K, start, box_mesh, renderer, DepthPolishParams(margin=1.0, weight=1.0))
    assert not done.applied and done.scale != 1.0
    np.testing.assert_array_equal(done.cam_from_obj, start)


@pytest.mark.parametrize("bad", [dict(max_change=0.0), dict(max_change=0.5), dict(margin=-0.1),
                                 dict(truncate_px=0.0), dict(size=16), dict(edges="inner"),
                                 dict(weight=0.0), dict(weight=1.5)])
def test_bad_parameters_are_refused(bad):
    with pytest.raises(InputError):
        DepthPolishParams(**bad)


@pytest.mark.parametrize("bad", [dict(depth_polish_range=0.7), dict(depth_polish_margin=-1.0),
                                 dict(depth_polish_truncate_px=-2.0), dict(depth_polish_edges="inner"),
                                 dict(depth_polish_weight=0.0),
                                 dict(depth_polish=1)])
def test_bad_config_fields_are_refused(bad):
    with pytest.raises((InputError, TypeError, ValueError)):
        EstimatorConfig(**bad)


def test_estimator_polishes_box_only_queries_only(renderer, box_mesh, tmp_path):
    """``depth_polish=True``: a box-only estimate records what the polish did in its trace; with a given mask
    the polish does not run (no record), and the estimate is the one without the option."""
    from refpose_cv import PoseEstimator

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(8))
    base = EstimatorConfig(n_templates=64, keypoint_hypotheses=0, refine_iterations=1, hypothesis_iterations=1,
                          depth_polish=False)
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=base.with_(depth_polish=True)) as est:
        trace: dict = {}
        est.estimate(img, K, bbox=bbox_from_mask(mask), trace=trace)
        assert set(trace["depth_polish"]) == {"scale", "applied", "cost_before", "cost_best", "points"}
        masked: dict = {}
        with_mask = est.estimate(img, K, mask=mask, trace=masked)
        assert "depth_polish" not in masked
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=base) as est:
        np.testing.assert_array_equal(est.estimate(img, K, mask=mask).cam_from_obj, with_mask.cam_from_obj)
