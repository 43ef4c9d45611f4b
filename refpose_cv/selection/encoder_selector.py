"""Template selection by local similarity of frozen ImageNet features (training-free).

In the spirit of Nguyen et al., "Templates for 3D object pose estimation revisited" (CVPR 2022): the
templates and the query are encoded by the same frozen network (:class:`~refpose_cv.encoder.AppearanceEncoder`),
every feature vector is L2-normalised, and a (query, template) pair scores the mean cosine similarity of
their feature maps over the template's (downsampled) silhouette. Unlike the classical score, this sees the
object's printing and texture, not only its outline and edges.

In-plane rotation is searched on the query side as everywhere in the pipeline: the query crop is rotated
by each of the A angles and the A rotated crops are encoded in one batch. With a query mask (given or
estimated from the box), feature locations outside it weigh ``outside_weight`` (clutter there is not the
object's). The normalisation is by the template's silhouette, so a template whose silhouette falls where
the query has no object is not rewarded for it.

:class:`CombinedSelector` adds the classical score, each standardised over the (A, N) table.
"""

from __future__ import annotations

from typing import Literal, Optional

import cv2
import numpy as np

from ..closing import Closing
from ..crop import ImageQuery
from ..encoder import AppearanceEncoder
from ..errors import InputError
from .base import rotate_about_center
from .classical import ClassicalSelector

__all__ = ["EncoderSelector", "CombinedSelector", "standardize"]

_FEAT = "enc_feat"  # + "_<map>": (N, C*h*w) float16, unit feature vectors times the template's silhouette fraction
_MASK = "enc_mask"  # + "_<map>": (N, h*w) float32, the template's silhouette fraction per feature cell


def _unit(features: np.ndarray) -> np.ndarray:
    """(B, C, h, w) float32 -> the same with each location's C-vector L2-normalised."""
    return features / np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-6)


def _cells(masks: np.ndarray, side: int) -> np.ndarray:
    """(B, S, S) bool masks -> (B, side*side) float32 fraction of each feature cell inside the mask."""
    return np.stack([cv2.resize(m.astype(np.float32), (side, side), interpolation=cv2.INTER_AREA).ravel()
                     for m in masks]).astype(np.float32)


def standardize(scores: np.ndarray) -> np.ndarray:
    """A score table minus its mean, over its standard deviation (float32; constant tables give zeros)."""
    s = np.asarray(scores, np.float64)
    return ((s - s.mean()) / max(float(s.std()), 1e-9)).astype(np.float32)


