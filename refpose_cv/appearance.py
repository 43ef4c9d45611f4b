"""Appearance agreement between the query and a render: does the printing line up, not just the outline?

Two poses of an object whose silhouette is symmetric (a box turned 180 degrees, a can) render the same
outline, so edge and silhouette scores cannot tell them apart; the texture inside the silhouette can. The
agreement here is the normalised correlation of image gradients (gx, gy) inside the rendered silhouette:
gradients keep the texture's edges and their direction, and are indifferent to a uniform brightness offset
between a photo and a render.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from .crop import crop_image, make_crop
from .mesh import Mesh
from .photometric import to_gray
from .render import Renderer
from .templates import TEMPLATE_LIGHT

__all__ = ["gradient_ncc", "pose_appearance"]


def _gradients(gray: np.ndarray, sigma: float) -> np.ndarray:
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), sigma)
    return np.stack([cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)], axis=-1)


def gradient_ncc(query_gray: np.ndarray, render_gray: np.ndarray, region: np.ndarray, *, sigma: float = 1.5,
                 min_pixels: int = 50) -> float:
    """Normalised correlation in [-1, 1] of the (gx, gy) gradients of two images inside ``region``.

    Parameters
    ----------
    query_gray, render_gray : (S, S) images (uint8 or float32 in [0, 1]) on the same pixel grid.
    region : (S, S) bool, where to compare (the render's inner silhouette, intersected with a query mask).
    sigma : Gaussian blur before differentiation, pixels (tolerates small misalignment).
    min_pixels : below this many pixels in ``region`` the agreement is 0 (nothing to compare).
    """
    if int(region.sum()) < min_pixels:
        return 0.0
    a = _gradients(query_gray, sigma)[region].ravel()
    b = _gradients(render_gray, sigma)[region].ravel()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 1e-9 else 0.0


def pose_appearance(image_bgr: np.ndarray, K: np.ndarray, mask: Optional[np.ndarray], mesh: Mesh,
                    renderer: Renderer, cam_from_obj: np.ndarray, bbox_xywh, *, size: int = 128) -> float:
    """:func:`gradient_ncc` of the query and the object rendered at ``cam_from_obj``, on a crop around ``bbox_xywh``.

    image_bgr : (H, W, 3) uint8; K : (3, 3); mask : (H, W) bool or None; cam_from_obj : (4, 4) mm.
    bbox_xywh : the region to crop (the object's projected box), pixels; size : crop side, pixels.
    """
    crop = make_crop(bbox_xywh, K, size=size, enlarge=1.1)
    ref = renderer.render(mesh, cam_from_obj, crop.K, (size, size), light=TEMPLATE_LIGHT)
    region = cv2.erode(ref.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if mask is not None:
        region &= crop_image(mask, crop, interpolation=cv2.INTER_NEAREST)
    return gradient_ncc(to_gray(crop_image(image_bgr, crop)), to_gray(ref.rgb), region)
