"""Fifth session's speed paths give exactly what the paths without them give (issue 9's speed target): the
verifier's per-query memo and the flip check scoring only its rated candidates. Real renders, real ONNX sessions."""

from __future__ import annotations

import numpy as np
import pytest

from refpose_cv.crop import ImageQuery, bbox_from_mask
from refpose_cv.flips import FlipParams, choose_flip, flip_candidates, rate_poses
from refpose_cv.refine import projected_bbox
from refpose_cv.verifier import HeadVerifier, default_verifier_path

from test_flips import _photo_like_query
from test_keypoints import _printed_box

pytestmark = pytest.mark.skipif(not default_verifier_path().is_file(), reason="models_onnx/verifier.onnx not installed")


class _CountingRenderer:
    """The real renderer, counting the poses it renders in batches (``render_many``: verifier and flip views)."""

    def __init__(self, renderer):
        self._renderer = renderer
        self.batch_poses = 0

    def render_many(self, mesh, poses, *args, **kwargs):
        self.batch_poses += len(poses)
        return self._renderer.render_many(mesh, poses, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._renderer, name)


@pytest.fixture(scope="module")
def printed_box():
    return _printed_box()


@pytest.fixture(scope="module")
def verifier():
    with HeadVerifier(model_path=default_verifier_path()) as v:
        yield v


def _counting_query_features(encoder):
    """Count the encoder's query encodings (patched on this instance only)."""
    real = encoder.query_features
    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    encoder.query_features = counted
    return calls, lambda: delattr(encoder, "query_features")


def test_query_verifier_gives_one_batch_logits_and_encodes_each_pose_and_the_query_once(renderer, printed_box,
                                                                                       verifier):
    """Logits asked for in overlapping pieces equal those of the whole family scored at once (bit for bit), and
    only the poses not seen before are rendered; the query crop is encoded once for all calls."""
    img, K, T, mask = _photo_like_query(renderer, printed_box, np.random.default_rng(21))
    family = list(flip_candidates(T, printed_box))
    for m in (mask, None):
        whole = verifier.score(img, K, m, bbox_from_mask(mask), printed_box, renderer, family)
        counting = _CountingRenderer(renderer)
        calls, restore = _counting_query_features(verifier.encoder)
        try:
            qv = verifier.for_query(img, K, m, bbox_from_mask(mask), printed_box, counting)
            pieces = ([0, 3, 5], [5, 0, 1, 2], [7, 7, 6, 3], [0])
            for idx in pieces:
                assert np.array_equal(qv.score([family[i] for i in idx]), whole[idx]), idx
        finally:
            restore()
        seen = len(set().union(*pieces))
        assert counting.batch_poses == qv.encoded == seen < len(family) + 3 * len(pieces)
        assert len(calls) == 1


def _choose_flip_scoring_all(query, mesh, renderer, poses, agreements, params, extra):
    """choose_flip as it was before the fifth session: ``extra`` scores every member of every family."""
    agreements = np.asarray(agreements, np.float64)
    order = np.argsort(-agreements, kind="stable")[: params.hypotheses]
    best, base = (-np.inf, int(order[0]), 0, np.asarray(poses[order[0]], np.float64)), None
    for h in order:
        family = flip_candidates(poses[h], mesh)
        scores, ious, pixels = rate_poses(query.image, query.K, query.mask, mesh, renderer, family,
                                          projected_bbox(mesh, family[0], query.K), params, min_iou=params.min_iou)
        rated = agreements[h] + params.weight * scores + np.asarray(extra(family), np.float64)
        rated[(ious < params.min_iou) | (pixels < params.min_pixels)] = -np.inf
        if base is None:
            base = rated[0] if pixels[0] >= params.min_pixels else np.inf
        i = int(np.argmax(rated))
        if rated[i] > best[0]:
            best = (rated[i], int(h), i, family[i])
    if not best[0] > base + params.margin:
        return np.asarray(poses[order[0]], np.float64), int(order[0]), 0
    return best[3], best[1], best[2]


