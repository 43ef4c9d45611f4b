"""Photometric normalisation shared by flow and template scoring.

Rendered templates and real photos differ in lighting, white balance and contrast. Local
contrast normalisation (subtract a local mean, divide by a local standard deviation) keeps
the structure that optical flow and matching rely on and removes most of that difference.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["to_gray", "local_normalize", "NORMALIZE_SIGMA"]

NORMALIZE_SIGMA = 6.0
"""Default Gaussian scale of :func:`local_normalize`'s local statistics, pixels."""


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 in [0, 1] from a uint8 BGR (H, W, 3) or gray (H, W) image."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image.astype(np.float32) / 255.0


def local_normalize(gray: np.ndarray, *, sigma: float = NORMALIZE_SIGMA, mask: np.ndarray | None = None) -> np.ndarray:
    """Local contrast normalisation, returned as uint8 (H, W) centred on 128.

    Parameters
    ----------
    gray : (H, W) float32 in [0, 1].
    sigma : Gaussian scale of the local statistics, pixels.
    mask : optional (H, W) bool; pixels outside are set to 128 (no structure).
    """
    mu = cv2.GaussianBlur(gray, (0, 0), sigma)
    var = cv2.GaussianBlur(gray * gray, (0, 0), sigma)
    # z = (gray - mu) / sqrt(max(var - mu^2, 0) + 0.02^2) and 128 + 32 z, in place (the same float32 operations).
    var -= mu * mu
    np.maximum(var, np.float32(0.0), out=var)
    var += np.float32(0.02**2)
    z = gray - mu
    z /= np.sqrt(var, out=var)
    z *= np.float32(32.0)
    z += np.float32(128.0)
    out = np.clip(z, 0, 255, out=z).astype(np.uint8)
    if mask is not None:
        out[~mask] = 128
    return out
