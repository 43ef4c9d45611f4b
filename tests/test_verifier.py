"""The verifier of the final choice among hypotheses (refpose_cv.verifier): real renders, real ONNX sessions."""

import cv2
import numpy as np
import pytest

from helpers import random_rotation, synthetic_query
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import InputError
from refpose_cv.flips import flip_candidates
from refpose_cv.verifier import HeadVerifier, default_verifier_path, selection_encoder_of


def _turned(T, deg, axis=(1.0, 0.5, 0.2)):
    out = T.copy()
    a = np.asarray(axis) / np.linalg.norm(axis)
    out[:3, :3] = cv2.Rodrigues(a * np.radians(deg))[0] @ T[:3, :3]
    return out


def _outline_keeping(renderer, mesh, K, shape, family):
    sil = [renderer.render(mesh, P, K, shape, color=False).mask for P in family]
    return [i for i in range(1, len(family)) if (sil[0] & sil[i]).sum() / (sil[0] | sil[i]).sum() >= 0.85]


MODELS = ["head"] + (["learned"] if default_verifier_path().is_file() else []) + (
    ["verifier_v2.onnx"] if default_verifier_path().with_name("verifier_v2.onnx").is_file() else []) + (
    ["verifier_v3.onnx"] if default_verifier_path().with_name("verifier_v3.onnx").is_file() else [])


@pytest.mark.parametrize("which", MODELS)
def test_verifier_ranks_the_truth_above_its_flips_and_a_pose_60_deg_off(renderer, box_mesh, which):
    """A textured box over a photograph, with its mask and with its box only: the true pose's logit beats every
    flip whose silhouette keeps IoU >= 0.85 with it (edges and outline cannot tell those apart) and a pose turned
    60 degrees away."""
    path = {"learned": default_verifier_path(), "head": None}.get(which, default_verifier_path().with_name(which))
    rng = np.random.default_rng(4)
    with HeadVerifier(model_path=path) as v:
        for _ in range(3):
            img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
            family = flip_candidates(T, box_mesh)
            keeps = _outline_keeping(renderer, box_mesh, K, mask.shape, family)
            assert keeps, "no outline-keeping flip: the case does not test what it should"
            poses = [T] + [family[i] for i in keeps] + [_turned(T, 60.0)]
            for m in (mask, None):
                s = v.score(img, K, m, bbox_from_mask(mask), box_mesh, renderer, poses)
                assert s.shape == (len(poses),) and np.all(np.isfinite(s))
                assert s[0] > s[1:].max(), (which, m is None, np.round(s, 3))
        assert v.score(img, K, mask, bbox_from_mask(mask), box_mesh, renderer, []).shape == (0,)
    with pytest.raises(Exception, match="after close"):
        v.score(img, K, mask, bbox_from_mask(mask), box_mesh, renderer, [T])


def test_verifier_borrows_the_selectors_encoder_and_checks_its_input(tmp_path):
    from refpose_cv.selection.classical import ClassicalSelector
    from refpose_cv.selection.encoder_selector import EncoderSelector

    with EncoderSelector() as enc:
        assert selection_encoder_of(enc) is enc
        assert selection_encoder_of(ClassicalSelector()) is None
        with HeadVerifier(enc) as v:
            assert v.encoder is enc
        assert not enc.encoder.closed  # borrowed: closing the verifier leaves the selector's session open
    with EncoderSelector(output="feat8") as enc8, pytest.raises(InputError, match="encoder"):
        HeadVerifier(enc8)
    with pytest.raises(InputError, match="model_path"):
        HeadVerifier(model_path=tmp_path / "missing.onnx")


def test_estimator_with_the_verifier_and_switched_off(renderer, box_mesh, tmp_path):
    """With the verifier (on the hypotheses, and on their flips too) the estimate is right (< 10 deg) and the trace
    holds one logit per hypothesis; with weight 0 the poses are bit-identical to the verifier off."""
    from refpose_cv import EstimatorConfig, PoseEstimator
    from refpose_cv.geometry import rotation_angle_deg

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(5))
    base = EstimatorConfig(n_templates=64, keypoint_hypotheses=0,  # a smaller bank: the test stays fast
                           final_verifier="none", final_verifier_flips=False)  # off (the default is on)
    poses = {}
    for name, cfg in (("off", base), ("zero", base.with_(final_verifier="head", final_verifier_weight=0.0)),
                      ("on", base.with_(final_verifier="head", final_verifier_weight=1.0)),
                      ("flips", base.with_(final_verifier="head", final_verifier_weight=1.0, final_verifier_flips=True))):
        with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=cfg) as est:
            trace = {}
            res = est.estimate(img, K, bbox=bbox_from_mask(mask), trace=trace)
            assert res.success
            poses[name] = res.cam_from_obj
            if name != "off":
                assert est._verifier.encoder is selection_encoder_of(est._selector)  # no second encoder session
                assert len(trace["verifier"]) == len(trace["hypotheses"]) == len(trace["scores_before"])
            else:
                assert est._verifier is None and "verifier" not in trace
    np.testing.assert_array_equal(poses["off"], poses["zero"])
    for name in ("on", "flips"):
        assert rotation_angle_deg(T[:3, :3], poses[name][:3, :3]) < 10.0, name


def test_verifier_config_is_checked():
    from refpose_cv import EstimatorConfig

    with pytest.raises(InputError, match="final_verifier"):
        EstimatorConfig(final_verifier="always")
    with pytest.raises(InputError, match="final_verifier_weight"):
        EstimatorConfig(final_verifier_weight=-0.5)


def test_training_hypotheses_around_the_truth(box_mesh):
    """The verifier's training poses: positives within positive_max_deg of the truth, far poses within far_deg,
    each flip within positive_max_deg of one of the truth's outline-keeping flips; shuffled."""
    from refpose_cv.training.verifier_data import VerifierDataConfig, _errors_deg, hypotheses_around

    cfg = VerifierDataConfig(positives=4, flips=3, far=3)
    rng = np.random.default_rng(0)
    T = random_rotation(rng)
    gt = np.eye(4)
    gt[:3, :3], gt[:3, 3] = T, (0.0, 0.0, 600.0)
    poses = hypotheses_around(gt, box_mesh, rng, cfg)
    err = _errors_deg(poses, gt)
    assert poses.shape == (10, 4, 4)
    assert (err <= cfg.positive_max_deg + 1e-6).sum() == 4
    assert ((err >= 20.0 - 1e-6) & (err <= 90.0 + 1e-6)).sum() == 3
    family = flip_candidates(gt, box_mesh)[1:]
    near_flip = [min(_errors_deg(P[None], F)[0] for F in family) <= cfg.positive_max_deg + 1e-6 for P in poses]
    assert sum(near_flip) >= 3
    assert not np.all(np.diff(err) >= 0) or not np.all(np.diff(err) <= 0)  # not sorted: order carries no label
    assert np.all(np.abs(poses[:, :3, 3] - gt[:3, 3]) <= cfg.trans_rel * box_mesh.diameter + 1e-6)
