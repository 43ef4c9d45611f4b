"""A learned object mask from a detection box (``box_mask="learned"`` / ``"learned_grabcut"``; issue 9 item 2).

GrabCut (:mod:`refpose_cv.objmask`) separates object and clutter by colour alone; on real photographs the box
holds clutter of the object's colours, shadows and occluders, and its masks overlap the truth far less than on
renders. :class:`BoxSegmenter` predicts the object's visible share of each pixel of the box's crop instead:
the frozen ImageNet encoder (``models_onnx/appearance_encoder.onnx``, the one the selector runs) gives the
crop's ``feat8``/``feat16`` maps, and a small decoder trained here (``models_onnx/box_segmenter.onnx``,
:mod:`refpose_cv.training.seg_train`, card ``models_onnx/box_segmenter.md``) turns them, a shallow stem of
the crop's pixels and the box's prior into a foreground probability. ``"learned_grabcut"`` seeds GrabCut with
it (probable object / background from the probability, sure background outside the box) for edges on the
image's colour boundaries.

The crop is GrabCut's: the box enlarged ``enlarge`` in a square of ``size`` pixels (:func:`box_crop`).
Boxes are [x, y, w, h] pixels (BOP convention); images (H, W, 3) uint8 BGR. No torch here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from .boxsnap import SnapParams, snap_mask_to_edges
from .crop import validate_bbox
from .encoder import AppearanceEncoder
from .errors import InputError
from .objmask import BoxMaskParams, box_object_mask, _box_crop, _grabcut_to_image, _largest_components, _mask_to_image
from .onnx_session import ModelNotFoundError, OnnxModel, file_digest, open_model

__all__ = ["SegmenterParams", "BoxSegmenter", "SegmenterNotFoundError", "box_crop", "box_prior",
           "default_segmenter_path", "learned_box_mask", "estimate_box_mask", "snapped_box_mask"]


class SegmenterNotFoundError(ModelNotFoundError):
    """The box segmenter's ONNX file is missing or unreadable."""


def default_segmenter_path() -> Path:
    """The installed ``models_onnx/box_segmenter.onnx`` (``refpose train segmenter --install``)."""
    from models_onnx import model_path

    return model_path("box_segmenter.onnx")


@dataclass(frozen=True)
class SegmenterParams:
    """Parameters of :func:`learned_box_mask`.

    size : side S of the square crop, pixels (the network's input; a multiple of 16).
    enlarge : crop side / box side.
    threshold : foreground probability above which a pixel is the object (learned alone).
    grabcut : seed GrabCut with the probability (``box_mask="learned_grabcut"``).
    sure_fg, sure_bg : with ``grabcut``, probabilities above / below which a pixel inside the box is seeded
        "object" / "background" (between them: probable object above ``threshold``, else probable background).
    iterations : GrabCut iterations with ``grabcut``.
    min_fraction : a region under this share of the box is a failure (None returned).
    keep_component : connected components smaller than this share of the largest are dropped.
    """

    size: int = 128
    enlarge: float = 1.4
    threshold: float = 0.5
    grabcut: bool = False
    sure_fg: float = 0.9
    sure_bg: float = 0.1
    iterations: int = 3
    min_fraction: float = 0.1
    keep_component: float = 0.2

    def __post_init__(self):
        if self.size < 16 or self.size % 16 or self.enlarge < 1.0 or self.iterations < 1:
            raise InputError(f"SegmenterParams: expected size a multiple of 16 >= 16, enlarge >= 1, iterations >= 1, "
                             f"got {self}")
        if not 0.0 <= self.sure_bg <= self.threshold <= self.sure_fg <= 1.0:
            raise InputError(f"SegmenterParams: expected 0 <= sure_bg <= threshold <= sure_fg <= 1, got {self}")

    def grabcut_params(self) -> BoxMaskParams:
        """The :class:`~refpose_cv.objmask.BoxMaskParams` of the same crop (GrabCut's seeding and clean-up)."""
        return BoxMaskParams(size=self.size, enlarge=self.enlarge, iterations=self.iterations,
                             min_fraction=self.min_fraction, keep_component=self.keep_component)


