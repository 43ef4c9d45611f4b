"""Re-ranking the encoder selector's best pairs with a small learned head (ONNX, trained by this project).

The training-free :class:`~refpose_cv.selection.encoder_selector.EncoderSelector` scores every (in-plane angle,
template) pair by one number, the mean cosine similarity of aligned feature cells. Its ``top_k`` best pairs are
rescored here by ``models_onnx/selection_head.onnx`` (made by :mod:`refpose_cv.training.head_train`, card
``models_onnx/selection_head.md``), a small CNN that sees, per pair:

- a local correlation volume: each query feature cell (stride 16) against the template's cells in a
  ``(2r+1) x (2r+1)`` window around the same place, so a slightly misplaced or rescaled match still counts
  (in the spirit of the paper's classifier on correlation volume + context);
- the template's silhouette fraction per cell and the query's mask weight per cell (context).

The head's logit replaces the training-free score of those pairs (optionally plus ``prior_weight`` times the
standardised training-free score); the other pairs keep their order below them. Optionally (``colour``,
:mod:`refpose_cv.selection.colour_layout`) a training-free colour-layout term is added to the standardised
logits of those pairs. No torch here.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import numpy as np

from ..crop import ImageQuery
from ..errors import InputError
from ..onnx_session import ModelNotFoundError, OnnxModel, file_digest, open_model
from .encoder_selector import EncoderSelector, standardize

log = logging.getLogger(__name__)

__all__ = ["EncoderHeadSelector", "HeadNotFoundError", "pair_inputs", "pair_prior", "top_pairs", "rerank",
           "default_head_path", "HEAD_RADIUS", "encoder_metadata"]

HEAD_RADIUS = 2
"""Window radius r of the correlation volume, in stride-16 cells (5 x 5 window: 25 channels)."""

_MAP = "feat16"
_CHUNK = 512  # pairs per head run in EncoderHeadSelector.score


class HeadNotFoundError(ModelNotFoundError):
    """The selection head's ONNX file is missing or unreadable."""


def default_head_path() -> Path:
    """The installed ``models_onnx/selection_head.onnx``."""
    from models_onnx import model_path

    return model_path("selection_head.onnx")


def pair_inputs(query_unit: np.ndarray, query_weight: np.ndarray, template_feat: np.ndarray,
                template_mask: np.ndarray, angle_idx: np.ndarray, template_idx: np.ndarray, *,
                side: int, radius: int = HEAD_RADIUS) -> np.ndarray:
    """The head's input for K (angle, template) pairs.

    Parameters
    ----------
    query_unit : (A, C, side*side) float32, unit query feature vectors per angle (``EncoderSelector.query_features``).
    query_weight : (A, side*side) float32, the query's cell weights (mask) per angle.
    template_feat : (N, C*side*side) float16/32, unit template features times the silhouette fraction.
    template_mask : (N, side*side) float32, the template's silhouette fraction per cell.
    angle_idx, template_idx : (K,) int, the pairs.
    side : feature map side h = w.
    radius : window radius r.

    Returns
    -------
    (K, (2r+1)^2 + 2, side, side) float32: the correlation of each query cell with the template's cells at
    offsets (dy, dx) in [-r, r]^2 (row-major), then the template silhouette and the query weight.
    """
    a, n = np.asarray(angle_idx, np.int64), np.asarray(template_idx, np.int64)
    if a.shape != n.shape or a.ndim != 1:
        raise InputError(f"angle_idx, template_idx: expected two (K,) arrays, got {a.shape} and {n.shape}")
    C = query_unit.shape[1]
    q = query_unit[a].reshape(len(a), C, side, side).astype(np.float32)
    t = np.asarray(template_feat[n], np.float32).reshape(len(n), C, side, side)
    tp = np.pad(t, ((0, 0), (0, 0), (radius, radius), (radius, radius)))
    out = np.empty((len(a), (2 * radius + 1) ** 2 + 2, side, side), np.float32)
    j = 0
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            win = tp[:, :, radius + dy:radius + dy + side, radius + dx:radius + dx + side]
            out[:, j] = np.einsum("kchw,kchw->khw", q, win)
            j += 1
    out[:, j] = np.asarray(template_mask[n], np.float32).reshape(len(n), side, side)
    out[:, j + 1] = np.asarray(query_weight[a], np.float32).reshape(len(a), side, side)
    return out