def test_flip_check_scores_only_its_rated_candidates_and_chooses_as_scoring_all(renderer, printed_box, verifier):
    """With the verifier as ``extra`` (relative to the hypothesis, as the estimator passes it), choose_flip gives
    the pose, hypothesis and flip of scoring every family member, and the verifier sees fewer poses."""
    rng = np.random.default_rng(8)
    params = FlipParams(hypotheses=2)
    fewer = 0
    for _ in range(3):
        img, K, T, mask = _photo_like_query(renderer, printed_box, rng)
        flipped = flip_candidates(T, printed_box)[int(rng.integers(1, 4))]  # a flip of the truth ranks first
        seen = []

        def relative(family, qv=verifier.for_query(img, K, mask, bbox_from_mask(mask), printed_box, renderer)):
            seen.append(len(family))
            v = qv.score(list(family))
            return 0.1 * (v - v[0])

        query = ImageQuery(img, K, mask)
        new = choose_flip(query, printed_box, renderer, [flipped, T], [0.55, 0.5], params, extra=relative)
        new_seen, seen[:] = list(seen), []
        old = _choose_flip_scoring_all(query, printed_box, renderer, [flipped, T], [0.55, 0.5], params, relative)
        assert np.array_equal(new[0], old[0]) and new[1:] == old[1:]
        assert len(new_seen) <= 2 and sum(new_seen) <= sum(seen) == 2 * len(flip_candidates(T, printed_box))
        fewer += sum(new_seen) < sum(seen)
    assert fewer > 0  # some family had candidates that lose the outline: the case tests what it should


def test_estimate_with_the_verifier_memo_equals_one_without(renderer, printed_box, tmp_path):
    """The default estimator (verifier on the hypotheses and on the flips) gives the same poses when every
    verifier call renders, encodes and scores afresh (no memo), and encodes fewer poses with it."""
    from refpose_cv import EstimatorConfig, PoseEstimator

    class _Fresh:
        """The unoptimised path: each call encodes the query crop and every pose again."""

        def __init__(self, est, query, mesh, crop_box):
            self.args, self.est, self.encoded = (query.image, query.K, query.mask, crop_box, mesh), est, 0

        def score(self, poses):
            self.encoded += len(poses)
            return self.est._verifier.score(*self.args, self.est._renderer, poses)

    # a smaller bank: the test stays fast; no mask_preset, so that both queries go through est's own methods
    cfg = EstimatorConfig(n_templates=64, keypoint_hypotheses=0, mask_preset="")
    assert cfg.final_verifier == "learned" and cfg.final_verifier_flips
    rng = np.random.default_rng(5)
    queries = [_photo_like_query(renderer, printed_box, rng)]
    with PoseEstimator(printed_box, renderer=renderer, cache_dir=tmp_path, config=cfg) as est:
        memo_poses, memos = [], []
        real = est._query_verifier

        def memo(*args):
            memos.append(real(*args))
            return memos[-1]

        est._query_verifier = memo
        for img, K, T, mask in queries:
            for m in (mask, None):
                memo_poses.append(est.estimate(img, K, bbox=bbox_from_mask(mask), mask=m).cam_from_obj)
        fresh = []

        def unoptimised(query, mesh, crop_box):
            real(query, mesh, crop_box)  # opens the verifier on first use
            fresh.append(_Fresh(est, query, mesh, crop_box))
            return fresh[-1]

        est._query_verifier = unoptimised
        for i, (img, K, T, mask) in enumerate(queries):
            for j, m in enumerate((mask, None)):
                pose = est.estimate(img, K, bbox=bbox_from_mask(mask), mask=m).cam_from_obj
                assert np.array_equal(pose, memo_poses[2 * i + j])
    assert len(memos) == len(fresh) == 2
    assert sum(q.encoded for q in memos) < sum(q.encoded for q in fresh)
