"""The template-selector interface and what it returns.

A selector scores every (in-plane angle, template) pair of a query crop (an
:class:`~refpose_cv.crop.ImageQuery`; :class:`QueryCrop` builds one without a camera); the pipeline keeps
the top-k (paper: k = 4) for warping and voting. The classical selector and the learned ONNX
classifier implement the same interface, so ``selector="classical"|"onnx"`` swaps them.
"""

from __future__ import annotations

from typing import Optional, Protocol

import cv2
import numpy as np

from ..crop import ImageQuery

__all__ = ["TemplateSelector", "QueryCrop", "inplane_angles", "rotate_about_center"]


class QueryCrop(ImageQuery):
    """The query crop as a selector sees it: a thin view of :class:`~refpose_cv.crop.ImageQuery` without the
    camera (selection compares pixels only), so ``QueryCrop(image, mask)`` is ``ImageQuery(image, None, mask)``.

    Selectors take any ImageQuery and read its ``image`` (S, S, 3) uint8 BGR crop and ``mask`` (S, S) bool
    visible mask of the object, or None when only a box is known.
    """

    def __init__(self, image: np.ndarray, mask: Optional[np.ndarray] = None):
        super().__init__(image, None, mask)


def inplane_angles(n: int) -> np.ndarray:
    """``n`` in-plane angles (n,) float64 radians, evenly spaced over a full turn."""
    return 2.0 * np.pi * np.arange(n) / n


def rotate_about_center(image: np.ndarray, angle_rad: float, *, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Rotate an (S, S[, C]) image about its centre by ``angle_rad``.

    Positive angles follow ``cv2.getRotationMatrix2D`` (counter-clockwise on screen). For the
    camera this is the rotation ``Rz(-angle)`` about the optical axis.
    """
    s = image.shape[0]
    M = cv2.getRotationMatrix2D(((s - 1) / 2.0, (s - 1) / 2.0), float(np.degrees(angle_rad)), 1.0)
    src = image.astype(np.uint8) if image.dtype == bool else image
    out = cv2.warpAffine(src, M, (image.shape[1], s), flags=interpolation, borderMode=cv2.BORDER_CONSTANT)
    return out.astype(bool) if image.dtype == bool else out


class TemplateSelector(Protocol):
    """Scores templates for a query.

    ``name`` identifies the selector in template-cache keys. ``template_features`` runs once per
    template bank (cached on disk with it); ``score`` runs once per query.
    """

    name: str

    def template_features(self, rgbs: np.ndarray, masks: np.ndarray) -> dict:
        """Features of N templates from ``rgbs`` (N, S, S, 3) uint8 BGR and ``masks`` (N, S, S) bool."""

    def score(self, query: ImageQuery, features: dict, angles: np.ndarray) -> np.ndarray:
        """Scores (A, N) float32 of the query rotated by each of A ``angles`` against N templates."""