def pair_prior(base_z_top: np.ndarray) -> np.ndarray:
    """The head's ``prior`` input: the standardised training-free scores of the top-K pairs (..., K), best
    first, minus the best one's (so (..., K) float32 values <= 0, 0 for the best pair)."""
    z = np.asarray(base_z_top, np.float32)
    return z - z[..., :1]


def top_pairs(scores: np.ndarray, k: int) -> np.ndarray:
    """Flat indices (min(k, A*N),) of the ``k`` best entries of a (A, N) score table, best first."""
    flat = scores.ravel()
    k = min(int(k), flat.size)
    top = np.argpartition(-flat, k - 1)[:k]
    return top[np.argsort(-flat[top], kind="stable")]


def rerank(base: np.ndarray, top: np.ndarray, head_scores: np.ndarray) -> np.ndarray:
    """A (A, N) float32 table in which the ``top`` pairs rank by ``head_scores`` above every other pair, and the
    others keep the order of ``base``."""
    z = standardize(base)
    out = z - float(z.max()) - 1.0
    h = np.asarray(head_scores, np.float64)
    out.flat[top] = (h - h.min()).astype(np.float32)
    return out


def encoder_metadata(encoder_model: str) -> dict:
    """What an exported head records of the encoder it was trained on: ``encoder_model`` (the file name) and
    ``encoder_digest`` (:func:`~refpose_cv.onnx_session.file_digest` of the file; a shipped name or a path, as
    ``EstimatorConfig.encoder_model``)."""
    from ..config import model_file

    path = model_file(encoder_model)
    return {"encoder_model": path.name, "encoder_digest": file_digest(path)}


def _warn_other_encoder(meta: dict, encoder, head_path: Path) -> None:
    """Log a warning when the head at ``head_path`` (its ONNX metadata ``meta``) was trained on another encoder
    than ``encoder`` (an :class:`~refpose_cv.encoder.AppearanceEncoder`): its logits on other features are not
    what it learned, and poses get worse (sixteenth session: head v2 on EfficientNet-Lite0's features lost AR).
    A head without ``encoder_digest`` (v1-v5) was trained on the shipped MobileNetV2 encoder."""
    trained = meta.get("encoder_digest")
    if trained is None:
        from ..encoder import default_encoder_path

        default = default_encoder_path()  # hashed again only when the encoder is another file
        same = Path(encoder.model_path).resolve() == default.resolve()
        trained = encoder.digest if same else file_digest(default)
    if trained != encoder.digest:
        log.warning("selection head %s was trained on encoder %s (digest %s), not on %s (digest %s): its scores "
                    "are off on these features; set encoder_model to the head's encoder or train a head on this one",
                    head_path.name, meta.get("encoder_model", "appearance_encoder.onnx"), trained,
                    encoder.model_path.name, encoder.digest)


