"""Speed, seventh session: the render decode and the flow check are the old formulas, faster; hypotheses pruned
after one iteration (``hypothesis_prune_margin``) keep the one near the truth. Real renders, real DIS flow."""

from __future__ import annotations

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import ImageQuery
from refpose_cv.flow import FlowEstimator, sample_bilinear
from refpose_cv.geometry import make_pose, rotation_angle_deg
from refpose_cv.refine import RefineState, refine_classical
from refpose_cv.render import _decoded

from helpers import random_rotation, synthetic_query


def _masked_formula(buf, pose):
    """The decode before this session, written out: every output masked by ``alpha >= 0`` explicitly."""
    mask = buf[..., 3] >= 0.0
    geometry = np.where(mask[..., None], buf[..., :3], 0.0).astype(np.float32)
    r2, t2 = pose[2, :3].astype(np.float32), np.float32(pose[2, 3])
    depth = np.where(mask, geometry @ r2 + t2, 0.0).astype(np.float32)
    packed = np.where(mask, buf[..., 3], 0.0).astype(np.int32)
    rgb = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=-1).astype(np.uint8)
    return rgb, geometry, depth, mask


def test_render_decode_equals_the_masked_formula_on_a_real_render(renderer, box_mesh):
    """A real render re-packed as the GL target holds it (clear value (0, 0, 0, -1) off the object) decodes to
    the same rgb, G, depth and mask, bit for bit, as the explicitly masked formula and as the render itself."""
    rng = np.random.default_rng(7)
    pose = make_pose(random_rotation(rng), [12.0, -8.0, 420.0])
    K = np.array([[520.0, 0, 95.5], [0, 520.0, 80.5], [0, 0, 1]])
    out = renderer.render(box_mesh, pose, K, (160, 192))
    assert 2000 < out.mask.sum() < out.mask.size - 2000  # object and background both present
    rgb = out.rgb.astype(np.int64)
    packed = rgb[..., 2] + 256 * rgb[..., 1] + 65536 * rgb[..., 0]
    buf = np.zeros(out.mask.shape + (4,), np.float32)
    buf[..., 3] = np.where(out.mask, packed, -1.0)
    buf[..., :3] = np.where(out.mask[..., None], out.geometry, 0.0)
    got = _decoded(buf, pose, color=True)
    for name, want in zip(("rgb", "geometry", "depth", "mask"), _masked_formula(buf, pose)):
        value = getattr(got, name)
        assert value.dtype == want.dtype and np.array_equal(value, want), name
        assert np.array_equal(value, getattr(out, name)), name
    assert not np.any(np.signbit(got.depth[~got.mask])) and got.geometry.flags.writeable
    assert _decoded(buf, pose, color=False).rgb is None


def test_flow_check_equals_the_norm_it_replaced_also_at_ties():
    """The forward-backward check gives np.linalg.norm's mask, also for thresholds equal to an error exactly."""
    rng = np.random.default_rng(3)
    f_ab = (rng.normal(size=(96, 112, 2)) * 4).astype(np.float32)
    f_ba = (rng.normal(size=(96, 112, 2)) * 4).astype(np.float32)
    err = np.linalg.norm(f_ab + sample_bilinear(f_ba, f_ab), axis=2)
    for thr in [0.5, 2.0, float(err[5, 7]), float(err[40, 90]), float(np.median(err))]:
        got = FlowEstimator(fb_threshold_px=thr).consistent(f_ab, f_ba)
        want = err < thr
        assert np.array_equal(got, want) and 0 < want.sum() < want.size


@pytest.fixture(scope="module")
def box_query(renderer, box_mesh):
    """A synthetic photo of the box (its pose known) and three starts: 4 degrees off, 60 and 120 degrees off."""
    image, K, truth, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(11))
    starts = []
    for deg, axis in ((4.0, [1.0, 1.0, 0.0]), (60.0, [0.0, 1.0, 0.3]), (120.0, [1.0, 0.0, 0.5])):
        import cv2

        R, _ = cv2.Rodrigues(np.deg2rad(deg) * np.asarray(axis) / np.linalg.norm(axis))
        starts.append(make_pose(truth[:3, :3] @ R, truth[:3, 3] * np.array([1.0, 1.0, 1.02])))
    return ImageQuery(image, K, mask), truth, starts


