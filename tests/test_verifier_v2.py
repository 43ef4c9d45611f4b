"""Verifier v2 (issue 9 item 3, sixth session): the pipeline's own hypotheses as training data, the verifier file
setting. Real renders, the real pipeline, real ONNX sessions."""

import cv2
import numpy as np
import pytest

from helpers import random_rotation
from refpose_cv.errors import InputError
from refpose_cv.onnx_session import ModelNotFoundError


def _pose(R, z=600.0):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (0.0, 0.0, z)
    return T


def _turned(T, deg, axis=(0.3, 1.0, 0.1)):
    out = T.copy()
    a = np.asarray(axis) / np.linalg.norm(axis)
    out[:3, :3] = cv2.Rodrigues(a * np.radians(deg))[0] @ T[:3, :3]
    return out


def test_pipeline_data_stores_the_pipelines_own_labelled_poses():
    """One query of a training object estimated by the real pipeline (default configuration): 8 stored
    hypotheses with the verifier's input shape, rotation errors in [0, 180], kinds of the pipeline (its
    hypotheses, its flip candidates, at most one final pose) before any synthetic fill."""
    from refpose_cv.training.data import object_set
    from refpose_cv.training.verifier_data import KIND, VerifierDataConfig, make_verifier_queries

    obj = object_set("train", n_procedural=1, n_urdf=0, everyday=False, seed=0)[0]
    cfg = VerifierDataConfig(hypothesis_source="pipeline", queries_per_object=1, mask_fraction=0.0)
    out = make_verifier_queries(obj, np.random.SeedSequence(3), cfg)
    assert out["inputs"].shape == (1, 8, 27, 8, 8) and out["inputs"].dtype == np.float16
    assert out["err"].shape == out["kind"].shape == out["base_z"].shape == (1, 8)
    assert np.all((out["err"] >= 0) & (out["err"] <= 180.0 + 1e-3)) and np.all(np.isfinite(out["inputs"]))
    kind = out["kind"][0]
    assert (kind == KIND["final"]).sum() <= 1 and np.isin(kind, (KIND["hypothesis"], KIND["flip"])).sum() >= 2
    assert set(kind.tolist()) <= set(KIND.values()) and not out["has_mask"][0]  # mask_fraction 0: box only
    # The synthetic data (the default) has no kinds: its records are the first verifier's.
    with pytest.raises(InputError, match="hypothesis_source"):
        make_verifier_queries(obj, np.random.SeedSequence(3), VerifierDataConfig(hypothesis_source="both"))


def test_pipeline_poses_keep_the_final_a_right_one_and_fill_up(box_mesh):
    """The kept poses: the final pose always, a right pose of the pipeline's when the final is wrong, the rest
    drawn from what the pipeline scored, synthetic ones only when too few were scored."""
    from refpose_cv.training.verifier_data import KIND, VerifierDataConfig, _errors_deg, pipeline_poses

    cfg = VerifierDataConfig()
    rng = np.random.default_rng(1)
    gt = _pose(random_rotation(rng))
    wrong = [_turned(gt, d, axis) for d, axis in zip((40, 70, 100, 130, 160, 60), np.eye(3).tolist() * 2)]
    right = _turned(gt, 5.0)
    scored = np.stack(wrong + [_turned(gt, 90.0, (1, 1, 0))] * 5 + [right])  # 6 hypotheses, 6 flips (the last right)
    for seed in range(5):
        poses, kind = pipeline_poses(scored, 6, _turned(gt, 45.0), gt, box_mesh, np.random.default_rng(seed), cfg)
        err = _errors_deg(poses, gt)
        assert poses.shape == (8, 4, 4) and kind.shape == (8,)
        assert (kind == KIND["final"]).sum() == 1 and abs(err[kind == KIND["final"]][0] - 45.0) < 1e-6
        assert (err < 15.0).sum() == 1 and kind[err < 15.0][0] == KIND["flip"]  # the right flip is always kept
        assert (kind == KIND["synthetic"]).sum() == 0
    poses, kind = pipeline_poses(scored[:3], 3, None, gt, box_mesh, rng, cfg)  # a failed estimate, 3 scored
    assert (kind == KIND["hypothesis"]).sum() == 3 and (kind == KIND["synthetic"]).sum() == 5
    assert (kind == KIND["final"]).sum() == 0


def test_verifier_model_setting_is_checked_and_picks_the_file(tmp_path):
    from refpose_cv import EstimatorConfig
    from refpose_cv.verifier import HeadVerifier, default_verifier_path

    assert EstimatorConfig().verifier_path() == default_verifier_path().with_name("verifier_v2.onnx")  # sixth session
    assert EstimatorConfig(verifier_model="verifier.onnx").verifier_path() == default_verifier_path()
    assert EstimatorConfig(verifier_model="verifier_v2.onnx").verifier_path().name == "verifier_v2.onnx"
    assert EstimatorConfig(verifier_model=str(tmp_path / "v.onnx")).verifier_path() == tmp_path / "v.onnx"
    with pytest.raises(InputError, match="verifier_model.*'verifier_v9.onnx'"):  # v3 is shipped (twelfth session)
        EstimatorConfig(verifier_model="verifier_v9.onnx")
    for bad in ("", 3, None):
        with pytest.raises(TypeError, match="verifier_model"):
            EstimatorConfig(verifier_model=bad)
    with pytest.raises(ModelNotFoundError, match="verifier_model"):  # a path is checked when it is opened
        HeadVerifier(model_path=tmp_path / "missing.onnx", argument="verifier_model")


def test_estimator_opens_the_chosen_verifier(renderer, box_mesh, tmp_path):
    """verifier_model picks the network the estimate's verifier runs: v2's logits are not v1's on the same
    hypotheses; the trace's verifier_query holds every pose it scored."""
    from helpers import synthetic_query
    from refpose_cv import EstimatorConfig, PoseEstimator
    from refpose_cv.crop import bbox_from_mask

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(6))
    base = EstimatorConfig(n_templates=64, keypoint_hypotheses=0)
    logits = {}
    for name in ("verifier.onnx", "verifier_v2.onnx"):
        with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path,
                           config=base.with_(verifier_model=name)) as est:
            trace = {}
            assert est.estimate(img, K, bbox=bbox_from_mask(mask), mask=mask, trace=trace).success
            poses, scored = trace["verifier_query"].scored()
            assert len(poses) >= len(trace["hypotheses"]) and scored.shape == (len(poses),)
            np.testing.assert_array_equal(scored[:len(trace["hypotheses"])], trace["verifier"])
            logits[name] = np.asarray(trace["verifier"])
    assert not np.allclose(logits["verifier.onnx"], logits["verifier_v2.onnx"])
