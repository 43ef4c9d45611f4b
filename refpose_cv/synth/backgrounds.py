"""Backgrounds and textures: real photographs shipped with scikit-image, and procedural patterns.

Every image here is ``uint8`` BGR, H x W x 3 (the project's convention); all randomness
comes from an ``rng`` argument. The photographs are the ones bundled inside scikit-image's
``skimage.data`` (no download); :func:`load_photos` reads them once and the caller keeps them.
"""

from __future__ import annotations

import colorsys
import logging
from typing import Optional, Sequence

import cv2
import numpy as np

from ..errors import InputError

__all__ = [
    "PHOTO_NAMES",
    "TEXTURE_KINDS",
    "load_photos",
    "random_crop",
    "jitter_colors",
    "procedural_texture",
    "random_background",
]

_log = logging.getLogger(__name__)

#: ``skimage.data`` images that ship inside scikit-image (gray ones are replicated to 3 channels).
PHOTO_NAMES = (
    "astronaut", "coffee", "chelsea", "rocket", "camera", "coins", "hubble_deep_field",
    "immunohistochemistry", "brick", "grass", "gravel", "moon", "retina", "colorwheel", "logo",
    "clock", "cell", "page", "text",
)

#: Kinds accepted by :func:`procedural_texture`.
TEXTURE_KINDS = ("noise", "stripes", "checkers", "gradient", "shapes")


def load_photos(names: Sequence[str] = PHOTO_NAMES) -> list:
    """Read photographs bundled with scikit-image.

    Parameters
    ----------
    names : sequence of str
        Function names in ``skimage.data``; those that are missing or would need a download
        are skipped (with a debug log line).

    Returns
    -------
    list of ndarray (H, W, 3), uint8 BGR
    """
    import skimage.data

    photos = []
    for name in names:
        try:
            img = np.asarray(getattr(skimage.data, name)())
        except Exception as exc:  # missing function, or a file that would need pooch/network
            _log.debug("skimage.data.%s unavailable: %s", name, exc)
            continue
        if img.dtype == bool:
            img = img.astype(np.uint8) * 255
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        photos.append(np.ascontiguousarray(img[..., :3][..., ::-1]).astype(np.uint8))
    return photos


def random_crop(photo: np.ndarray, size: tuple, rng, *, zoom_range: tuple = (1.0, 2.5)) -> np.ndarray:
    """A random crop of ``photo`` resized to ``size``, randomly flipped.

    Parameters
    ----------
    photo : ndarray (h, w, 3), uint8 BGR.
    size : (height, width) of the output, pixels.
    rng : numpy.random.Generator or seed.
    zoom_range : (float, float)
        The crop covers ``1 / zoom`` of the largest crop with the output's aspect ratio.

    Returns
    -------
    ndarray (height, width, 3), uint8 BGR.
    """
    rng = np.random.default_rng(rng)
    H, W = int(size[0]), int(size[1])
    h, w = photo.shape[:2]
    # Largest window of the output's aspect ratio inside the photo, shrunk by the zoom.
    aspect = W / H
    ch = min(h, w / aspect) / rng.uniform(*zoom_range)
    cw = ch * aspect
    y0 = rng.uniform(0, max(h - ch, 0.0))
    x0 = rng.uniform(0, max(w - cw, 0.0))
    # An affine warp crops and resizes at once, with sub-pixel placement.
    M = np.array([[cw / W, 0.0, x0], [0.0, ch / H, y0]])
    out = cv2.warpAffine(photo, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REFLECT)
    if rng.random() < 0.5:
        out = out[:, ::-1]
    if rng.random() < 0.25:
        out = out[::-1]
    return np.ascontiguousarray(out)