def box_crop(image_bgr: np.ndarray, bbox, params: SegmenterParams = SegmenterParams()) -> Optional[tuple]:
    """The runtime's crop of a box: (rgb (S, S, 3) uint8 BGR, Crop, (x0, y0, x1, y1) the box in crop pixels),
    or None when the box covers under 4 crop pixels in a side. ``bbox`` [x, y, w, h] px."""
    H, W = np.asarray(image_bgr).shape[:2]
    return _box_crop(image_bgr, validate_bbox(bbox, (H, W)), params.grabcut_params())


def box_prior(rect: tuple, size: int) -> np.ndarray:
    """(S, S) uint8: 1 inside the box ``rect`` = (x0, y0, x1, y1) crop pixels, 0 outside."""
    prior = np.zeros((size, size), np.uint8)
    x0, y0, x1, y1 = rect
    prior[y0:y1, x0:x1] = 1
    return prior


class BoxSegmenter(OnnxModel):
    """Foreground probability of box crops: the frozen encoder's maps + the trained decoder.

    Parameters
    ----------
    model_path : the decoder's ONNX file (inputs ``image`` (B, 3, S, S) float32 BGR 0..255, ``prior``
        (B, 1, S, S) float32, ``feat8`` (B, 32, S/8, S/8), ``feat16`` (B, 96, S/16, S/16) float32; output
        ``logit`` (B, 1, S, S)); default :func:`default_segmenter_path`.
    encoder_path : the encoder's ONNX file (default the shipped one).
    size : crop side S the network runs at, pixels.
    threads : onnxruntime intra-op threads of each session.
    """

    def __init__(self, model_path=None, *, encoder_path=None, size: int = 128, threads: int = 1):
        path = Path(model_path) if model_path is not None else default_segmenter_path()
        self._hold(net=open_model(path, what="the box segmenter", threads=threads, allow_spinning=False,
                                  hint="train it with 'refpose train segmenter --install' (extra 'train')",
                                  error=SegmenterNotFoundError))
        self._encoder = AppearanceEncoder(encoder_path, input_size=size, intra_op_num_threads=threads, batch=1)
        self.size = int(size)
        self.model_path = path
        self.digest = file_digest(path)

    def close(self) -> None:
        """Free both sessions. Safe to call twice."""
        if self._encoder is not None:
            self._encoder.close()
        super().close()

    def probability(self, crops_bgr: np.ndarray, priors: np.ndarray) -> np.ndarray:
        """Foreground probability of each crop pixel.

        Parameters
        ----------
        crops_bgr : (B, S, S, 3) uint8 BGR, S = ``size``.
        priors : (B, S, S) uint8 or bool, 1 inside the box.

        Returns
        -------
        (B, S, S) float32 in [0, 1].
        """
        net = self._live("net")
        x, p = np.asarray(crops_bgr), np.asarray(priors)
        S = self.size
        if x.ndim != 4 or x.shape[1:] != (S, S, 3) or x.dtype != np.uint8:
            raise InputError(f"crops_bgr: expected (B, {S}, {S}, 3) uint8 BGR, got {x.dtype} {x.shape}")
        if p.shape != x.shape[:3]:
            raise InputError(f"priors: expected {x.shape[:3]} like the crops, got {p.shape}")
        maps = self._encoder.encode_maps(x)
        feeds = {"image": np.ascontiguousarray(x.transpose(0, 3, 1, 2), np.float32),
                 "prior": p[:, None].astype(np.float32), "feat8": maps["feat8"], "feat16": maps["feat16"]}
        logit = net.run(["logit"], feeds)[0][:, 0]
        return (1.0 / (1.0 + np.exp(-logit))).astype(np.float32)


def _seeded_grabcut(rgb, prob, rect, crop, image_hw, params: SegmenterParams) -> Optional[np.ndarray]:
    """GrabCut on the crop seeded from the (S, S) probability ``prob``; the (H, W) bool mask or None."""
    x0, y0, x1, y1 = rect
    inside = box_prior(rect, params.size).astype(bool)
    gc = np.full(prob.shape, cv2.GC_BGD, np.uint8)
    gc[inside] = np.where(prob[inside] >= params.threshold, cv2.GC_PR_FGD, cv2.GC_PR_BGD)
    gc[inside & (prob >= params.sure_fg)] = cv2.GC_FGD
    gc[inside & (prob < params.sure_bg)] = cv2.GC_BGD
    if not ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)).any():
        return None
    return _grabcut_to_image(rgb, gc, (x0, y0, x1 - x0, y1 - y0), crop, image_hw, params.grabcut_params(),
                             seeded=True)


