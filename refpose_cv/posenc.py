"""Positional encoding G^pos of geometry maps (paper Sec. 3.2) and convex upsampling, in numpy.

The object coordinates of a geometry map G (mm) are first normalised by the object's bounding box to
u in [-1, 1] per axis. G^pos stacks, for each band f = 0 .. N_freq - 1 (paper: N_freq = 5) and each
axis, ``sin(2^f * pi/2 * u)`` and ``cos(2^f * pi/2 * u)``: 6 * N_freq channels (30 for N_freq = 5).
The lowest band spans half a period over the box, so u = -1 and u = +1 (points on opposite faces of
the bounding box) keep distinct codes and the encoding can be decoded back to u (:func:`decode_posenc`).

Channel order: band-major, then (sin x, sin y, sin z, cos x, cos y, cos z), matching the torch
version in :mod:`refpose_cv.training.geometry_model` (tested equal).

:func:`convex_upsample` is RAFT's convex upsampling: each fine pixel is a softmax-weighted
combination of the 3 x 3 coarse neighbours of its coarse cell.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["N_FREQ", "normalize_coords", "denormalize_coords", "posenc", "decode_posenc", "geometry_posenc",
           "convex_upsample"]

#: [N_freq] frequency bands of the encoding (paper: 5; 6 * N_freq channels).
N_FREQ = 5


def _box(bbox_min, bbox_max) -> tuple:
    lo = np.asarray(bbox_min, np.float64).reshape(3)
    hi = np.asarray(bbox_max, np.float64).reshape(3)
    center = 0.5 * (lo + hi)
    half = np.maximum(0.5 * (hi - lo), 1e-6)
    return center, half


def normalize_coords(xyz: np.ndarray, bbox_min, bbox_max) -> np.ndarray:
    """Object coordinates (..., 3) mm -> u (..., 3) float32, in [-1, 1] inside the bounding box."""
    center, half = _box(bbox_min, bbox_max)
    return ((np.asarray(xyz, np.float64) - center) / half).astype(np.float32)


def denormalize_coords(u: np.ndarray, bbox_min, bbox_max) -> np.ndarray:
    """Inverse of :func:`normalize_coords`: u (..., 3) -> object coordinates (..., 3) float64 mm."""
    center, half = _box(bbox_min, bbox_max)
    return np.asarray(u, np.float64) * half + center


def posenc(u: np.ndarray, n_freq: int = N_FREQ) -> np.ndarray:
    """Sin/cos encoding of normalised coordinates.

    Parameters
    ----------
    u : (..., 3) float, normalised coordinates (:func:`normalize_coords`).
    n_freq : [N_freq] number of bands.

    Returns
    -------
    (..., 6 * n_freq) float32; band f holds sin(2^f pi/2 u) for x, y, z, then cos for x, y, z.
    """
    u = np.asarray(u, np.float32)
    if u.shape[-1] != 3:
        raise InputError(f"u: expected shape (..., 3), got {u.shape}")
    if int(n_freq) < 1:
        raise InputError(f"n_freq: expected a positive integer, got {n_freq!r}")
    parts = []
    for f in range(int(n_freq)):
        a = u * np.float32((2.0 ** f) * np.pi / 2.0)
        parts += [np.sin(a), np.cos(a)]
    return np.concatenate(parts, axis=-1).astype(np.float32)


def decode_posenc(code: np.ndarray, n_freq: int = N_FREQ, *, bands: int = 3) -> np.ndarray:
    """Normalised coordinates (..., 3) float32 from an encoding (..., 6 * n_freq), coarse to fine.

    Band 0 gives u without ambiguity; each next band (up to ``bands``) refines it by choosing the
    period closest to the current estimate (phase unwrapping). Noisy high bands are left out by
    default because one wrong period costs more than they gain.
    """
    code = np.asarray(code, np.float32)
    if code.shape[-1] != 6 * int(n_freq):
        raise InputError(f"code: expected {6 * int(n_freq)} channels in the last axis, got {code.shape}")
    c = code.reshape(code.shape[:-1] + (int(n_freq), 2, 3))
    u = np.arctan2(c[..., 0, 0, :], c[..., 0, 1, :]) / (np.pi / 2.0)
    for f in range(1, min(int(bands), int(n_freq))):
        w = (2.0 ** f) * np.pi / 2.0
        phase = np.arctan2(c[..., f, 0, :], c[..., f, 1, :])
        k = np.round((u * w - phase) / (2.0 * np.pi))
        u = (phase + 2.0 * np.pi * k) / w
    return np.clip(u, -1.5, 1.5).astype(np.float32)


def geometry_posenc(geometry: np.ndarray, mask: np.ndarray, bbox_min, bbox_max, n_freq: int = N_FREQ) -> np.ndarray:
    """G^pos of a geometry map: (H, W, 3) mm + (H, W) bool -> (H, W, 6 * n_freq) float32, 0 off the mask."""
    g = posenc(normalize_coords(geometry, bbox_min, bbox_max), n_freq)
    return np.where(np.asarray(mask, bool)[..., None], g, np.float32(0.0))


def convex_upsample(x: np.ndarray, up_mask: np.ndarray, factor: int) -> np.ndarray:
    """RAFT's convex upsampling.

    Parameters
    ----------
    x : (C, h, w) float, coarse map.
    up_mask : (9 * factor * factor, h, w) float, logits; channel ``k * factor^2 + i * factor + j`` weighs
        coarse neighbour k (row-major over the 3 x 3 window, zero padded) for sub-pixel (i, j).
    factor : upsampling factor r.

    Returns
    -------
    (C, r h, r w) float32: fine pixel (r y + i, r x + j) = sum_k softmax_k(up_mask[k, i, j, y, x]) * x_k(y, x).
    """
    x = np.asarray(x, np.float32)
    r = int(factor)
    C, h, w = x.shape
    if up_mask.shape != (9 * r * r, h, w):
        raise InputError(f"up_mask: expected shape {(9 * r * r, h, w)}, got {up_mask.shape}")
    m = np.asarray(up_mask, np.float32).reshape(9, r, r, h, w)
    m = np.exp(m - m.max(axis=0, keepdims=True))
    m /= m.sum(axis=0, keepdims=True)
    p = np.pad(x, ((0, 0), (1, 1), (1, 1)))
    nb = np.stack([p[:, dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)], axis=1)  # (C, 9, h, w)
    out = np.einsum("kijyx,ckyx->cyixj", m, nb)  # (C, h, r, w, r)
    return out.reshape(C, h * r, w * r).astype(np.float32)