def jitter_colors(img: np.ndarray, rng, *, strength: float = 0.15) -> np.ndarray:
    """Random per-channel gain, brightness, contrast and saturation change.

    Parameters
    ----------
    img : ndarray (H, W, 3), uint8 BGR.
    rng : numpy.random.Generator or seed.
    strength : float
        Relative size of the changes (0 leaves the image unchanged).

    Returns
    -------
    ndarray (H, W, 3), uint8 BGR.
    """
    rng = np.random.default_rng(rng)
    sat = 1.0 + rng.uniform(-2.0, 1.0) * strength
    gain = 1.0 + rng.uniform(-strength, strength, size=3)
    contrast = 1.0 + rng.uniform(-strength, strength)
    bright = rng.uniform(-strength, strength) * 0.5
    # Saturation mixes the channels with the grey image; the rest is a per-channel lookup table.
    gray = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    x = cv2.addWeighted(img, sat, cv2.merge([gray, gray, gray]), 1.0 - sat, 0.0)
    levels = np.arange(256.0)[:, None] / 255.0
    lut = np.clip((levels * gain - 0.5) * contrast + 0.5 + bright, 0.0, 1.0) * 255.0 + 0.5
    return cv2.LUT(x, lut.astype(np.uint8).reshape(256, 1, 3))


def _random_colors(rng, n: int) -> np.ndarray:
    """``n`` random colours, (n, 3) float32 BGR in [0, 255], varied in hue and value."""
    out = np.empty((n, 3), np.float32)
    for i in range(n):
        r, g, b = colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0.1, 1.0), rng.uniform(0.15, 1.0))
        out[i] = (b * 255.0, g * 255.0, r * 255.0)
    return out