def _estimator(box_mesh, renderer, tmp_path, margin: float) -> PoseEstimator:
    """The refinement stage alone (classical selector, no keypoints, flip check or verifier), with the margin."""
    cfg = EstimatorConfig(selector="classical", keypoint_hypotheses=0, flip_measure="none", final_verifier="none",
                          final_encoder_weight=0.0, hypothesis_prune_margin=margin)
    return PoseEstimator(box_mesh, renderer=renderer, config=cfg, cache_dir=tmp_path)


def test_pruning_keeps_the_start_near_the_truth_and_drops_the_far_ones(renderer, box_mesh, box_query, tmp_path):
    """After one iteration the 60- and 120-degree starts explain the photo far worse: a margin of 0.1 prunes
    them, the near start wins and is finished from 4 to under 2 degrees (as without pruning, within half a degree);
    without a margin nothing is pruned and the same start wins."""
    query, truth, starts = box_query
    results = {}
    for margin in (0.0, 0.1):
        with _estimator(box_mesh, renderer, tmp_path, margin) as est:
            trace = {}
            best_i, best = est._refine_hypotheses(query, est.mesh(), starts, np.random.default_rng(0), trace)
        results[margin] = (best_i, best, trace)
    best_i, best, trace = results[0.1]
    assert best_i == 0 and list(trace["pruned"]) == [False, True, True]
    err = {m: rotation_angle_deg(r[1].cam_from_obj[:3, :3], truth[:3, :3]) for m, r in results.items()}
    assert err[0.1] < 2.0 and err[0.1] < err[0.0] + 0.5, err  # the start was 4 degrees off
    assert np.linalg.norm(best.cam_from_obj[:3, 3] - truth[:3, 3]) < 0.01 * truth[2, 3]
    # Pruned starts stop after their first iteration: their trace poses are one update from the start.
    agreements = [a for _, a in trace["hypotheses"]]
    assert agreements[0] - max(agreements[1:]) > 0.1
    off_i, off, off_trace = results[0.0]
    assert off_i == 0 and not off_trace["pruned"].any() and len(off_trace["hypotheses"]) == 3


def test_a_margin_that_prunes_nothing_is_one_iteration_each_then_the_rest_in_order(renderer, box_mesh, box_query,
                                                                                  tmp_path):
    """With a margin no start falls below, every start gets one iteration (in order), then one more (in order)
    from the measuring render of the first, from one shared stream: the same states as those two passes run by
    hand with refine_classical, bit for bit."""
    query, _, starts = box_query
    with _estimator(box_mesh, renderer, tmp_path, 10.0) as est:
        params = est.config.hypothesis_refine_params(est.config.refine_params(with_mask=True))
        states, kept = est._pruned_first(query, est.mesh(), starts, params, 2, np.random.default_rng(5))
        rng = np.random.default_rng(5)
        flow = est._flow_fast
        by_hand = [refine_classical(query, RefineState(p), est.mesh(), renderer, flow, params, iterations=1, rng=rng)
                   for p in starts]
        by_hand = [refine_classical(query, s, est.mesh(), renderer, flow, params, iterations=1, rng=rng)
                   if s.iterations == 1 and not s.converged else s for s in by_hand]
    assert kept == [0, 1, 2]
    for got, want in zip(states, by_hand):
        assert np.array_equal(got.cam_from_obj, want.cam_from_obj) and got.agreement == want.agreement
        assert got.iterations == want.iterations
    assert any(s.iterations == 2 for s in states)


def test_prune_margin_is_validated():
    from refpose_cv.errors import InputError

    with pytest.raises(InputError, match="hypothesis_prune_margin"):
        EstimatorConfig(hypothesis_prune_margin=-0.1)
