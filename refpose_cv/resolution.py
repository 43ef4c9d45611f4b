"""Resolution matching for small objects (issue 9): renders degraded to the resolution of the query crop.

A detection whose square crop covers ``side`` image pixels is resampled to the S-px crop (S = 256): the
crop's upsampling factor is ``s = S / side`` (the scale of :attr:`Crop.crop_from_image
<refpose_cv.crop.Crop.crop_from_image>`). When ``s > 1`` the crop holds only ``S / s`` pixels' worth of
detail, bilinearly upsampled, while every template and reference render is sharp at S px. The stages that
compare the two (selection features, the flow of warping and of refinement, the agreement score) then
compare images of different resolution. Matching degrades the render the way the query was made: the
camera integrates the scene over its pixels (area resampling to ``S / s`` px), and the crop upsamples
that back to S px with the crop's interpolation (bilinear, :func:`~refpose_cv.crop.crop_image`).

Only appearance is degraded; geometry G, depth and the silhouette stay exact. For the selector, whose template
features are computed once per bank, a few levels of ``s`` are kept (:data:`RESOLUTION_LEVELS`) and a
query uses the nearest level (in log scale); below the geometric mean of the first two levels the query
uses the sharp features, exactly as without matching.
"""

from __future__ import annotations

import cv2
import numpy as np

from .crop import Crop
from .errors import InputError

__all__ = ["RESOLUTION_LEVELS", "upsampling_factor", "degrade_to", "nearest_level", "LevelSelector"]

RESOLUTION_LEVELS = (1.0, 2.0, 4.0)
"""Upsampling factors s at which the selector's template features are kept (1: the sharp bank)."""


def upsampling_factor(crop: Crop) -> float:
    """The crop's upsampling factor s = crop pixels per image pixel (> 1: the crop is an enlargement)."""
    A = crop.crop_from_image
    return float(np.sqrt(abs(A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0])))


def degrade_to(rgb: np.ndarray, s: float, *, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """A sharp (S, S[, C]) uint8 render as an image upsampled by ``s`` would show it.

    Area-resampled to ``round(S / s)`` px (the camera's pixels) and resized back to S px with ``interpolation``
    (the crop's). ``s <= 1`` returns ``rgb`` itself (no copy): nothing to match.
    """
    if not np.isfinite(s) or s <= 0:
        raise InputError(f"s: expected a positive upsampling factor, got {s!r}")
    if s <= 1.0:
        return rgb
    h, w = rgb.shape[:2]
    small = cv2.resize(rgb, (max(1, round(w / s)), max(1, round(h / s))), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=interpolation)


def nearest_level(s: float, levels=RESOLUTION_LEVELS) -> float:
    """The level of ``levels`` (ascending, the first 1) nearest to ``s`` in log scale; 1 for ``s <= 1``."""
    levels = np.asarray(levels, np.float64)
    return float(levels[int(np.argmin(np.abs(np.log(levels) - np.log(max(float(s), 1.0)))))])


class LevelSelector:
    """A template selector whose template features are made from templates degraded to level ``s``.

    Scoring is the wrapped selector's; only :meth:`template_features` (and the cache parameters, so each level
    has its own cache file) differ. ``close`` does not close the wrapped selector (its owner does).
    """

    def __init__(self, selector, level: float):
        if not np.isfinite(level) or level < 1.0:
            raise InputError(f"level: expected an upsampling factor >= 1, got {level!r}")
        self.selector = selector
        self.level = float(level)
        self.name = selector.name

    def cache_params(self) -> dict:
        """The wrapped selector's cache parameters and the level (and how templates are degraded)."""
        inner = getattr(self.selector, "cache_params", lambda: {})()
        return {**inner, "resolution_level": self.level, "degrade": "area+linear"}

    def template_features(self, rgbs: np.ndarray, masks: np.ndarray) -> dict:
        """The wrapped selector's features of the (N, S, S, 3) templates degraded to this level."""
        return self.selector.template_features(np.stack([degrade_to(r, self.level) for r in rgbs]), masks)

    def score(self, query, features: dict, angles: np.ndarray) -> np.ndarray:
        return self.selector.score(query, features, angles)