def learned_box_mask(image_bgr: np.ndarray, bbox, segmenter: BoxSegmenter, *,
                     params: SegmenterParams = SegmenterParams()) -> Optional[np.ndarray]:
    """Estimate the object's visible mask inside a detection box with the learned segmenter.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 BGR image.
    bbox : [x, y, w, h] detection box, pixels.
    segmenter : an open :class:`BoxSegmenter` (its ``size`` must be ``params.size``).
    params : :class:`SegmenterParams` (``grabcut``: the probability seeds GrabCut).

    Returns
    -------
    (H, W) bool mask, or None when the region found is under ``params.min_fraction`` of the box.
    """
    if not isinstance(segmenter, BoxSegmenter):
        raise InputError(f"segmenter: expected a BoxSegmenter, got {type(segmenter).__name__}")
    if segmenter.size != params.size:
        raise InputError(f"params.size: expected the segmenter's crop side {segmenter.size}, got {params.size}")
    H, W = np.asarray(image_bgr).shape[:2]
    cropped = box_crop(image_bgr, bbox, params)
    if cropped is None:
        return None
    rgb, crop, rect = cropped
    inside = box_prior(rect, params.size)
    prob = segmenter.probability(rgb[None], inside[None])[0]
    if params.grabcut:
        return _seeded_grabcut(rgb, prob, rect, crop, (H, W), params)
    fg = (prob >= params.threshold) & inside.astype(bool)
    if fg.sum() < params.min_fraction * (rect[2] - rect[0]) * (rect[3] - rect[1]):
        return None
    return _mask_to_image(_largest_components(fg, params.keep_component), crop, (H, W))


def estimate_box_mask(method: str, image_bgr: np.ndarray, bbox, segmenter: Optional[BoxSegmenter] = None,
                      snap: Optional[SnapParams] = None) -> Optional[np.ndarray]:
    """The object's visible mask inside a detection box by the named method (``EstimatorConfig.box_mask``).

    Parameters
    ----------
    method : "none" (no estimate), "grabcut" (:func:`~refpose_cv.objmask.box_object_mask`), "learned" (the
        segmenter's thresholded probability) or "learned_grabcut" (its probability seeding GrabCut).
    image_bgr : (H, W, 3) uint8 BGR image; bbox : [x, y, w, h] detection box, pixels.
    segmenter : an open :class:`BoxSegmenter`, needed by the "learned" methods (the caller owns its session).
    snap : with :class:`~refpose_cv.boxsnap.SnapParams`, the mask's boundary is then moved onto the image's
        nearby edges (:func:`~refpose_cv.boxsnap.snap_mask_to_edges`; ``EstimatorConfig.box_mask_snap``).

    Returns
    -------
    (H, W) bool mask, or None ("none", or no plausible region found).
    """
    if method == "none":
        return None
    if method not in ("grabcut", "learned", "learned_grabcut"):
        raise InputError(f"method: expected 'none', 'grabcut', 'learned' or 'learned_grabcut', got {method!r}")
    if method.startswith("learned") and segmenter is None:
        raise InputError(f"segmenter: box mask method {method!r} needs an open BoxSegmenter, got None")
    return snapped_box_mask(method, image_bgr, bbox, segmenter, snap)[0]


def snapped_box_mask(method: str, image_bgr: np.ndarray, bbox, segmenter: Optional[BoxSegmenter],
                     snap: Optional[SnapParams]) -> tuple:
    """(mask, :class:`~refpose_cv.boxsnap.SnapResult` or None) of :func:`estimate_box_mask` (checked ``method``
    among "grabcut", "learned", "learned_grabcut"): the (H, W) bool mask, snapped when ``snap`` is given and its
    snap found a contour to move, or None when no plausible region was found."""
    if method == "grabcut":
        mask = box_object_mask(image_bgr, bbox)
    else:
        mask = learned_box_mask(image_bgr, bbox, segmenter, params=SegmenterParams(grabcut=method == "learned_grabcut"))
    if mask is None or snap is None:
        return mask, None
    snapped = snap_mask_to_edges(image_bgr, mask, bbox, params=snap)
    return (mask, None) if snapped is None or not snapped.mask.any() else (snapped.mask, snapped)
