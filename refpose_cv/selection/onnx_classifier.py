"""The learned template classifier (paper Sec. 3, template selection), run by onnxruntime on the CPU.

The network predicts, for a (query rotated by an in-plane angle, template) pair, the logit of
"DIS optical flow from this query to this template will be accurate" (labels:
:mod:`refpose_cv.training.labels`). One encoder is shared by query and template images; a local
correlation volume between their feature maps plus both feature maps go through a small CNN head
to one logit. Template features are computed once per template bank and cached with it.

In-plane rotation is scored by the network, not searched separately: the query crop is rotated by
the candidate's angle before encoding, exactly as DIS sees it in :func:`refpose_cv.coarse.coarse_pose`
(DIS does not survive large in-plane rotations, so the angle is part of what makes flow accurate).
Scoring all A x N = 36 x 128 pairs with a network is too slow for the CPU budget, so the classical
score prunes the table to its ``top_p`` best pairs and the network rescores those; the rest keep the
classical order below every rescored pair.

The ONNX graph (``models_onnx/template_classifier.onnx``, built by :mod:`refpose_cv.training`):

- inputs ``query_images`` (B, 4, s, s) float32 in [0, 255] (channels: locally normalised gray, B, G,
  R; see :func:`network_input`), ``template_features`` (N, C, h, w) float32, ``pair_query`` (P,)
  int64 and ``pair_template`` (P,) int64 (which query image and template each pair uses);
- outputs ``logits`` (P,) float32 and ``query_features`` (B, C, h, w) float32 (the encoder's output,
  also used to featurise templates).

No torch here: only numpy, OpenCV and onnxruntime.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..errors import InputError
from ..onnx_session import ModelNotFoundError, OnnxModel, file_digest, open_model
from ..crop import ImageQuery
from ..photometric import local_normalize, to_gray
from .base import rotate_about_center
from .classical import ClassicalSelector

__all__ = ["OnnxSelector", "ModelNotFoundError", "network_input", "default_model_path"]

_FEATURE_KEY = "onnx_tc_features"


def default_model_path() -> Path:
    """The installed ``models_onnx/template_classifier.onnx``."""
    from models_onnx import model_path

    return model_path("template_classifier.onnx")


def network_input(rgb: np.ndarray, angle: float, size: int, *, normalized: Optional[np.ndarray] = None) -> np.ndarray:
    """The classifier's view of one crop: (4, size, size) uint8.

    Channel 0 is ``local_normalize(to_gray(rgb))`` (the image DIS sees), channels 1-3 are B, G, R;
    all are computed on the full crop, rotated about its centre by ``angle`` (radians, as
    :func:`~refpose_cv.selection.rotate_about_center`) and then area-downsampled to ``size``.

    Parameters
    ----------
    rgb : (S, S, 3) uint8 BGR crop.
    angle : in-plane angle, radians (0 for templates).
    size : network input side s.
    normalized : (S, S) uint8, ``local_normalize(to_gray(rgb))`` when already computed.
    """
    x = np.dstack([local_normalize(to_gray(rgb)) if normalized is None else normalized, rgb])
    if angle != 0.0:
        x = rotate_about_center(x, angle)
    x = cv2.resize(x, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


class OnnxSelector(OnnxModel):
    """Template selector backed by the learned ONNX classifier.

    Parameters
    ----------
    model_path : ONNX file; default the shipped ``models_onnx/template_classifier.onnx``.
    top_p : (angle, template) pairs of the classical score that the network rescores (P).
    intra_op_num_threads : onnxruntime threads (2: the project's CPU budget).
    classical : the pruning selector (default :class:`ClassicalSelector` with its defaults).
    classical_weight : weight of the classical score (standardised over the top P) added to the
        network's logit; 0 ranks the top P by the network alone.

    The onnxruntime session is created here and freed by :meth:`close` (or ``with``).
    """

    name = "onnx"

    def __init__(self, model_path=None, *, top_p: int = 96, intra_op_num_threads: int = 2,
                 classical: Optional[ClassicalSelector] = None, classical_weight: float = 0.0):
        path = Path(model_path) if model_path is not None else default_model_path()
        if int(top_p) < 1:
            raise InputError(f"top_p: expected a positive number of pairs, got {top_p!r}")
        if int(intra_op_num_threads) < 1:
            raise InputError(f"intra_op_num_threads: expected >= 1, got {intra_op_num_threads!r}")
        self._hold(classifier=open_model(
            path, what="the template classifier", threads=intra_op_num_threads,
            hint="train it with 'refpose train classifier --out DIR' (extra 'train') or use selector='classical'"))
        meta = self._live("classifier").get_modelmeta().custom_metadata_map
        self.input_size = int(meta.get("input_size", 64))
        self.model_path = path
        self.top_p = int(top_p)
        self.classical_weight = float(classical_weight)
        self.classical = classical if classical is not None else ClassicalSelector()
        self._digest = file_digest(path)

    def _run(self, feeds: dict) -> list:
        return self._live("classifier").run(["logits", "query_features"], feeds)

    # -- the selector interface -------------------------------------------------------
    def cache_params(self) -> dict:
        """What the cached template features depend on: the model file and the pruning selector."""
        inner = getattr(self.classical, "cache_params", None)
        params = {"model": self._digest, "input_size": self.input_size, "top_p": self.top_p}
        params["classical"] = inner() if inner is not None else repr(self.classical)
        return params

    def encode(self, images: np.ndarray) -> np.ndarray:
        """Encoder features (B, C, h, w) float32 of network inputs ``images`` (B, 4, s, s) uint8."""
        x = np.ascontiguousarray(images, dtype=np.float32)
        dummy = np.zeros((1,) + self._feature_shape(), np.float32)
        zero = np.zeros(1, np.int64)
        return self._run({"query_images": x, "template_features": dummy, "pair_query": zero,
                          "pair_template": zero})[1]

    def _feature_shape(self) -> tuple:
        """(C, h, w) of the encoder's features: fixed in the graph's ``template_features`` input."""
        dims = [i for i in self._live("classifier").get_inputs() if i.name == "template_features"][0].shape[1:]
        return tuple(int(d) for d in dims)

    def template_features(self, rgbs: np.ndarray, masks: np.ndarray) -> dict:
        """Classical features (for pruning) plus the encoder's features of the N templates."""
        rgbs = np.asarray(rgbs)
        if rgbs.ndim != 4 or rgbs.shape[-1] != 3:
            raise InputError(f"rgbs: expected (N, S, S, 3) uint8 BGR, got shape {rgbs.shape}")
        feats = dict(self.classical.template_features(rgbs, masks))
        x = np.stack([network_input(r, 0.0, self.input_size) for r in rgbs])
        enc = np.concatenate([self.encode(x[i:i + 64]) for i in range(0, len(x), 64)])
        feats[_FEATURE_KEY] = enc.astype(np.float16)  # half the cache size, no measurable score change
        return feats

    def score(self, query: ImageQuery, features: dict, angles: np.ndarray) -> np.ndarray:
        """Scores (A, N) float32: network logits on the classical top-P pairs, the rest below them."""
        if _FEATURE_KEY not in features:
            raise InputError(f"features: no '{_FEATURE_KEY}' entry; the template bank was built by another selector")
        base = self.classical.score(query, features, angles)
        A, N = base.shape
        p = min(self.top_p, base.size)
        top = np.argpartition(-base.ravel(), p - 1)[:p]
        a_idx, t_idx = np.divmod(top, N)
        used, q_of_pair = np.unique(a_idx, return_inverse=True)
        q_norm = local_normalize(to_gray(query.image))
        q_imgs = np.stack([network_input(query.image, float(angles[a]), self.input_size, normalized=q_norm)
                           for a in used])
        tfeat = np.ascontiguousarray(features[_FEATURE_KEY], dtype=np.float32)
        logits = self._run({"query_images": q_imgs.astype(np.float32), "template_features": tfeat,
                            "pair_query": q_of_pair.astype(np.int64), "pair_template": t_idx.astype(np.int64)})[0]
        logits = np.asarray(logits, np.float32).reshape(-1)
        if self.classical_weight:
            b = base.ravel()[top]
            logits = logits + self.classical_weight * (b - b.mean()) / max(float(b.std()), 1e-6)
        # Pairs outside the top P keep the classical order, below every rescored pair.
        rest = base - base.max() + (logits.min() - 1.0)
        out = rest.astype(np.float32)
        out.ravel()[top] = logits
        return out
