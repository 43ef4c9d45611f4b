"""The depth bound of box-only estimates (refpose_cv.box_depth): a rendered, occluded object and its visible box."""

import numpy as np
import pytest

from helpers import centre_distance, moved_along_ray, synthetic_query
from refpose_cv.box_depth import bound_depth_by_box, box_coverage
from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import InputError

TOL = 0.05


def _occluded(mask, rng):
    """The visible mask with a band over 30-45 % of the silhouette's width cut away on its left or its right,
    the side that leaves more of its height (as an occluder standing beside it would)."""
    x, y, w, h = bbox_from_mask(mask).astype(int)
    cut = int(round(rng.uniform(0.3, 0.45) * w))
    left, right = mask.copy(), mask.copy()
    left[:, x:x + cut] = False
    right[:, x + w - cut:x + w] = False
    return max((left, right), key=lambda m: bbox_from_mask(m)[3])


def test_occluded_object_too_far_comes_back_within_the_bound(renderer, box_mesh):
    """Known truth: the helpers' box rendered at random poses, 30-45 % of its width hidden, its visible box. A P0
    at 1.25-1.5 times the true distance (as warped PnP gives one) is brought back to within 8 % of the truth
    (the 5 % tolerance, 5.3 % in distance, plus the box's pixel rounding) where the visible box keeps the
    object's height. Without the bound the error stays 25-50 %; a start at the truth or closer is left exactly as it is (occlusion never pulls an
    object to its visible part's size)."""
    rng = np.random.default_rng(21)
    cases = 0
    while cases < 5:
        _, K, T, mask = synthetic_query(renderer, box_mesh, rng)
        box = bbox_from_mask(_occluded(mask, rng))
        assert box[2] < 0.75 * bbox_from_mask(mask)[2]  # the case is occluded
        if box[3] < bbox_from_mask(mask)[3]:
            continue  # the cut took the top or bottom too: the bound is looser (next test)
        cases += 1
        truth = centre_distance(T, box_mesh)
        far = moved_along_ray(T, box_mesh, rng.uniform(1.25, 1.5))
        assert abs(centre_distance(far, box_mesh) / truth - 1.0) >= 0.25
        bounded = bound_depth_by_box(far, box_mesh, K, box, tolerance=TOL)
        assert abs(centre_distance(bounded, box_mesh) / truth - 1.0) < 0.08
        np.testing.assert_allclose(bounded[:3, :3], far[:3, :3])  # only the depth moves
        for factor in (1.0, 0.8):  # covering the box already: unchanged
            start = moved_along_ray(T, box_mesh, factor)
            np.testing.assert_array_equal(bound_depth_by_box(start, box_mesh, K, box, tolerance=TOL), start)


def test_bound_is_one_sided_under_occlusion_of_both_sides(renderer, box_mesh):
    """Hidden in width and height, the visible box bounds the depth loosely: a P0 twice as far comes closer but
    never closer than the truth (it stops where its projection covers the visible box)."""
    rng = np.random.default_rng(5)
    _, K, T, mask = synthetic_query(renderer, box_mesh, rng)
    x, y, w, h = bbox_from_mask(mask).astype(int)
    visible = mask.copy()
    visible[:, x:x + w // 3] = False
    visible[y:y + h // 3, :] = False
    box = bbox_from_mask(visible)
    truth = centre_distance(T, box_mesh)
    bounded = bound_depth_by_box(moved_along_ray(T, box_mesh, 2.0), box_mesh, K, box, tolerance=TOL)
    d = centre_distance(bounded, box_mesh)
    assert truth <= d < 2.0 * truth
    assert box_coverage(box_mesh.vertices, bounded, K, box) >= 1.0 - TOL - 1e-3


def test_tolerance_checked():
    with pytest.raises(InputError, match="tolerance"):
        bound_depth_by_box(np.eye(4), None, np.eye(3), [0, 0, 10, 10], tolerance=0.6)
    with pytest.raises(InputError, match="box_depth_tolerance"):
        EstimatorConfig(box_depth_tolerance=0.5)
    with pytest.raises(InputError, match="box_depth_bound"):
        EstimatorConfig(box_depth_bound=1)


def test_estimator_bounds_every_box_only_start(renderer, box_mesh, tmp_path):
    """``box_depth_bound=True``: every P0 the box-only estimate refines covers the visible box (to the
    tolerance); with a given mask the starts are the coarse stage's own."""
    from refpose_cv import PoseEstimator

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(8))
    box = bbox_from_mask(_occluded(mask, np.random.default_rng(1)))
    config = EstimatorConfig(n_templates=64, keypoint_hypotheses=0, refine_iterations=1, hypothesis_iterations=1,
                             box_depth_bound=True)
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=config) as est:
        trace: dict = {}
        est.estimate(img, K, bbox=box, trace=trace)
        covers = [box_coverage(box_mesh.vertices, p, K, box) for p in trace["coarse"]]
        assert min(covers) >= 1.0 - TOL - 1e-3, covers