class EncoderHeadSelector(OnnxModel):
    """The encoder selector's ``top_k`` pairs re-ranked by the learned selection head.

    Parameters
    ----------
    encoder : an :class:`~refpose_cv.selection.encoder_selector.EncoderSelector` comparing "feat16" (or "both":
        its order, the mean of both maps' similarities, chooses the pairs; the head reads the stride-16 ones) with
        ``angle_stride`` 1 (closed with this selector), or None for the default one.
    model_path : the head's ONNX file; default the shipped ``models_onnx/selection_head.onnx``.
    top_k : pairs re-ranked (the rest keep the training-free order below them).
    prior_weight : weight of the standardised training-free score added to the head's logit (0: the logit alone).
    threads : onnxruntime intra-op threads.
    colour : a :class:`~refpose_cv.selection.colour_layout.ColourLayout` whose term re-ranks the top pairs with
        the head (its template cells are cached with the encoder's features), or None (off).
    """

    name = "encoder_head"

    def __init__(self, encoder: Optional[EncoderSelector] = None, *, model_path=None, top_k: int = 32,
                 prior_weight: float = 0.0, threads: int = 2, colour=None):
        if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)) or top_k < 1:
            raise InputError(f"top_k: expected an integer >= 1, got {top_k!r}")
        if not np.isfinite(prior_weight) or prior_weight < 0:
            raise InputError(f"prior_weight: expected a finite weight >= 0, got {prior_weight!r}")
        path = Path(model_path) if model_path is not None else default_head_path()
        self._hold(head=open_model(path, what="the selection head", threads=threads, allow_spinning=False,
                                   hint="train it with 'refpose train head' (extra 'train')", error=HeadNotFoundError))
        self.encoder = encoder if encoder is not None else EncoderSelector(output="feat16")
        # "both" (feat8 + feat16): the training-free order (the head's pool and prior) is the mean of the two
        # maps' similarities; the head still reads the stride-16 features.
        if _MAP not in self.encoder.maps or self.encoder.angle_stride != 1:
            self.close()
            raise InputError(f"encoder: the head needs an EncoderSelector on 'feat16' or 'both' with angle_stride 1, "
                             f"got maps {self.encoder.maps} and angle_stride {self.encoder.angle_stride}")
        self.model_path, self.digest = path, file_digest(path)
        _warn_other_encoder(self._live("head").get_modelmeta().custom_metadata_map, self.encoder.encoder, path)
        self.top_k, self.prior_weight = int(top_k), float(prior_weight)
        self.colour = colour

    def close(self) -> None:
        """Close the head's and the encoder's sessions. Safe to call twice."""
        super().close()
        if getattr(self, "encoder", None) is not None:
            self.encoder.close()

    def cache_params(self) -> dict:
        """The cached template features are the encoder's (the head runs at scoring time only), with the colour
        term's cells when it is on."""
        if self.colour is None:
            return self.encoder.cache_params()
        return {**self.encoder.cache_params(), "colour": self.colour.cache_params()}

    @property
    def cache_name(self) -> str:
        """The name the template cache is keyed by: the encoder's, whose banks this selector reads as they are."""
        return self.encoder.name

    def template_features(self, rgbs: np.ndarray, masks: np.ndarray) -> dict:
        feats = self.encoder.template_features(rgbs, masks)
        return feats if self.colour is None else {**feats, **self.colour.template_features(rgbs, masks)}

    def head_logits(self, inputs: np.ndarray, prior: np.ndarray) -> np.ndarray:
        """Logits (K,) float32 of :func:`pair_inputs` rows (K, 27, h, w) and their :func:`pair_prior` (K,)."""
        session = self._live("head")
        x = np.ascontiguousarray(inputs, np.float32)
        if x.ndim != 4 or x.shape[1] != (2 * HEAD_RADIUS + 1) ** 2 + 2:
            raise InputError(f"inputs: expected (K, {(2 * HEAD_RADIUS + 1) ** 2 + 2}, h, w) float32, got {x.shape}")
        p = np.ascontiguousarray(prior, np.float32).reshape(-1)
        if len(p) != len(x):
            raise InputError(f"prior: expected ({len(x)},) values, one per pair, got {len(p)}")
        if len(x) == 0:
            return np.zeros(0, np.float32)
        return session.run(["logit"], {"pairs": x, "prior": p})[0].reshape(-1).astype(np.float32)

    def score(self, query: ImageQuery, features: dict, angles: np.ndarray) -> np.ndarray:
        """Scores (A, N) float32: the top ``top_k`` pairs of the training-free table by the head's logit (+ the
        weighted standardised training-free score), above the others in their training-free order."""
        qf = self.encoder.query_features(query, np.asarray(angles, np.float64))
        base = self.encoder.score_query_features(qf, features)
        top = top_pairs(base, self.top_k)
        a, n = np.divmod(top, base.shape[1])
        q, weight = qf[_MAP]
        side = self.encoder.encoder.feature_size
        z_top = standardize(base).ravel()[top]
        prior = pair_prior(z_top)
        # In chunks: the inputs of a long list (all A x N pairs: ~0.5 GB at once) stay small; the head scores
        # each pair on its own, so the logits do not depend on the chunking.
        head = np.empty(len(top), np.float64)
        for i in range(0, len(top), _CHUNK):
            s = slice(i, i + _CHUNK)
            x = pair_inputs(q, weight, features[f"enc_feat_{_MAP}"], features[f"enc_mask_{_MAP}"], a[s], n[s],
                            side=side)
            head[s] = self.head_logits(x, prior[s])
        if self.prior_weight:
            head = head + self.prior_weight * z_top
        if self.colour is not None:
            head = standardize(head) + self.colour.params.weight * self.colour.pair_scores(
                query.image, query.mask, angles, a, n, features)
        return rerank(base, top, head)
