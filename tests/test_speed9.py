"""Speed, ninth session: only the best ``hypothesis_keep`` hypotheses after their first iteration go on
(:func:`refpose_cv.estimator.kept_hypotheses`); off, the estimate is the one before. Real renders, real DIS flow."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import ImageQuery
from refpose_cv.estimator import kept_hypotheses
from refpose_cv.geometry import make_pose, rotation_angle_deg

from helpers import synthetic_query


def test_keep_takes_the_highest_agreements_in_start_order():
    a = [0.31, 0.62, 0.48, 0.62, 0.10, 0.55]
    assert kept_hypotheses(a, 0.0, 2) == [1, 3]            # a tie at the top: both, in start order
    assert kept_hypotheses(a, 0.0, 3) == [1, 3, 5]
    assert kept_hypotheses(a, 0.0, 1) == [1]               # the tie goes to the earlier start
    assert kept_hypotheses(a, 0.0, 0) == [0, 1, 2, 3, 4, 5]  # off
    assert kept_hypotheses(a, 0.0, 9) == [0, 1, 2, 3, 4, 5]  # more than there are
    assert kept_hypotheses(a, 0.1, 0) == [1, 3, 5]         # the margin alone (seventh session's rule)
    assert kept_hypotheses(a, 0.1, 2) == [1, 3]            # both: a start must pass both
    assert kept_hypotheses(a, 0.2, 4) == [1, 2, 3, 5]


def test_keep_never_drops_the_best_and_keeps_exactly_k():
    rng = np.random.default_rng(4)
    for _ in range(200):
        a = rng.random(rng.integers(1, 8))
        k = int(rng.integers(1, 8))
        kept = kept_hypotheses(a, 0.0, k)
        assert int(np.argmax(a)) in kept and len(kept) == min(k, len(a)) and kept == sorted(kept)
        assert len(kept) == len(a) or min(a[kept]) >= max(np.delete(a, kept))


def test_keep_is_validated():
    from refpose_cv.errors import InputError

    with pytest.raises(InputError, match="hypothesis_keep"):
        EstimatorConfig(hypothesis_keep=-1)
    with pytest.raises(InputError, match="hypothesis_keep"):
        EstimatorConfig(hypothesis_keep=1.5)


@pytest.fixture(scope="module")
def far_starts(renderer, box_mesh):
    """A synthetic photo of the box and four starts: 4, 60, 120 and 90 degrees off."""
    image, K, truth, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(11))
    starts = []
    for deg, axis in ((4.0, [1.0, 1.0, 0.0]), (60.0, [0.0, 1.0, 0.3]), (120.0, [1.0, 0.0, 0.5]),
                      (90.0, [0.2, 0.0, 1.0])):
        R, _ = cv2.Rodrigues(np.deg2rad(deg) * np.asarray(axis) / np.linalg.norm(axis))
        starts.append(make_pose(truth[:3, :3] @ R, truth[:3, 3] * np.array([1.0, 1.0, 1.02])))
    return ImageQuery(image, K, mask), truth, starts


def _estimator(box_mesh, renderer, tmp_path, **kw) -> PoseEstimator:
    kw = {"final_verifier": "none", **kw}
    cfg = EstimatorConfig(selector="classical", keypoint_hypotheses=0, flip_measure="none",
                          final_encoder_weight=0.0, **kw)
    return PoseEstimator(box_mesh, renderer=renderer, config=cfg, cache_dir=tmp_path)


def test_keep_two_prunes_the_two_worst_and_the_near_start_wins(renderer, box_mesh, far_starts, tmp_path):
    """keep=2: two of four starts are pruned after one iteration (those with the lowest agreement then), the near
    start wins and ends under 2 degrees; the kept starts got their second iteration, the pruned ones did not."""
    query, truth, starts = far_starts
    with _estimator(box_mesh, renderer, tmp_path, hypothesis_keep=2) as est:
        trace = {}
        best_i, best = est._refine_hypotheses(query, est.mesh(), starts, np.random.default_rng(0), trace)
        params = est.config.hypothesis_refine_params(est.config.refine_params(with_mask=True))
        states, kept = est._pruned_first(query, est.mesh(), starts, params, 2, np.random.default_rng(0))
        once = est._first_iterations(query, est.mesh(), starts, params, 1, np.random.default_rng(0))
    pruned = trace["pruned"]
    assert pruned.sum() == 2 and not pruned[0] and best_i == 0
    first = np.array([s.agreement for s in once])  # the agreements the rule saw
    assert first[~pruned].min() >= first[pruned].max()
    assert rotation_angle_deg(best.cam_from_obj[:3, :3], truth[:3, :3]) < 2.0
    assert kept == list(np.flatnonzero(~pruned))
    assert all(states[i].iterations == 1 for i in np.flatnonzero(pruned))
    assert any(states[i].iterations == 2 or states[i].converged for i in kept)


def test_off_path_is_every_start_refined_in_one_run(renderer, box_mesh, far_starts, tmp_path):
    """hypothesis_keep=0 (the default): every start gets its two iterations in one run, one after the other from the
    shared stream, as before this session: the same states as refine_classical by hand, bit for bit, none pruned."""
    from refpose_cv.refine import RefineState, refine_classical

    query, _, starts = far_starts
    with _estimator(box_mesh, renderer, tmp_path) as est:
        assert est.config.hypothesis_keep == 0
        params = est.config.hypothesis_refine_params(est.config.refine_params(with_mask=True))
        states, kept = est._pruned_first(query, est.mesh(), starts, params, 2, np.random.default_rng(3))
        rng = np.random.default_rng(3)
        by_hand = [refine_classical(query, RefineState(p), est.mesh(), renderer, est._flow_fast, params,
                                    iterations=2, rng=rng) for p in starts]
    assert kept == [0, 1, 2, 3]
    for got, want in zip(states, by_hand):
        assert np.array_equal(got.cam_from_obj, want.cam_from_obj) and got.agreement == want.agreement


def test_keep_score_verifier_ranks_as_the_final_choice(renderer, box_mesh, far_starts, tmp_path):
    """hypothesis_keep_score="verifier": the starts kept after one iteration are the best 2 by agreement plus
    final_verifier_weight times the verifier's logit at their one-iteration poses (the real verifier network); the
    whole choice runs with it and prunes two of four."""
    from refpose_cv.crop import bbox_from_mask
    from refpose_cv.verifier import default_verifier_path

    if not default_verifier_path().is_file():
        pytest.skip("models_onnx/verifier.onnx not installed")
    query, truth, starts = far_starts
    with _estimator(box_mesh, renderer, tmp_path, hypothesis_keep=2, hypothesis_keep_score="verifier",
                    final_verifier="learned") as est:
        crop_box = bbox_from_mask(query.mask)
        params = est.config.hypothesis_refine_params(est.config.refine_params(with_mask=True))
        verify = est._query_verifier(query, est.mesh(), crop_box)
        states, kept = est._pruned_first(query, est.mesh(), starts, params, 2, np.random.default_rng(0), verify)
        once = est._first_iterations(query, est.mesh(), starts, params, 1, np.random.default_rng(0))
        logits = verify.score([s.cam_from_obj for s in once])
        trace = {}
        best_i, best = est._refine_hypotheses(query, est.mesh(), starts, np.random.default_rng(0), trace,
                                              crop_box=crop_box)
    w = est.config.final_verifier_weight
    assert kept == kept_hypotheses([s.agreement + w * v for s, v in zip(once, logits)], 0.0, 2)
    assert np.ptp(logits) > 0 and trace["pruned"].sum() == 2 and best_i in kept
    assert rotation_angle_deg(best.cam_from_obj[:3, :3], truth[:3, :3]) < 2.0
