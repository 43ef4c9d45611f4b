"""Dense optical flow (OpenCV DIS or DeepFlow) with a forward-backward check, and flow-based warping of G.

Flow layout: (H, W, 2) float32 (dx, dy); the flow from A to B pairs A(p) with B(p + f(p)).

Methods (:data:`FLOW_METHODS`), all on the locally normalised uint8 gray images the pipeline passes:

- ``"dis"``: DIS at the estimator's preset (at 256x256: ultrafast 0.4 ms, fast 1.2 ms, medium 4-6 ms per pair).
- ``"dis_var"``: the same DIS with ``VARIATIONAL_ITERATIONS`` variational refinement iterations instead of the
  preset's (a smoother, more accurate flow inside textured regions; 2-3 x the cost).
- ``"deepflow"``: OpenCV contrib's DeepFlow (variational with deep matching, no weights): the most robust to
  lighting and the slowest (about 0.2 s per 256x256 pair on one core).
- ``"deepflow_half"``: DeepFlow on the images downsampled by 2, its flow upsampled back (about 1/3 of the cost).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from .errors import InputError

__all__ = ["FLOW_METHODS", "FlowEstimator", "flow_and_valid", "warp_geometry", "sample_nearest", "sample_bilinear"]

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}

FLOW_METHODS = ("dis", "dis_var", "deepflow", "deepflow_half")
"""Accepted values of :attr:`FlowEstimator.method`."""

VARIATIONAL_ITERATIONS = 20
"""Variational refinement iterations of ``"dis_var"`` (OpenCV's presets use 5)."""


@dataclass
class FlowEstimator:
    """Optical flow between two uint8 gray images of the same size.

    preset : DIS preset of ``"dis"`` and ``"dis_var"`` (unused by the DeepFlow methods).
    fb_threshold_px : forward-backward error above which a pixel's flow is rejected.
    method : one of :data:`FLOW_METHODS`.
    """

    preset: Literal["ultrafast", "fast", "medium"] = "medium"
    fb_threshold_px: float = 2.0
    method: Literal["dis", "dis_var", "deepflow", "deepflow_half"] = "dis"

    def __post_init__(self):
        if self.method not in FLOW_METHODS:
            raise InputError(f"method: expected one of {'|'.join(FLOW_METHODS)}, got {self.method!r}")
        if self.preset not in _PRESETS:
            raise InputError(f"preset: expected ultrafast|fast|medium, got {self.preset!r}")
        if self.method.startswith("deepflow"):
            self._impl = cv2.optflow.createOptFlow_DeepFlow()
        else:
            self._impl = cv2.DISOpticalFlow_create(_PRESETS[self.preset])
            self._impl.setUseSpatialPropagation(True)
            if self.method == "dis_var":
                self._impl.setVariationalRefinementIterations(VARIATIONAL_ITERATIONS)

    def flow(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Flow (H, W, 2) float32 from ``a`` to ``b`` (uint8 (H, W))."""
        if self.method != "deepflow_half":
            return self._impl.calc(a, b, None)
        h, w = a.shape[:2]
        half = (max(w // 2, 8), max(h // 2, 8))
        small = self._impl.calc(cv2.resize(a, half, interpolation=cv2.INTER_AREA),
                                cv2.resize(b, half, interpolation=cv2.INTER_AREA), None)
        up = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        up[..., 0] *= w / half[0]
        up[..., 1] *= h / half[1]
        return up

    def flow_checked(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flow a -> b and a (H, W) bool mask of pixels that pass the forward-backward check."""
        f_ab = self.flow(a, b)
        return f_ab, self.consistent(f_ab, self.flow(b, a))

    def consistent(self, f_ab: np.ndarray, f_ba: np.ndarray) -> np.ndarray:
        """(H, W) bool: the pixels whose forward flow ``f_ab`` and backward flow ``f_ba`` (both (H, W, 2) float32)
        agree within ``fb_threshold_px``."""
        d = f_ab + sample_bilinear(f_ba, f_ab)
        dx, dy = d[..., 0], d[..., 1]
        # The length of each 2-vector written out: the same float32 values as np.linalg.norm(d, axis=2), ~10x faster
        err = np.sqrt(dx * dx + dy * dy)
        return err < self.fb_threshold_px


def flow_and_valid(flow, a: np.ndarray, b: np.ndarray, fb_check: bool) -> tuple[np.ndarray, np.ndarray]:
    """Flow a -> b (H, W, 2) float32 of ``flow`` (a :class:`FlowEstimator` or a wrapper with its methods) and the
    (H, W) bool pixels kept: with ``fb_check`` those that pass the forward-backward check, else every pixel (one
    flow direction only)."""
    if fb_check:
        return flow.flow_checked(a, b)
    f = flow.flow(a, b)
    return f, np.ones(f.shape[:2], bool)


def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates as broadcastable float32 arrays: xs (1, W), ys (H, 1)."""
    return np.arange(w, dtype=np.float32)[None, :], np.arange(h, dtype=np.float32)[:, None]


def sample_bilinear(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``image`` (H, W, C) sampled at p + flow(p), bilinear, border replicated."""
    h, w = flow.shape[:2]
    xs, ys = _grid(h, w)
    return cv2.remap(image, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _nearest_index(flow: np.ndarray, shape: tuple) -> tuple:
    """Integer (v, u) (H, W) of the pixel nearest to p + flow(p), clipped into ``shape``, and the inside mask."""
    h, w = flow.shape[:2]
    xs, ys = _grid(h, w)
    u = np.rint(xs + flow[..., 0]).astype(np.int64)
    v = np.rint(ys + flow[..., 1]).astype(np.int64)
    inside = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    np.clip(u, 0, shape[1] - 1, out=u)
    np.clip(v, 0, shape[0] - 1, out=v)
    return v, u, inside


def sample_nearest(image: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``image`` sampled at the nearest pixel to p + flow(p); returns (values, inside-bounds mask (H, W) bool)."""
    v, u, inside = _nearest_index(flow, image.shape[:2])
    return image[v, u], inside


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
    v, u, inside = _nearest_index(flow, geometry.shape[:2])
    # One flat index for G and its mask: ``take`` on rows gathers faster than (v, u) fancy indexing (same values).
    idx = v * geometry.shape[1] + u
    valid = flow_valid & inside & mask.ravel()[idx]
    # The invalid pixels gather an appended zero row: the same G as zeroing them after the gather, 2x faster.
    n = geometry.shape[0] * geometry.shape[1]
    rows = np.empty((n + 1, 3), np.float32)
    rows[:n] = geometry.reshape(n, 3)
    rows[n] = 0.0
    return rows.take(np.where(valid, idx, n), axis=0), valid
