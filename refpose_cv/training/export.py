"""Export of the trained template classifier to ONNX (the graph :class:`~refpose_cv.selection.OnnxSelector` runs)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from .labels import EPE_PX, MIN_COVISIBLE
from .model import PairScorer, TemplateClassifier
from .onnx_metadata import write_metadata

__all__ = ["export_onnx"]

log = logging.getLogger(__name__)


def export_onnx(checkpoint, onnx_path, *, input_size: int = 64, metadata: dict | None = None) -> Path:
    """Write ``onnx_path`` from a ``best.pt``/``checkpoint.pt`` and check it against torch with onnxruntime.

    Inputs ``query_images`` (B, 4, s, s), ``template_features`` (N, C, h, w), ``pair_query`` (P,) and
    ``pair_template`` (P,) int64; outputs ``logits`` (P,) and ``query_features`` (B, C, h, w). B, N and
    P are dynamic. ``metadata`` (str -> str) goes into the model's metadata_props with the input size
    and the label definition.
    """
    from ..onnx_session import cpu_session

    onnx_path = Path(onnx_path)
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    model = TemplateClassifier()
    model.load_state_dict(state["model"])
    model.eval()
    scorer = PairScorer(model).eval()
    s = int(input_size)
    q = torch.rand(3, 4, s, s) * 255.0
    with torch.no_grad():
        tf = model.encoder(torch.rand(5, 4, s, s) * 255.0)
    pq = torch.tensor([0, 1, 2, 0], dtype=torch.int64)
    pt = torch.tensor([4, 0, 1, 3], dtype=torch.int64)
    torch.onnx.export(
        scorer, (q, tf, pq, pt), str(onnx_path), dynamo=False, opset_version=17,
        input_names=["query_images", "template_features", "pair_query", "pair_template"],
        output_names=["logits", "query_features"],
        dynamic_axes={"query_images": {0: "B"}, "template_features": {0: "N"}, "pair_query": {0: "P"},
                      "pair_template": {0: "P"}, "logits": {0: "P"}, "query_features": {0: "B"}},
    )
    write_metadata(onnx_path, {"input_size": str(s), "input_channels": "local_normalize(gray), B, G, R; float32 0..255",
                               "label": f"median DIS EPE < {EPE_PX:g} px at 256 and covisible >= {MIN_COVISIBLE:g}",
                               "producer": "refpose_cv.training"}, metadata)
    # The exported graph must agree with torch.
    sess = cpu_session(onnx_path, threads=1)
    logits, feats = sess.run(None, {"query_images": q.numpy(), "template_features": tf.numpy(),
                                    "pair_query": pq.numpy(), "pair_template": pt.numpy()})
    with torch.no_grad():
        ref_logits, ref_feats = scorer(q, tf, pq, pt)
    err = max(float(np.abs(logits - ref_logits.numpy()).max()), float(np.abs(feats - ref_feats.numpy()).max()))
    if err > 1e-3:
        raise RuntimeError(f"ONNX export of {checkpoint} differs from torch by {err:g}")
    log.info("exported %s (%.2f MB, max |onnx - torch| %.2e)", onnx_path, onnx_path.stat().st_size / 1e6, err)
    return onnx_path
