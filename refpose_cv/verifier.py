"""A verifier for the final choice among refined hypotheses (issue 9, item 3).

After every hypothesis has had its first ``hypothesis_iterations`` refinement iterations, the pipeline keeps
the one whose render agrees best with the query's outline (plus, box only, the encoder similarity). Those
scores see edges and silhouettes; they do not tell a pose from its silhouette-keeping flip, and the diagnosis
counts many targets whose good candidate was among the hypotheses but lost ("not_chosen").

:class:`HeadVerifier` scores each hypothesis by the *selection head* this project trained
(:mod:`refpose_cv.selection.encoder_head`, ``models_onnx/selection_head.onnx``), with no training of its own:
the hypothesis is rendered in the query crop exactly as a template would be (same crop side and enlargement,
on black, :data:`~refpose_cv.templates.TEMPLATE_LIGHT`), encoded by the frozen encoder the selector already
holds, and the head's input is built from the query's and the render's features at in-plane angle 0 (the
render is already in the query's frame). The head was trained to say "this template is within reach of the
truth"; for a render at the hypothesis itself, that is "this hypothesis is right". The same network trained on
such renders (:mod:`refpose_cv.training.verifier_data`: hypotheses near the truth, its silhouette-keeping flips
and poses far off, on training objects only) is ``models_onnx/verifier.onnx`` (``model_path`` of the verifier).

Poses are ``cam_from_obj`` (4, 4) float64, mm; boxes [x, y, w, h] pixels.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from .crop import crop_image, make_crop
from .errors import InputError
from .mesh import Mesh
from .render import Renderer
from .onnx_session import OnnxModel, open_model
from .selection.base import QueryCrop
from .selection.encoder_head import HeadNotFoundError, default_head_path, pair_inputs
from .templates import TEMPLATE_LIGHT

__all__ = ["HeadVerifier", "QueryVerifier", "selection_encoder_of", "verifier_inputs", "default_verifier_path"]

_MAP = "feat16"


def default_verifier_path() -> Path:
    """The installed ``models_onnx/verifier.onnx`` (the first learned verifier, ``refpose train verifier``; the
    estimator's default is ``EstimatorConfig.verifier_model``, ``verifier_v2.onnx`` since the sixth session)."""
    from models_onnx import model_path

    return model_path("verifier.onnx")


def selection_encoder_of(selector):
    """The :class:`~refpose_cv.selection.encoder_selector.EncoderSelector` computing "feat16" (alone or with
    "feat8": ``encoder_output="both"``) that ``selector`` is or holds (``encoder_head`` holds one), else None."""
    for cand in (selector, getattr(selector, "encoder", None)):
        if hasattr(cand, "query_features") and _MAP in tuple(getattr(cand, "maps", ())):
            return cand
    return None


class HeadVerifier(OnnxModel):
    """Scores refined hypotheses by the selection head's logit on their renders.

    Parameters
    ----------
    encoder : an open EncoderSelector on "feat16" to borrow (not closed here), or None to open one of its own
        (closed with this verifier) with ``input_size`` on ``encoder_model`` (None: the shipped encoder).
    model_path : the network's ONNX file (inputs ``pairs``, ``prior``; output ``logit``): default the shipped
        selection head ``models_onnx/selection_head.onnx``; :func:`default_verifier_path` for the learned verifier.
    crop_size, enlarge : the query crop (and the templates'): side in pixels and enlargement of the box.
    threads : onnxruntime intra-op threads of the head.
    argument : the name a missing or unreadable ``model_path`` is reported under (e.g. the config field).
    """

    def __init__(self, encoder=None, *, model_path=None, crop_size: int = 256, enlarge: float = 1.4,
                 input_size: int = 128, threads: int = 1, argument: str = "model_path", encoder_model=None):
        if not (isinstance(crop_size, (int, np.integer)) and crop_size >= 16) or not float(enlarge) >= 1.0:
            raise InputError(f"crop_size, enlarge: expected an int >= 16 and a factor >= 1, got {crop_size!r}, "
                             f"{enlarge!r}")
        path = Path(model_path) if model_path is not None else default_head_path()
        self._hold(net=open_model(path, what="the verifier's network", threads=threads, allow_spinning=False,
                                  argument=argument,
                                  hint="the learned verifier: 'refpose train verifier --install' (extra 'train')",
                                  error=HeadNotFoundError))
        self._own = None
        if encoder is None:
            from .selection.encoder_selector import EncoderSelector

            encoder = self._own = EncoderSelector(output=_MAP, input_size=input_size, encoder_model=encoder_model)
        elif selection_encoder_of(encoder) is not encoder:
            self.close()
            raise InputError("encoder: expected an EncoderSelector computing 'feat16'")
        self.encoder = encoder
        self.crop_size, self.enlarge = int(crop_size), float(enlarge)

    def close(self) -> None:
        """Close the network's session and the encoder when it is this verifier's own. Safe to call twice."""
        super().close()
        if getattr(self, "_own", None) is not None:
            self._own.close()
            self._own = None

    def score(self, image_bgr: np.ndarray, K: np.ndarray, mask: Optional[np.ndarray], bbox, mesh: Mesh,
              renderer: Renderer, poses: Sequence[np.ndarray]) -> np.ndarray:
        """The head's logit for each pose: high when its render matches the query.

        Parameters
        ----------
        image_bgr : (H, W, 3) uint8 BGR; K : (3, 3) its camera; mask : (H, W) bool object mask (given or
            estimated) or None; bbox : [x, y, w, h] the detection box the query crop is made around, px.
        mesh, renderer : the object (mm) and the renderer; poses : n (4, 4) ``cam_from_obj``, mm.

        Returns
        -------
        (n,) float64 logits (0 entries for n = 0).
        """
        self._live("net")
        if len(poses) == 0:
            return np.zeros(0, np.float64)
        return self.for_query(image_bgr, K, mask, bbox, mesh, renderer).score(poses)

    def for_query(self, image_bgr: np.ndarray, K: np.ndarray, mask: Optional[np.ndarray], bbox, mesh: Mesh,
                  renderer: Renderer) -> "QueryVerifier":
        """A :class:`QueryVerifier` of one query and object (arguments as :meth:`score`): it encodes the query crop
        once and remembers each pose's logit, for the several calls of one estimate."""
        return QueryVerifier(self, image_bgr, K, mask, bbox, mesh, renderer)


class QueryVerifier:
    """The verifier's logits for one query and object, the query crop encoded once and every pose scored once.

    One estimate asks the verifier up to four times (its hypotheses, two flip families, the recheck's family),
    always about the same query crop, and a flip family's first member is a hypothesis already scored. A pose's
    logit does not depend on the other poses of its batch (each render, its encoding and the head's row are
    computed alone; ``tests/test_speed5.py`` checks it bit for bit), so remembering it changes no result.
    Built by :meth:`HeadVerifier.for_query`; lives as long as the estimate.
    """

    def __init__(self, verifier: HeadVerifier, image_bgr, K, mask, bbox, mesh: Mesh, renderer: Renderer):
        self.verifier, self.mesh, self.renderer = verifier, mesh, renderer
        self.crop = make_crop(bbox, K, size=verifier.crop_size, enlarge=verifier.enlarge)
        q_mask = None if mask is None else crop_image(mask, self.crop, interpolation=cv2.INTER_NEAREST).astype(bool)
        self.query = QueryCrop(crop_image(image_bgr, self.crop), q_mask)
        self._query_features = None
        self._logits: dict = {}
        self._poses: dict = {}  # the same keys -> the pose
        self.encoded = 0  # poses rendered and encoded so far (the memo's misses)

    def score(self, poses: Sequence[np.ndarray]) -> np.ndarray:
        """(n,) float64 logits of n (4, 4) ``cam_from_obj`` poses (mm); the poses not seen before are rendered
        and encoded in one batch."""
        session = self.verifier._live("net")
        poses = [np.asarray(p, np.float64) for p in poses]
        keys = [p.tobytes() for p in poses]
        new = list(dict.fromkeys(k for k in keys if k not in self._logits))
        if new:
            if self._query_features is None:
                self._query_features = self.verifier.encoder.query_features(self.query, np.zeros(1))[_MAP]
            first = {k: p for k, p in zip(keys, poses)}
            x = verifier_inputs(self.verifier.encoder, self.query, self.crop.K, self.mesh, self.renderer,
                                [first[k] for k in new], query_features=self._query_features)
            # prior 0: every render is scored as the best training-free pair would be (no table to standardise in).
            logits = session.run(["logit"], {"pairs": x, "prior": np.zeros(len(x), np.float32)})[0]
            self._logits.update(zip(new, np.asarray(logits, np.float64).reshape(-1)))
            self._poses.update((k, first[k]) for k in new)
            self.encoded += len(new)
        return np.array([self._logits[k] for k in keys], np.float64)

    def scored(self) -> tuple:
        """Every pose scored so far, in the order first seen: ((n, 4, 4) float64 ``cam_from_obj`` mm, (n,) float64
        logits); the pipeline's own hypotheses and flip candidates (:mod:`refpose_cv.training.verifier_data`)."""
        if not self._poses:
            return np.zeros((0, 4, 4)), np.zeros(0)
        return np.stack(list(self._poses.values())), np.array([self._logits[k] for k in self._poses], np.float64)


def verifier_inputs(encoder, query: QueryCrop, K_crop: np.ndarray, mesh: Mesh, renderer: Renderer,
                    poses: Sequence[np.ndarray], *, query_features: Optional[tuple] = None) -> np.ndarray:
    """The head's input (:func:`~refpose_cv.selection.encoder_head.pair_inputs`) for each pose's render in the
    query crop, against the query at in-plane angle 0.

    Parameters
    ----------
    encoder : an open EncoderSelector on "feat16".
    query : the query crop (S, S, 3) uint8 BGR and its (S, S) bool mask or None.
    K_crop : (3, 3) the crop's camera; poses : n >= 1 (4, 4) ``cam_from_obj``, mm.
    query_features : ``encoder.query_features(query, [0])["feat16"]`` when computed before.

    Returns
    -------
    (n, 27, h, w) float32: the renders (on black, template light) are encoded as templates are, so a render at
    the true pose looks to the head like the right template at the right in-plane angle.
    """
    size = query.image.shape[0]
    # The query at in-plane angle 0: the renders are drawn in the query's own crop, so no rotation is needed.
    q, weight = query_features if query_features is not None else encoder.query_features(query, np.zeros(1))[_MAP]
    renders = renderer.render_many(mesh, [np.asarray(p, np.float64) for p in poses], K_crop, (size, size),
                                   light=TEMPLATE_LIGHT)
    feats = encoder.template_features(np.stack([r.rgb for r in renders]), np.stack([r.mask for r in renders]))
    n = len(renders)
    return pair_inputs(q, weight, feats[f"enc_feat_{_MAP}"], feats[f"enc_mask_{_MAP}"], np.zeros(n, np.int64),
                       np.arange(n), side=encoder.encoder.feature_size)
