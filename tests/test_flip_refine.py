"""Flips refined before they are compared (``flip_refine_top``): a printed box posed at a flip of the truth that is
also tens of degrees misaligned (the *near* class of benchmarks/flip_sources.py) is turned back by the recheck."""

import cv2
import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import ImageQuery
from refpose_cv.errors import InputError
from refpose_cv.flips import best_flip, flip_transforms, top_flips
from refpose_cv.geometry import rotation_angle_deg
from refpose_cv.refine import RefineState, refine_classical

from test_flips import _photo_like_query, printed_box  # noqa: F401  (the module fixture)

_CFG = dict(n_templates=16, selector="classical", keypoint_hypotheses=0)


def _turned(mesh, pose: np.ndarray, deg: float, rng) -> np.ndarray:
    """``pose`` (4, 4) turned ``deg`` degrees about a random object axis through the mesh's box centre."""
    axis = rng.normal(size=3)
    R, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(deg))
    c = 0.5 * (np.asarray(mesh.bbox_min, np.float64) + np.asarray(mesh.bbox_max, np.float64))
    out = pose.copy()
    out[:3, :3] = pose[:3, :3] @ R
    out[:3, 3] = pose[:3, :3] @ (c - R @ c) + pose[:3, 3]
    return out


def _measured(est, query, mesh, renderer, pose, params) -> RefineState:
    """``pose`` as the recheck receives it: a RefineState with its agreement measured (no iteration)."""
    return refine_classical(query, RefineState(pose), mesh, renderer, est._flow, params, iterations=0,
                            rng=np.random.default_rng(0))


def test_a_misaligned_flip_is_turned_back_and_the_truth_kept(renderer, printed_box, tmp_path):
    """Measured (seed 5, 4 queries, a flip about one of the box's axes turned 15 degrees more, 160-180 degrees
    from the truth): the refined recheck ends 14.9, 2.0, 1.8, 3.9 degrees from the truth (mean 5.6); the default
    recheck (``flip_refine_top=0``, its winner refined M iterations) 14.1, 24.9, 10.9, 14.4 (mean 16.1).
    Started at the truth, it keeps the pose."""
    config = EstimatorConfig(flip_refine_top=2, **_CFG)
    rng, errors = np.random.default_rng(5), []
    with PoseEstimator(printed_box, renderer=renderer, cache_dir=tmp_path, config=config) as est:
        params = config.refine_params(with_mask=True)
        for k in range(4):
            img, K, T, mask = _photo_like_query(renderer, printed_box, rng)
            query = ImageQuery(img, K, mask)
            start = _turned(printed_box, T @ flip_transforms(printed_box)[k % 3], 15.0, rng)
            assert rotation_angle_deg(start[:3, :3], T[:3, :3]) > 160.0
            trace = {}
            out = est._flip_recheck(query, printed_box, _measured(est, query, printed_box, renderer, start, params),
                                    params, np.random.default_rng(1), trace)
            errors.append(rotation_angle_deg(out.cam_from_obj[:3, :3], T[:3, :3]))
            assert trace["flip_recheck"] >= 1 and errors[-1] < 20.0
            assert out.iterations == config.refine_iterations or out.converged  # the winner was finished
            truth = _measured(est, query, printed_box, renderer, T, params)
            trace = {}
            kept = est._flip_recheck(query, printed_box, truth, params, np.random.default_rng(1), trace)
            assert trace["flip_recheck"] == 0 and kept is truth
    assert np.mean(errors) < 8.0


def test_top_flips_are_ranked_and_checked(renderer, printed_box):
    img, K, T, mask = _photo_like_query(renderer, printed_box, np.random.default_rng(6))
    query = ImageQuery(img, K, mask)
    flipped = T @ flip_transforms(printed_box)[0]
    top = top_flips(query, printed_box, renderer, flipped, n=3)
    assert 1 <= len(top) <= 3
    np.testing.assert_array_equal(top[0], best_flip(query, printed_box, renderer, flipped))
    assert rotation_angle_deg(top[0][:3, :3], T[:3, :3]) < 1.0  # chroma sees the printing right way round
    assert all(rotation_angle_deg(p[:3, :3], flipped[:3, :3]) > 170.0 for p in top)  # flips, never the pose
    with pytest.raises(InputError, match="n"):
        top_flips(query, printed_box, renderer, flipped, n=0)
    with pytest.raises(InputError, match="flip_refine_top"):
        EstimatorConfig(flip_refine_top=-1)
    with pytest.raises(InputError, match="flip_refine_iterations"):
        EstimatorConfig(flip_refine_iterations=0)


def test_off_path_never_reads_the_refine_fields(renderer, printed_box, tmp_path):
    """flip_refine_top=0 never reads flip_refine_iterations or flip_refine_min_iou: the estimates are equal bit for
    bit. The default refines the best flip that keeps the outline at IoU 0.95 (seventeenth session)."""
    assert (EstimatorConfig().flip_refine_top, EstimatorConfig().flip_refine_min_iou) == (1, 0.95)
    img, K, T, mask = _photo_like_query(renderer, printed_box, np.random.default_rng(7))
    poses = []
    off = dict(_CFG, flip_refine_top=0)
    for config in (EstimatorConfig(**off), EstimatorConfig(flip_refine_iterations=4, flip_refine_min_iou=0.5, **off)):
        with PoseEstimator(printed_box, renderer=renderer, cache_dir=tmp_path, config=config) as est:
            res = est.estimate(img, K, mask=mask)
            assert res.success
            poses.append(res.cam_from_obj)
    np.testing.assert_array_equal(poses[0], poses[1])


def test_flip_refine_min_iou_refines_only_the_flips_that_keep_the_outline_that_well(renderer, printed_box, tmp_path):
    """Started at a flip of the truth, the recheck turns it back when the flip that reaches the truth is let through
    (``flip_refine_min_iou`` at or under its silhouette IoU with the pose's) and refines no flip at all when the
    bar is over every flip's IoU: the pose is kept as it came. Bad values are refused."""
    from refpose_cv.flips import FlipParams, flip_candidates, rate_poses
    from refpose_cv.refine import projected_bbox

    img, K, T, mask = _photo_like_query(renderer, printed_box, np.random.default_rng(8))
    query = ImageQuery(img, K, mask)
    start = T @ flip_transforms(printed_box)[0]
    family = flip_candidates(start, printed_box)
    _, ious, _ = rate_poses(img, K, mask, printed_box, renderer, family, projected_bbox(printed_box, start, K),
                            FlipParams(), min_iou=0.0)
    right = int(np.argmin([rotation_angle_deg(p[:3, :3], T[:3, :3]) for p in family]))
    assert right > 0 and ious[1:].max() < 1.0
    for bar, turned in ((float(ious[right]) - 1e-6, True), (0.5 * (float(ious[1:].max()) + 1.0), False)):
        config = EstimatorConfig(flip_refine_top=2, flip_refine_min_iou=bar, **_CFG)
        with PoseEstimator(printed_box, renderer=renderer, cache_dir=tmp_path, config=config) as est:
            params = config.refine_params(with_mask=True)
            state = _measured(est, query, printed_box, renderer, start, params)
            trace = {}
            out = est._flip_recheck(query, printed_box, state, params, np.random.default_rng(1), trace)
        if turned:
            assert trace["flip_recheck"] >= 1 and rotation_angle_deg(out.cam_from_obj[:3, :3], T[:3, :3]) < 10.0
        else:
            assert trace["flip_recheck"] == 0 and out is state
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(InputError, match="flip_refine_min_iou"):
            EstimatorConfig(flip_refine_min_iou=bad)
