"""Box-only evidence for the final choice (refpose_cv.box_evidence): encoder similarity and the iterated mask."""

import numpy as np
import pytest

from helpers import synthetic_query
from refpose_cv.box_evidence import encoder_of, encoder_similarity, iterated_mask
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import InputError
from refpose_cv.flips import flip_candidates


@pytest.fixture(scope="module")
def selector():
    from refpose_cv.selection.encoder_selector import EncoderSelector

    s = EncoderSelector()
    yield s
    s.close()


def test_encoder_similarity_ranks_the_truth_above_its_outline_keeping_flips(renderer, box_mesh, selector):
    """A textured box over a photograph: its 180-degree flips cast the same outline (edge and silhouette scores
    tie), yet the encoder similarity of the true pose beats every flip whose silhouette keeps IoU >= 0.85, by
    more than 0.03 (measured: 0.64-0.70 vs at most 0.62)."""
    enc = encoder_of(selector)
    assert enc is selector.encoder  # the selector's own session, not a second one
    rng = np.random.default_rng(4)
    for _ in range(3):
        img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
        family = flip_candidates(T, box_mesh)
        sims = encoder_similarity(enc, img, K, box_mesh, renderer, list(family), bbox_from_mask(mask))
        sil = [renderer.render(box_mesh, P, K, mask.shape, color=False).mask for P in family]
        keeps = [i for i in range(1, len(family)) if (sil[0] & sil[i]).sum() / (sil[0] | sil[i]).sum() >= 0.85]
        assert keeps, "no outline-keeping flip: the case does not test what it should"
        assert sims[0] > max(sims[i] for i in keeps) + 0.03, sims


def test_encoder_of_and_bad_mode():
    from refpose_cv.selection.classical import ClassicalSelector

    assert encoder_of(ClassicalSelector()) is None
    with pytest.raises(InputError, match="mode"):
        iterated_mask(np.zeros((64, 64, 3), np.uint8), np.eye(3), [10, 10, 20, 20], None, None, np.eye(4), None,
                      "box")


def test_estimator_with_box_evidence(renderer, box_mesh, tmp_path):
    """Box only, with the iterated mask and the encoder term: the estimate is right (< 10 deg) on a rendered
    textured box over a photograph; with a mask given the switches change nothing (they are box-only)."""
    from refpose_cv import EstimatorConfig, PoseEstimator
    from refpose_cv.geometry import rotation_angle_deg

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(5))
    base = EstimatorConfig(n_templates=64, keypoint_hypotheses=0)  # a smaller bank: the test stays fast
    on = base.with_(mask_iterate="grabcut", mask_iterate_refine=2, final_encoder_weight=1.0)
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=on) as est:
        assert est._final_encoder is None
        res = est.estimate(img, K, bbox=bbox_from_mask(mask))
        assert est._final_encoder is encoder_of(est._selector)  # reused, not a second session
        masked = est.estimate(img, K, mask=mask)
    assert res.success and rotation_angle_deg(T[:3, :3], res.R) < 10.0, rotation_angle_deg(T[:3, :3], res.R)
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=base) as est:
        plain = est.estimate(img, K, mask=mask)
    np.testing.assert_array_equal(masked.cam_from_obj, plain.cam_from_obj)


def test_box_evidence_config_is_checked():
    from refpose_cv import EstimatorConfig

    with pytest.raises(InputError, match="mask_iterate"):
        EstimatorConfig(mask_iterate="always")
    with pytest.raises(InputError, match="final_encoder_weight"):
        EstimatorConfig(final_encoder_weight=-1.0)
    with pytest.raises(InputError, match="mask_iterate_refine"):
        EstimatorConfig(mask_iterate_refine=-1)