class EncoderSelector(Closing):
    """Template selector: mean cosine similarity of frozen encoder features inside the template silhouette.

    Parameters
    ----------
    encoder : an open :class:`~refpose_cv.encoder.AppearanceEncoder` (owned by this selector and closed with
        it), or None to open the shipped one with ``input_size``.
    output : the feature map compared: "feat16" (stride 16), "feat8" (stride 8) or "both" (the mean of the two
        similarities; one run of the graph gives both). None: the given encoder's output ("feat16" otherwise).
    input_size : passed to the encoder when it is opened here.
    encoder_model : the ONNX file of the encoder opened here (None: the shipped default).
    outside_weight : weight, in [0, 1], of query feature cells outside the query's mask (when it has one);
        1 ignores the mask.
    black_background : with a query mask, set the query's pixels outside the (slightly dilated) mask to black
        before encoding, as the templates are rendered, so clutter does not reach the features at all.
    angle_stride : encode the query at every ``angle_stride``-th of the A angles only; each other angle takes the
        score of the nearest encoded one (cost / ``angle_stride``; the combined score's classical part still
        resolves every angle).
    """

    name = "encoder"

    def __init__(self, encoder: Optional[AppearanceEncoder] = None, *,
                 output: Optional[Literal["feat8", "feat16", "both"]] = None, input_size: int = 128,
                 outside_weight: float = 0.5, black_background: bool = False, angle_stride: int = 1,
                 encoder_model=None):
        if output not in (None, "feat8", "feat16", "both"):
            raise InputError(f"output: expected 'feat8', 'feat16' or 'both', got {output!r}")
        if not 0.0 <= float(outside_weight) <= 1.0:
            raise InputError(f"outside_weight: expected a weight in [0, 1], got {outside_weight!r}")
        if isinstance(angle_stride, bool) or not isinstance(angle_stride, (int, np.integer)) or angle_stride < 1:
            raise InputError(f"angle_stride: expected an integer >= 1, got {angle_stride!r}")
        single = output if output in ("feat8", "feat16") else "feat16"
        self.encoder = encoder if encoder is not None else AppearanceEncoder(encoder_model, output=single,
                                                                             input_size=input_size)
        self.maps = ("feat8", "feat16") if output == "both" else ((output or self.encoder.output),)
        self.outside_weight = float(outside_weight)
        self.black_background = bool(black_background)
        self.angle_stride = int(angle_stride)

    def close(self) -> None:
        """Close the encoder's session. Safe to call twice."""
        self.encoder.close()

    def cache_params(self) -> dict:
        """What the cached template features depend on: the encoder file's hash, its input size, the maps kept."""
        return {**self.encoder.cache_params(), "maps": list(self.maps), "version": 2}

    def template_features(self, rgbs: np.ndarray, masks: np.ndarray) -> dict:
        """Per map: unit feature vectors times the silhouette fraction ``enc_feat_<map>`` (N, C*h*w) float16,
        and the silhouette fraction per cell ``enc_mask_<map>`` (N, h*w) float32."""
        rgbs, masks = np.asarray(rgbs), np.asarray(masks)
        if rgbs.ndim != 4 or masks.shape != rgbs.shape[:3]:
            raise InputError(f"rgbs, masks: expected (N, S, S, 3) and (N, S, S), got {rgbs.shape} and {masks.shape}")
        out = {}
        for name, f in self.encoder.encode_maps(rgbs, self.maps).items():
            f = _unit(f)
            m = _cells(masks, f.shape[-1])
            kept = f.reshape(len(f), f.shape[1], -1) * m[:, None, :]
            out[f"{_FEAT}_{name}"] = kept.reshape(len(f), -1).astype(np.float16)
            out[f"{_MASK}_{name}"] = m
        return out

    def query_features(self, query: ImageQuery, angles: np.ndarray) -> dict:
        """Per map: unit features (A, C, h*w) float32 of the query rotated by each angle, and cell weights (A, h*w)."""
        rgb = query.image
        if query.mask is not None and self.black_background:
            # A margin of ~2 % of the crop keeps the silhouette's edge (the templates' edges are rendered).
            r = max(1, rgb.shape[0] // 48)
            near = cv2.dilate(query.mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))
            rgb = np.where(near[..., None] > 0, rgb, 0).astype(np.uint8)
        crops = np.stack([rotate_about_center(rgb, float(a)) for a in angles])
        masks = None if query.mask is None or self.outside_weight >= 1.0 else np.stack(
            [rotate_about_center(query.mask, float(a), interpolation=cv2.INTER_NEAREST) for a in angles])
        out = {}
        for name, f in self.encoder.encode_maps(crops, self.maps).items():
            A, C, h, w = f.shape
            weight = np.ones((A, h * w), np.float32) if masks is None else \
                self.outside_weight + (1.0 - self.outside_weight) * _cells(masks, h)
            out[name] = (_unit(f).reshape(A, C, h * w), weight)
        return out

    def score(self, query: ImageQuery, features: dict, angles: np.ndarray) -> np.ndarray:
        """Scores (A, N) float32: weighted mean cosine similarity over each template's silhouette cells
        (averaged over the maps)."""
        for name in self.maps:
            if f"{_FEAT}_{name}" not in features:
                raise InputError(f"features: no '{_FEAT}_{name}' entry; the template bank was built by another "
                                 "selector or encoder setting")
        angles = np.asarray(angles, np.float64)
        coded = angles[::self.angle_stride]
        scores = self.score_query_features(self.query_features(query, coded), features)
        if len(coded) == len(angles):
            return scores
        # Every angle takes the row of the nearest encoded angle (circular distance).
        gap = np.abs(np.angle(np.exp(1j * (angles[:, None] - coded[None, :]))))
        return scores[np.argmin(gap, axis=1)]

    def score_query_features(self, query_features: dict, features: dict) -> np.ndarray:
        """Scores (A', N) float32 of :meth:`query_features`' output (A' encoded angles) against the templates'
        ``features`` (averaged over the maps)."""
        scores = 0.0
        for name, (q, weight) in query_features.items():
            qw = (q * weight[:, None, :]).reshape(len(q), -1)
            t = np.asarray(features[f"{_FEAT}_{name}"], np.float32)
            if t.shape[1] != qw.shape[1]:
                raise InputError(f"features: template features of length {t.shape[1]} do not match the encoder's "
                                 f"{qw.shape[1]}; the bank was built with another encoder setting")
            m = features[f"{_MASK}_{name}"]
            scores = scores + qw @ t.T / np.maximum(m.sum(1), 1e-6)[None]
        return (scores / len(query_features)).astype(np.float32)


class CombinedSelector(Closing):
    """The encoder score plus ``classical_weight`` times the classical score, each standardised over the table.

    Parameters
    ----------
    encoder : :class:`EncoderSelector` (closed with this selector).
    classical : :class:`~refpose_cv.selection.classical.ClassicalSelector`.
    classical_weight : weight of the standardised classical score (0: the encoder alone).
    """

    name = "combined"

    def __init__(self, encoder: Optional[EncoderSelector] = None, classical: Optional[ClassicalSelector] = None, *,
                 classical_weight: float = 1.0):
        if not np.isfinite(classical_weight) or classical_weight < 0:
            raise InputError(f"classical_weight: expected a finite weight >= 0, got {classical_weight!r}")
        self.encoder = encoder if encoder is not None else EncoderSelector()
        self.classical = classical if classical is not None else ClassicalSelector()
        self.classical_weight = float(classical_weight)

    def close(self) -> None:
        self.encoder.close()

    def cache_params(self) -> dict:
        """Both selectors' cache parameters (the weight is applied at scoring time, not cached)."""
        return {"encoder": self.encoder.cache_params(), "classical": self.classical.cache_params()}

    def template_features(self, rgbs: np.ndarray, masks: np.ndarray) -> dict:
        return {**self.classical.template_features(rgbs, masks), **self.encoder.template_features(rgbs, masks)}

    def score(self, query: ImageQuery, features: dict, angles: np.ndarray) -> np.ndarray:
        enc = standardize(self.encoder.score(query, features, angles))
        if self.classical_weight == 0.0:
            return enc
        return enc + self.classical_weight * standardize(self.classical.score(query, features, angles))
