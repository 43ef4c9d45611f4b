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

__all__ = ["BoxMaskParams", "box_object_mask", "iterate_box_mask", "silhouette_in_image"]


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
    cropped = _box_crop(image_bgr, validate_bbox(bbox, (H, W)), params)
    if cropped is None:
        return None
    rgb, crop, (x0, y0, x1, y1) = cropped
    gc = np.zeros((params.size, params.size), np.uint8)
    return _grabcut_to_image(rgb, gc, (x0, y0, x1 - x0, y1 - y0), crop, (H, W), params)


# -- the mask iterated from a rendered hypothesis (issue 9 item 2, "mask_iterate") ----------------------------


def _grabcut_to_image(rgb: np.ndarray, gc: np.ndarray, rect: tuple, crop, image_hw: tuple, params: BoxMaskParams,
                      seeded: bool = False) -> Optional[np.ndarray]:
    """Run GrabCut on the (S, S, 3) uint8 crop from the box ``rect`` = (x, y, w, h) in crop pixels (``seeded``:
    from the labels already in the (S, S) uint8 ``gc`` instead), keep its largest components and map them back
    to an ``image_hw`` bool mask; None when it keeps under ``params.min_fraction`` of the box."""
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # GrabCut initialises its colour models with k-means on OpenCV's global RNG: seed it for repeatable masks.
    cv2.setRNGSeed(int(params.seed))
    try:
        if seeded:
            cv2.grabCut(rgb, gc, None, bgd, fgd, params.iterations, cv2.GC_INIT_WITH_MASK)
        else:
            cv2.grabCut(rgb, gc, rect, bgd, fgd, params.iterations, cv2.GC_INIT_WITH_RECT)
    except cv2.error:
        return None  # degenerate colour statistics (e.g. a flat box)
    fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    if fg.sum() < params.min_fraction * rect[2] * rect[3]:
        return None
    fg = _largest_components(fg, params.keep_component)
    return _mask_to_image(fg, crop, image_hw)


def _mask_to_image(mask_crop: np.ndarray, crop, image_hw: tuple) -> np.ndarray:
    """The (S, S) bool ``mask_crop`` as an ``image_hw`` (H, W) bool mask of the image ``crop`` was cut from."""
    # Bilinear on the 0/1 map and thresholded: smooth edges when the crop was downscaled.
    H, W = image_hw
    full = cv2.warpAffine(mask_crop.astype(np.float32), crop.crop_from_image[:2], (W, H),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=0.0)
    return full >= 0.5


def _box_crop(image_bgr: np.ndarray, box: np.ndarray, params: BoxMaskParams) -> Optional[tuple]:
    """(rgb (S, S, 3) uint8, crop, (x0, y0, x1, y1) the box in crop pixels) of GrabCut's crop around the checked
    ``box`` [x, y, w, h] px, or None when the box covers under 4 crop pixels in a side."""
    crop = make_crop(box, np.eye(3), size=params.size, enlarge=params.enlarge)
    x0, y0, x1, y1 = _box_in_crop(box, crop, params.size)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    return crop_image(image_bgr, crop), crop, (x0, y0, x1, y1)


def _box_in_crop(box: np.ndarray, crop, size: int) -> tuple:
    """(x0, y0, x1, y1) int: the box's pixels in the crop, one pixel in from the crop's border."""
    (x0, y0), (x1, y1) = crop.to_crop(np.array([[box[0], box[1]], [box[0] + box[2], box[1] + box[3]]]))
    x0, y0 = max(int(np.floor(x0)), 1), max(int(np.floor(y0)), 1)
    x1, y1 = min(int(np.ceil(x1)), size - 1), min(int(np.ceil(y1)), size - 1)
    return x0, y0, x1, y1


def silhouette_in_image(renderer, mesh, cam_from_obj: np.ndarray, K: np.ndarray, image_size: tuple, bbox,
                        *, size: int = 128, enlarge: float = 1.4) -> np.ndarray:
    """(H, W) bool silhouette of ``mesh`` at ``cam_from_obj`` (4, 4) mm in the image of camera K (3, 3),
    rendered on the ``size`` crop around ``bbox`` [x, y, w, h] px (enlarged ``enlarge``) and mapped back;
    the silhouette is cut at that crop (the box's surroundings are all that matter here)."""
    H, W = image_size
    crop = make_crop(validate_bbox(bbox, (H, W)), K, size=size, enlarge=enlarge)
    sil = renderer.render(mesh, cam_from_obj, crop.K, (size, size), color=False).mask
    return _mask_to_image(sil, crop, (H, W))


def iterate_box_mask(image_bgr: np.ndarray, bbox, silhouette: np.ndarray, *, erode: float = 0.15,
                     dilate: float = 0.1, params: BoxMaskParams = BoxMaskParams()) -> Optional[np.ndarray]:
    """GrabCut re-seeded by a hypothesis' rendered silhouette: the object's mask inside a box, once more.

    Seeds on the crop GrabCut runs on: outside the box background; inside it "probably background"; the
    silhouette dilated by ``dilate`` times its size "probably object"; the silhouette eroded by ``erode``
    times its size "object". A hypothesis a little off in pose still seeds the right colours, and the graph
    cut moves the boundary onto the image's edges.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 BGR image; bbox : [x, y, w, h] px; silhouette : (H, W) bool, the rendered
        hypothesis (:func:`silhouette_in_image`).
    erode, dilate : fractions of the silhouette's size (the square root of its area in crop pixels).
    params : :class:`BoxMaskParams` (its size, enlarge, iterations, min_fraction, keep_component and seed).

    Returns
    -------
    (H, W) bool mask, or None when the silhouette has no pixel in the box or GrabCut keeps under
    ``params.min_fraction`` of the box.
    """
    H, W = image_bgr.shape[:2]
    box = validate_bbox(bbox, (H, W))
    silhouette = np.asarray(silhouette)
    if silhouette.shape != (H, W) or silhouette.dtype != bool:
        raise InputError(f"silhouette: expected an ({H}, {W}) bool mask like the image, got "
                         f"{silhouette.dtype} {silhouette.shape}")
    cropped = _box_crop(image_bgr, box, params)
    if cropped is None:
        return None
    rgb, crop, (x0, y0, x1, y1) = cropped
    inside = np.zeros((params.size, params.size), bool)
    inside[y0:y1, x0:x1] = True
    sil = crop_image(silhouette.astype(np.uint8), crop, interpolation=cv2.INTER_NEAREST).astype(bool) & inside
    if sil.sum() < 16:
        return None
    side = float(np.sqrt(sil.sum()))
    gc = np.where(inside, cv2.GC_PR_BGD, cv2.GC_BGD).astype(np.uint8)
    d = max(int(round(dilate * side)), 1)
    grown = cv2.dilate(sil.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * d + 1,) * 2))
    gc[(grown > 0) & inside] = cv2.GC_PR_FGD
    e = max(int(round(erode * side)), 1)
    core = cv2.erode(sil.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * e + 1,) * 2)) > 0
    gc[core] = cv2.GC_FGD
    return _grabcut_to_image(rgb, gc, (x0, y0, x1 - x0, y1 - y0), crop, (H, W), params, seeded=True)
