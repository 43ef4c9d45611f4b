"""Dense optical flow (OpenCV DIS) with a forward-backward check, and flow-based warping of G.

Flow layout: (H, W, 2) float32 (dx, dy); the flow from A to B pairs A(p) with B(p + f(p)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

__all__ = ["FlowEstimator", "warp_geometry", "sample_nearest"]

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class FlowEstimator:
    """DIS optical flow between two uint8 gray images of the same size.

    preset : DIS preset (at 256x256 here: ultrafast 0.4 ms, fast 1.2 ms, medium 4 ms per pair).
    fb_threshold_px : forward-backward error above which a pixel's flow is rejected.
    """

    preset: Literal["ultrafast", "fast", "medium"] = "medium"
    fb_threshold_px: float = 2.0

    def __post_init__(self):
        self._dis = cv2.DISOpticalFlow_create(_PRESETS[self.preset])
        self._dis.setUseSpatialPropagation(True)

    def flow(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Flow (H, W, 2) float32 from ``a`` to ``b`` (uint8 (H, W))."""
        return self._dis.calc(a, b, None)

    def flow_checked(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flow a -> b and a (H, W) bool mask of pixels that pass the forward-backward check."""
        f_ab = self.flow(a, b)
        f_ba = self.flow(b, a)
        back = sample_bilinear(f_ba, f_ab)
        err = np.linalg.norm(f_ab + back, axis=2)
        return f_ab, err < self.fb_threshold_px


def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return xs, ys


def sample_bilinear(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``image`` (H, W, C) sampled at p + flow(p), bilinear, border replicated."""
    h, w = flow.shape[:2]
    xs, ys = _grid(h, w)
    return cv2.remap(image, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def sample_nearest(image: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``image`` sampled at the nearest pixel to p + flow(p); returns (values, inside-bounds mask (H, W) bool)."""
    h, w = flow.shape[:2]
    xs, ys = _grid(h, w)
    u = np.rint(xs + flow[..., 0]).astype(np.int64)
    v = np.rint(ys + flow[..., 1]).astype(np.int64)
    inside = (u >= 0) & (u < image.shape[1]) & (v >= 0) & (v < image.shape[0])
    return image[np.clip(v, 0, image.shape[0] - 1), np.clip(u, 0, image.shape[1] - 1)], inside


def warp_geometry(
    geometry: np.ndarray, mask: np.ndarray, flow: np.ndarray, flow_valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Carry a geometry map along a flow: ``G_q(p) = G(p + f(p))`` (nearest neighbour, no blending of 3D points).

    Parameters
    ----------
    geometry : (H, W, 3) float32, mm, of the flow's target image.
    mask : (H, W) bool, where ``geometry`` is defined.
    flow : (H, W, 2) float32 from the query to the target.
    flow_valid : (H, W) bool, pixels whose flow passed the consistency check.

    Returns
    -------
    (G_q (H, W, 3) float32 mm, valid (H, W) bool).
    """
    g, inside = sample_nearest(geometry, flow)
    m, _ = sample_nearest(mask, flow)
    valid = flow_valid & inside & m
    g = np.where(valid[..., None], g, 0.0).astype(np.float32)
    return g, valid