def _palette_map(t: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Map ``t`` (H, W) in [0, 1] through a piecewise-linear palette ``colors`` (n, 3) -> (H, W, 3) float32."""
    stops = np.linspace(0.0, 1.0, len(colors))
    return np.stack([np.interp(t, stops, colors[:, c]).astype(np.float32) for c in range(3)], axis=2)


def _value_noise(H: int, W: int, rng, *, octaves: int = 4) -> np.ndarray:
    """Perlin-like fractal noise: octaves of bicubically upsampled random grids, (H, W) float32 in [0, 1]."""
    base = int(rng.integers(2, 8))
    acc = np.zeros((H, W), np.float32)
    amp = 1.0
    for k in range(octaves):
        cells = base * 2**k
        gh = max(2, int(round(cells * H / max(H, W))) + 1)
        gw = max(2, int(round(cells * W / max(H, W))) + 1)
        grid = rng.random((gh, gw)).astype(np.float32)
        acc += amp * cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
        amp *= rng.uniform(0.35, 0.65)
    lo, hi = float(acc.min()), float(acc.max())
    return (acc - lo) / max(hi - lo, 1e-6)


def _rotated_coords(H: int, W: int, rng) -> tuple:
    """Pixel coordinates along and across a random direction, each (H, W) float32, pixels."""
    theta = rng.uniform(0, np.pi)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    c, s = np.float32(np.cos(theta)), np.float32(np.sin(theta))
    return xs * c + ys * s, -xs * s + ys * c


def _noise(H, W, rng):
    t = _value_noise(H, W, rng, octaves=int(rng.integers(2, 6)))
    return _palette_map(t, _random_colors(rng, int(rng.integers(2, 5))))


def _stripes(H, W, rng):
    a, _ = _rotated_coords(H, W, rng)
    period = rng.uniform(0.02, 0.2) * max(H, W)
    colors = _random_colors(rng, int(rng.integers(2, 5)))
    if rng.random() < 0.5:  # hard-edged bands cycling through the colours
        idx = np.floor(a / period).astype(np.int64) % len(colors)
        return colors[idx]
    return _palette_map(0.5 + 0.5 * np.sin(2 * np.pi * a / period), colors[:2])


def _checkers(H, W, rng):
    a, b = _rotated_coords(H, W, rng) if rng.random() < 0.5 else np.mgrid[0:H, 0:W][::-1].astype(np.float32)
    cell = rng.uniform(0.03, 0.15) * max(H, W)
    parity = (np.floor(a / cell) + np.floor(b / cell)).astype(np.int64) % 2
    return _random_colors(rng, 2)[parity]


def _gradient(H, W, rng):
    colors = _random_colors(rng, int(rng.integers(2, 4)))
    if rng.random() < 0.5:
        a, _ = _rotated_coords(H, W, rng)
        t = (a - a.min()) / max(float(np.ptp(a)), 1e-6)
    else:
        ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
        cy, cx = rng.uniform(0, H), rng.uniform(0, W)
        r = np.hypot(xs - cx, ys - cy)
        t = r / max(float(r.max()), 1e-6)
    return _palette_map(t, colors)


def _shapes(H, W, rng):
    base = _gradient(H, W, rng) if rng.random() < 0.5 else _noise(H, W, rng)
    img = np.ascontiguousarray(np.clip(base, 0, 255).astype(np.uint8))
    scale = max(H, W)
    for _ in range(int(rng.integers(8, 40))):
        color = tuple(float(c) for c in _random_colors(rng, 1)[0])
        kind = int(rng.integers(0, 4))
        cx, cy = int(rng.uniform(0, W)), int(rng.uniform(0, H))
        size = rng.uniform(0.02, 0.2) * scale
        if kind == 0:
            cv2.circle(img, (cx, cy), max(1, int(size)), color, -1, cv2.LINE_AA)
        elif kind == 1:
            sides = (size * rng.uniform(0.5, 2), size * rng.uniform(0.5, 2))
            box = cv2.boxPoints(((cx, cy), sides, rng.uniform(0, 180)))
            cv2.fillPoly(img, [np.round(box).astype(np.int32)], color, cv2.LINE_AA)
        elif kind == 2:
            n = int(rng.integers(3, 7))
            pts = np.stack([cx + rng.normal(size=n) * size, cy + rng.normal(size=n) * size], axis=1)
            cv2.fillPoly(img, [np.round(pts).astype(np.int32)], color, cv2.LINE_AA)
        else:
            x2, y2 = int(cx + rng.normal() * size * 2), int(cy + rng.normal() * size * 2)
            cv2.line(img, (cx, cy), (x2, y2), color, max(1, int(size * 0.15)), cv2.LINE_AA)
    return img.astype(np.float32)


_TEXTURES = {"noise": _noise, "stripes": _stripes, "checkers": _checkers, "gradient": _gradient, "shapes": _shapes}


def procedural_texture(size: tuple, rng, *, kind: Optional[str] = None) -> np.ndarray:
    """A procedural pattern.

    Parameters
    ----------
    size : (height, width), pixels.
    rng : numpy.random.Generator or seed.
    kind : {"noise", "stripes", "checkers", "gradient", "shapes"}, optional
        Perlin-like fractal noise, straight stripes, (rotated) checkers, linear/radial
        gradient, or random filled shapes and lines; random by default.

    Returns
    -------
    ndarray (height, width, 3), uint8 BGR.
    """
    rng = np.random.default_rng(rng)
    H, W = _check_size(size)
    if kind is None:
        kind = TEXTURE_KINDS[int(rng.integers(len(TEXTURE_KINDS)))]
    if kind not in _TEXTURES:
        raise InputError(f"kind: expected one of {TEXTURE_KINDS}, got {kind!r}")
    img = _TEXTURES[kind](H, W, rng)
    return np.ascontiguousarray(np.clip(img + 0.5, 0, 255).astype(np.uint8))


def random_background(size: tuple, rng, *, photos: Sequence[np.ndarray] = (), photo_prob: float = 0.6) -> np.ndarray:
    """A background: a jittered crop of a photograph (probability ``photo_prob``) or a procedural texture.

    Parameters
    ----------
    size : (height, width), pixels.
    rng : numpy.random.Generator or seed.
    photos : sequence of ndarray (h, w, 3), uint8 BGR
        From :func:`load_photos`; procedural textures only when empty.
    photo_prob : float in [0, 1].

    Returns
    -------
    ndarray (height, width, 3), uint8 BGR.
    """
    rng = np.random.default_rng(rng)
    H, W = _check_size(size)
    if len(photos) and rng.random() < photo_prob:
        img = random_crop(photos[int(rng.integers(len(photos)))], (H, W), rng)
    else:
        img = procedural_texture((H, W), rng)
    return jitter_colors(img, rng)


def _check_size(size) -> tuple:
    try:
        H, W = int(size[0]), int(size[1])
    except (TypeError, ValueError, IndexError) as exc:
        raise InputError(f"size: expected (height, width), got {size!r}") from exc
    if H <= 0 or W <= 0:
        raise InputError(f"size: expected positive (height, width), got {size!r}")
    return H, W
