"""The object's region inside a detection box, when no mask is given.

Without a mask, the box holds the object and the clutter around it, and the selector, the warping and the
render-and-compare score all see both. GrabCut (Rother et al., SIGGRAPH 2004) seeded by the box separates
them from colour statistics alone: everything outside the box is background, the box interior is
"probably object", and a few iterations of colour GMMs + graph cut settle which is which. It runs on the
enlarged square crop at a reduced resolution, so it costs tens of milliseconds per object.

The result is an estimate, not a measurement: the estimator uses it like a mask with a smaller weight for
its contour (``EstimatorConfig.box_mask_contour_weight``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from .crop import crop_image, make_crop, validate_bbox
from .errors import InputError

__all__ = ["BoxMaskParams", "box_object_mask"]


@dataclass(frozen=True)
class BoxMaskParams:
    """Parameters of :func:`box_object_mask`.

    size : side of the square crop GrabCut runs on, pixels.
    enlarge : crop side / box side (the ring between box and crop seeds the background model).
    iterations : GrabCut iterations.
    min_fraction : a region under this share of the box is treated as a failure (None returned).
    keep_component : connected components smaller than this share of the largest are dropped.
    seed : seed of OpenCV's RNG for GrabCut's GMM initialisation (results repeat).
    """

    size: int = 128
    enlarge: float = 1.4
    iterations: int = 4
    min_fraction: float = 0.1
    keep_component: float = 0.2
    seed: int = 0

    def __post_init__(self):
        if self.size < 16 or self.iterations < 1 or self.enlarge < 1.0:
            raise InputError(f"BoxMaskParams: expected size >= 16, iterations >= 1, enlarge >= 1, got {self}")


def _largest_components(fg: np.ndarray, keep: float) -> np.ndarray:
    """``fg`` (S, S) bool without the connected components under ``keep`` times the largest one."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    if n <= 2:
        return fg
    areas = stats[1:, cv2.CC_STAT_AREA]
    good = np.nonzero(areas >= keep * areas.max())[0] + 1
    return np.isin(labels, good)


def box_object_mask(image_bgr: np.ndarray, bbox, *, params: BoxMaskParams = BoxMaskParams()) -> Optional[np.ndarray]:
    """Estimate the object's visible mask inside a detection box with GrabCut.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 BGR image.
    bbox : [x, y, w, h] detection box, pixels (BOP convention).
    params : :class:`BoxMaskParams`.

    Returns
    -------
    (H, W) bool mask of the object, or None when GrabCut finds no plausible region (under
    ``params.min_fraction`` of the box).
    """
    H, W = image_bgr.shape[:2]
    box = validate_bbox(bbox, (H, W))
    crop = make_crop(box, np.eye(3), size=params.size, enlarge=params.enlarge)
    rgb = crop_image(image_bgr, crop)
    (x0, y0), (x1, y1) = crop.to_crop(np.array([[box[0], box[1]], [box[0] + box[2], box[1] + box[3]]]))
    x0, y0 = max(int(np.floor(x0)), 1), max(int(np.floor(y0)), 1)
    x1, y1 = min(int(np.ceil(x1)), params.size - 1), min(int(np.ceil(y1)), params.size - 1)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    gc = np.zeros((params.size, params.size), np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # GrabCut initialises its colour models with k-means on OpenCV's global RNG: seed it for repeatable masks.
    cv2.setRNGSeed(int(params.seed))
    try:
        cv2.grabCut(rgb, gc, (x0, y0, x1 - x0, y1 - y0), bgd, fgd, params.iterations, cv2.GC_INIT_WITH_RECT)
    except cv2.error:
        return None  # degenerate colour statistics (e.g. a flat box)
    fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    if fg.sum() < params.min_fraction * (x1 - x0) * (y1 - y0):
        return None
    fg = _largest_components(fg, params.keep_component)
    # Back to the image, bilinear on the 0/1 map and thresholded: smooth edges when the crop was downscaled.
    full = cv2.warpAffine(fg.astype(np.float32), crop.crop_from_image[:2], (W, H),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=0.0)
    return full >= 0.5
