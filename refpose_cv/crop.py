"""Square crops around a detection, resized to the network size, each with its own ``K``.

A crop is a similarity transform of the image (scale + shift), so the cropped image is
again a pinhole image of the same camera: ``K_crop = crop_from_image @ K``. Poses do not
change with the crop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import cv2
import numpy as np

from .errors import DetectionError, InputTypeError

if TYPE_CHECKING:  # annotation only: the renderer's light
    from .render import Light

__all__ = ["Crop", "ImageQuery", "make_crop", "bbox_from_mask", "validate_bbox", "crop_image"]


@dataclass(frozen=True)
class Crop:
    """A square crop.

    crop_from_image : (3, 3) float64, maps image pixels (homogeneous) to crop pixels.
    K : (3, 3) float64, the crop's camera matrix (``crop_from_image @ K_image``).
    size : int, side of the crop in pixels.
    """

    crop_from_image: np.ndarray
    K: np.ndarray
    size: int

    def to_image(self, uv_crop: np.ndarray) -> np.ndarray:
        """Map crop pixels (N, 2) to image pixels (N, 2), float64."""
        A = np.linalg.inv(self.crop_from_image)
        uv = np.asarray(uv_crop, dtype=np.float64)
        return uv @ A[:2, :2].T + A[:2, 2]

    def to_crop(self, uv_image: np.ndarray) -> np.ndarray:
        """Map image pixels (N, 2) to crop pixels (N, 2), float64."""
        A = self.crop_from_image
        uv = np.asarray(uv_image, dtype=np.float64)
        return uv @ A[:2, :2].T + A[:2, 2]


@dataclass(frozen=True)
class ImageQuery:
    """What a stage sees of the query: an image, its camera and, when known, the object's visible mask.

    The same triple describes the full image (refinement) and a query crop with the crop's own camera
    (the coarse stage); the template selectors read only ``image`` and ``mask``
    (:class:`~refpose_cv.selection.QueryCrop` is the view without a camera). Built from checked inputs; it does
    no checking itself.

    image : (H, W, 3) uint8 BGR.
    K : (3, 3) float64, the camera matrix of ``image``; None only in a ``QueryCrop``.
    mask : (H, W) bool visible mask of the object, or None when only a box is known.
    upsampling : pixels of ``image`` per pixel of the camera image it was resampled from: a crop's upsampling
        factor s (:func:`refpose_cv.resolution.upsampling_factor`); 1 for the camera image itself.
    untrusted : (H, W) bool, where an estimated mask's boundary is not to be matched by the silhouette term
        (``box_mask_snap_trust``, :func:`refpose_cv.boxsnap.untrusted_boundary`), or None (all of it trusted).
    light : the query's light (a :class:`~refpose_cv.render.Light`) fitted once for all its refinements
        (``refine_light_scope="query"``), or None (each refinement fits its own, or the template light).
    """

    image: np.ndarray
    K: Optional[np.ndarray]
    mask: Optional[np.ndarray] = None
    upsampling: float = 1.0
    untrusted: Optional[np.ndarray] = None
    light: Optional["Light"] = None


def validate_bbox(bbox, image_size: tuple, *, name: str = "bbox") -> np.ndarray:
    """Check a box ``[x, y, w, h]`` (pixels, BOP convention) against an image of (height, width).

    Returns (4,) float64. Raises :class:`DetectionError` for a malformed, empty or off-image box.
    """
    try:
        b = np.asarray(bbox, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"{name}: expected 4 numbers [x, y, w, h], got {bbox!r}") from exc
    if b.shape != (4,) or not np.all(np.isfinite(b)):
        raise DetectionError(f"{name}: expected 4 finite numbers [x, y, w, h], got {bbox!r}")
    x, y, w, h = b
    if w < 2 or h < 2:
        raise DetectionError(f"{name}: the box is empty or under 2 px ({w:g} x {h:g}); expected [x, y, w, h] with w, h >= 2")
    H, W = image_size
    if x + w <= 0 or y + h <= 0 or x >= W or y >= H:
        raise DetectionError(f"{name}: the box [{x:g}, {y:g}, {w:g}, {h:g}] lies outside the {W}x{H} image")
    return b


def bbox_from_mask(mask: np.ndarray, *, name: str = "mask") -> np.ndarray:
    """Tight box [x, y, w, h] (float64, pixels) of a boolean mask; :class:`DetectionError` if empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise DetectionError(f"{name}: the mask is empty")
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], dtype=np.float64)


def make_crop(bbox_xywh, K: np.ndarray, *, size: int = 256, enlarge: float = 1.4) -> Crop:
    """Square crop centred on a box, side ``enlarge * max(w, h)``, resized to ``size``.

    The box covers pixel edges ``[x - 0.5, x + w - 0.5]`` (pixel centres at integers); the crop
    maps the square's edges onto the crop's edges ``[-0.5, size - 0.5]``.
    """
    x, y, w, h = np.asarray(bbox_xywh, dtype=np.float64)
    side = enlarge * max(w, h)
    cx = x - 0.5 + 0.5 * w
    cy = y - 0.5 + 0.5 * h
    s = size / side
    left, top = cx - 0.5 * side, cy - 0.5 * side
    A = np.array([[s, 0.0, -s * left - 0.5], [0.0, s, -s * top - 0.5], [0.0, 0.0, 1.0]])
    return Crop(crop_from_image=A, K=A @ np.asarray(K, dtype=np.float64), size=int(size))


def crop_image(image: np.ndarray, crop: Crop, *, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Warp an (H, W[, C]) image into the crop (size, size[, C]); outside pixels are 0."""
    src = image.astype(np.uint8) if image.dtype == bool else image
    out = cv2.warpAffine(
        src, crop.crop_from_image[:2], (crop.size, crop.size), flags=interpolation,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    )
    return out.astype(bool) if image.dtype == bool else out
