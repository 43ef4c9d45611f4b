"""Verifier v3 (issue 9 item 3, twelfth session): the shipped file resolves by name, loads and scores.
Real renders, real ONNX sessions."""

import numpy as np
import onnxruntime as ort

from helpers import synthetic_query
from refpose_cv import EstimatorConfig
from refpose_cv.crop import bbox_from_mask
from refpose_cv.verifier import HeadVerifier, default_verifier_path


def test_verifier_v3_is_shipped_and_named_by_its_file():
    """The bare name resolves to the shipped file (next to v1 and v2), a verifier export of the trainer's with
    the verifier's graph: inputs ``pairs`` (B, 27, 8, 8) and ``prior``, output ``logit``."""
    path = EstimatorConfig(verifier_model="verifier_v3.onnx").verifier_path()
    assert path == default_verifier_path().with_name("verifier_v3.onnx") and path.is_file()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["model"] == "verifier" and meta["input_builder"] == "refpose_cv.verifier.verifier_inputs"
    assert [(i.name, i.shape[1:]) for i in sess.get_inputs()] == [("pairs", [27, 8, 8]), ("prior", [])]
    assert [o.name for o in sess.get_outputs()] == ["logit"]


def test_verifier_v3_scores_and_is_not_v2(renderer, box_mesh):
    """v3 scores renders of a query's poses with finite logits that are not v2's (another network)."""
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(6))
    poses = [T, T @ np.diag([-1.0, -1.0, 1.0, 1.0])]  # the truth and its turn by 180 degrees about z
    logits = {}
    for name in ("verifier_v2.onnx", "verifier_v3.onnx"):
        with HeadVerifier(model_path=EstimatorConfig(verifier_model=name).verifier_path()) as v:
            logits[name] = v.score(img, K, mask, bbox_from_mask(mask), box_mesh, renderer, poses)
    assert logits["verifier_v3.onnx"].shape == (2,) and np.all(np.isfinite(logits["verifier_v3.onnx"]))
    assert not np.allclose(logits["verifier_v2.onnx"], logits["verifier_v3.onnx"])
