"""The query's light at a pose, fitted to the renderer's shading model (``EstimatorConfig.refine_light``).

Refinement renders its reference at the current pose and computes flow between it and the query. Under a light
unlike the query's, the local contrast normalisation leaves shading features that the flow follows (at the true
pose its correspondences are off by 0.5-2 crop px; benchmarks/RESULTS.md, "Refinement drift from the true pose").
This module estimates, from the query crop and the object's albedo and normals rendered at a pose, the light of
the renderer's own model (:mod:`refpose_cv.render`'s fragment shader, two-sided Lambert plus ambient)::

    gray(query) ~ gray(albedo) * (ambient + diffuse * max(n . l, 0))

with ``n`` the camera-frame surface normal (facing the camera) and ``l`` the unit vector towards the light. The
fit is linear in (ambient, w = diffuse * l), solved by trimmed least squares on images blurred alike (the pose is
only near the truth), re-linearised where the fitted light leaves a pixel in shadow. A camera gain multiplies
ambient and diffuse alike; the local normalisation removes it, so the fitted pair is rescaled to the fallback's
total ``ambient + diffuse`` (the brightest shading stays as bright as the template light's). Where the fit is
ill-posed (too few pixels, a light from behind the object, a residual no better than the fallback light's) the
fallback light is returned. How "behind" is told is :attr:`~refpose_cv.config.LightFitParams.behind`: judged on the
first, linear round ("linear"), a light from the side reads as behind (its shadowed half pulls the linear
direction away from the camera); "lit_share" starts from the fallback's shadows and asks that the light leave
enough of the fit's pixels lit; "search" keeps the linear rounds' light where it holds, and where it is behind tries
"lit_share", then restarts from the shadows of lights all round (:data:`_SEARCH_TO_LIGHT`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import cv2
import numpy as np

from .config import LightFitParams
from .errors import ImageError, InputError
from .photometric import to_gray
from .render import Light, Renderer

__all__ = ["LightFit", "fit_light", "fit_light_at"]

_FIT_SIDE = 128
""":func:`fit_light_at` fits on the crop area-downsampled by an integer factor to about this side (px): the light
is smooth, and the fit's cost falls with the pixels."""
_BLUR_PX = 1.5
"""Gaussian sigma (px of the fit's images; 3 px of a 256 px crop) both sides of the fit are blurred by: the pose
is only near the truth."""
_MIN_PIXELS = 200
"""Fewer fit pixels than this: ill-posed, the fallback light."""
_MIN_FRONT = 0.05
"""The fitted light must come from the camera's side: its unit direction towards the light has at least this
component towards the camera (-z), or the fallback light is returned."""
_MIN_GAIN = 1e-3
"""The fitted ambient + diffuse (the gain of the query against the albedo) must be above this."""
_RESIDUAL_MARGIN = 0.05
"""The fit must lower the median absolute residual of the fallback light (with its best gain) by this share."""
_TRIM = 2.5
"""Trimmed least squares: pixels with residuals beyond this many robust sigmas (1.4826 x median) are dropped."""
_ITERATIONS = 4
"""Trimmed least-squares rounds (each re-linearises the shadowed pixels)."""
_RIDGE = 1e-4
"""Ridge weight (x the normal matrix's mean eigenvalue) pulling the fit towards the fallback light with its best
gain: a few planar faces do not determine ambient and direction apart (three face normals fix three shadings, which
a direction alone explains), and the ridge picks, among the lights that explain them, the one nearest the
fallback."""
_SEARCH_TO_LIGHT = np.array([[np.cos(t) * c, np.sin(t) * c, -sz] for sz, c in ((0.0, 1.0), (0.7071, 0.7071))
                             for t in np.arange(8) * np.pi / 4])
"""With ``LightFitParams.behind`` "search", where the linear rounds and those from the fallback's shadows end behind
the object: unit directions towards the light (camera frame) whose shadows may start them instead, 8 round the view
(perpendicular to it) and 8 at 45 degrees towards the camera (:func:`_searched`)."""
_MAX_SAMPLES = 6000
"""Pixels the fit samples at most (a regular grid over the valid ones)."""


@dataclass(frozen=True)
class LightFit:
    """The result of :func:`fit_light`.

    light : the fitted light, or ``fallback`` when ``fitted`` is False.
    fitted : whether the fit was kept.
    reason : why the fallback was returned ("" when fitted).
    pixels : pixels the fit used.
    residual : median absolute residual (gray, [0, 1] units) of the fitted model; nan when not computed.
    fallback_residual : the same for the fallback light with its best gain; nan when not computed.
    """

    light: Light
    fitted: bool
    reason: str = ""
    pixels: int = 0
    residual: float = float("nan")
    fallback_residual: float = float("nan")


def _smooth(x: np.ndarray, weight: np.ndarray, denom: np.ndarray) -> np.ndarray:
    """Normalised convolution: the Gaussian mean of ``x`` (H, W[, C]) float32 over the pixels of ``weight``
    (H, W) float32 (``denom``: its own Gaussian blur, (H, W) float32, > 0)."""
    w = weight if x.ndim == 2 else weight[..., None]
    out = cv2.GaussianBlur(np.ascontiguousarray(x * w, np.float32), (0, 0), _BLUR_PX)
    return out / (denom if x.ndim == 2 else denom[..., None])


def _samples(valid: np.ndarray) -> tuple:
    """(rows, cols) of at most :data:`_MAX_SAMPLES` valid pixels on a regular grid."""
    vs, us = np.nonzero(valid)
    step = max(1, int(np.ceil(len(vs) / _MAX_SAMPLES)))
    return vs[::step], us[::step]


def _trimmed_solve(A: np.ndarray, b: np.ndarray, keep: np.ndarray, prior: np.ndarray) -> tuple:
    """(x, residuals, keep): least squares of ``A x ~ b`` on ``keep``, pulled towards ``prior`` (4,) by a ridge of
    :data:`_RIDGE` times the mean eigenvalue of the normal matrix, then the pixels within :data:`_TRIM` robust
    sigmas of the new residuals."""
    N = A[keep].T @ A[keep]
    lam = _RIDGE * np.trace(N) / len(N)
    x = np.linalg.solve(N + lam * np.eye(len(N)), A[keep].T @ b[keep] + lam * prior)
    r = b - A @ x
    sigma = 1.4826 * np.median(np.abs(r[keep])) + 1e-6
    return x, r, np.abs(r) < _TRIM * sigma


def _fallback_prior(a: np.ndarray, normals: np.ndarray, smooth, q_s: np.ndarray, fallback: Light) -> tuple:
    """(x0 (4,), residual): the fallback light as the fit's unknowns (ambient, w = diffuse x direction towards the
    light) times its best gain g on the samples (``smooth``: the blurred image at the samples; ``q_s``: the
    blurred query there, (n,) float64), and the median absolute residual of ``q ~ g * blur(a * shade)``."""
    to_light = -np.asarray(fallback.direction_cam, np.float64)
    to_light /= max(np.linalg.norm(to_light), 1e-12)
    shade = fallback.ambient + fallback.diffuse * np.maximum(normals @ to_light.astype(np.float32), 0)
    s = smooth(a * shade).astype(np.float64)
    g = float(s @ q_s) / max(float(s @ s), 1e-12)
    return g * np.concatenate([[fallback.ambient], fallback.diffuse * to_light]), float(np.median(np.abs(q_s - g * s)))


def fit_light(query_gray: np.ndarray, albedo_gray: np.ndarray, normals: np.ndarray, valid: np.ndarray, *,
              fallback: Light, params: LightFitParams = LightFitParams()) -> LightFit:
    """Fit the renderer's light to a query (module docstring), or return ``fallback``.

    Parameters
    ----------
    query_gray : (H, W) float32 in [0, 1], the query crop's gray.
    albedo_gray : (H, W) float32 in [0, 1], the object's base colour rendered on that crop, gray.
    normals : (H, W, 3) float32, camera-frame unit normals facing the camera, as the shader lights them
        (:meth:`~refpose_cv.render.Renderer.render_surface`).
    valid : (H, W) bool, the pixels to fit on (on the render, and on the query mask where known).
    fallback : the light returned when the fit is ill-posed, and the fit's prior (:data:`_RIDGE`); its
        ``ambient + diffuse`` and ``specular`` are also the fitted light's.
    params : how a light from behind the object is told (:class:`~refpose_cv.config.LightFitParams`).

    Returns
    -------
    :class:`LightFit`.
    """
    q = np.asarray(query_gray, np.float32)
    a = np.asarray(albedo_gray, np.float32)
    if q.shape != a.shape or np.shape(valid) != q.shape or np.shape(normals) != q.shape + (3,):
        raise ImageError(f"query_gray, albedo_gray, normals, valid: expected (H, W), (H, W), (H, W, 3), (H, W); "
                         f"got {q.shape}, {a.shape}, {np.shape(normals)}, {np.shape(valid)}")
    valid = np.asarray(valid, bool) & (a > 1e-3) & np.isfinite(q) & np.isfinite(normals).all(axis=2)
    if int(valid.sum()) < _MIN_PIXELS:
        return LightFit(fallback, False, "too few pixels", int(valid.sum()))
    m = valid.astype(np.float32)
    denom = np.maximum(cv2.GaussianBlur(m, (0, 0), _BLUR_PX), np.float32(1e-6))
    vs, us = _samples(valid)

    def smooth(x):
        return _smooth(x, m, denom)[vs, us]

    q_s = smooth(q).astype(np.float64)
    prior, fb_residual = _fallback_prior(a, normals, smooth, q_s, fallback)
    data = _FitData(a_s=smooth(a), q_s=q_s, an=a[..., None] * normals, normals=normals, vs=vs, us=us, prior=prior,
                    smooth=smooth)
    # "linear" and "search": the first round has no shadows; "lit_share": the fallback's.
    x, r, share = _rounds(data, _lit(normals, prior) if params.behind == "lit_share" else None, params.min_lit)
    if params.behind == "search" and (x is None or _behind(x, None, params.min_lit)):
        # Behind by the linear rounds: the rounds from the fallback's shadows, and where these end behind too,
        # from the shadows of the light all round that fits best.
        x, r, share = _rounds(data, _lit(normals, prior), params.min_lit)
        if x is None:
            x, r, share = _searched(data, params.min_lit)
    fit = LightFit(fallback, False, "", len(vs), float(np.median(np.abs(r))), fb_residual)
    if x is None:
        return replace(fit, reason="light from behind the object")
    return _checked(x, fit, share, params.min_lit)


def _searched(data: "_FitData", min_lit: float) -> tuple:
    """:func:`_rounds` from the shadows of the light of :data:`_SEARCH_TO_LIGHT` whose one round (from its own
    shadows) leaves the least median absolute residual with a light not behind; (None, residuals, None) where
    every one is behind."""
    best, best_residual, r = None, np.inf, None
    for to_light in _SEARCH_TO_LIGHT.astype(np.float32):
        start = data.normals @ to_light > 0
        x, r, _ = _rounds(data, start, min_lit, rounds=1)
        if x is not None and float(np.median(np.abs(r))) < best_residual:
            best, best_residual = start, float(np.median(np.abs(r)))
    return (None, r, None) if best is None else _rounds(data, best, min_lit)


@dataclass(frozen=True)
class _FitData:
    """What :func:`fit_light`'s rounds solve with: ``a_s``, ``q_s`` (n,) float the blurred albedo and query at the
    ``n`` samples (``vs``, ``us``: their rows and columns); ``an`` (H, W, 3) float32 albedo x normal; ``normals``
    (H, W, 3) float32; ``prior`` (4,) the fallback's (ambient, w); ``smooth`` the blur at the samples."""

    a_s: np.ndarray
    q_s: np.ndarray
    an: np.ndarray
    normals: np.ndarray
    vs: np.ndarray
    us: np.ndarray
    prior: np.ndarray
    smooth: object


def _rounds(data: _FitData, start: Optional[np.ndarray], min_lit: float, rounds: int = _ITERATIONS) -> tuple:
    """(x (4,) or None, residuals (n,), lit share or None): ``rounds`` trimmed rounds, each shading only
    the pixels the last round's light lit. ``start`` None: the first round is linear (no shadows) and "behind" is
    judged on it by direction (:func:`_behind`); otherwise (H, W) bool, the pixels the first round shades, and
    every round is judged by its lit share. x is None where a round's light is behind."""
    keep, n = np.ones(len(data.vs), bool), len(data.vs)
    shaded = data.an if start is None else data.an * start[..., None]
    for i in range(rounds):
        A = np.column_stack([data.a_s, data.smooth(shaded)]).astype(np.float64)
        x, r, keep = _trimmed_solve(A, data.q_s, keep if keep.sum() >= _MIN_PIXELS else np.ones(n, bool), data.prior)
        lit = _lit(data.normals, x)
        share = None if start is None else float(lit[data.vs, data.us].mean())
        # Linear: judged on the first round (a light from behind leaves every pixel in shadow); else every round.
        if (i == 0 or start is not None) and _behind(x, share, min_lit):
            return None, r, share
        # The shadowed pixels (n . w <= 0 at this fit) carry the ambient term only.
        shaded = data.an * lit[..., None]
    return x, r, share


def _lit(normals: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of ``normals`` (H, W, 3) float32 that the light of (ambient, w) ``x`` (4,) lights
    (n . w > 0)."""
    return normals @ np.asarray(x[1:], np.float32) > 0


def _behind(x: np.ndarray, lit_share: Optional[float], min_lit: float) -> bool:
    """Whether the fitted (ambient, w) ``x`` (4,) has its light behind the object (or no direction at all). With
    ``lit_share`` None, the unit vector towards it has less than :data:`_MIN_FRONT` towards the camera (-z);
    otherwise ``lit_share``, the share of the fit's pixels it lights, is below ``min_lit``."""
    d = float(np.linalg.norm(x[1:]))
    if not d > _MIN_GAIN:
        return True
    return -x[3] / d < _MIN_FRONT if lit_share is None else lit_share < min_lit


def _checked(x: np.ndarray, fit: LightFit, lit_share: Optional[float], min_lit: float) -> LightFit:
    """The fitted (ambient, w) ``x`` (4,) as the light of ``fit`` (which holds the fallback), or ``fit`` with the
    reason where the fit is ill-posed (``lit_share``, ``min_lit``: as in :func:`_behind`)."""
    fallback = fit.light
    ambient, w = float(x[0]), np.asarray(x[1:], np.float64)
    diffuse = float(np.linalg.norm(w))
    if ambient + diffuse <= _MIN_GAIN or diffuse <= _MIN_GAIN:
        return replace(fit, reason="no diffuse term")
    if _behind(x, lit_share, min_lit):
        return replace(fit, reason="light from behind the object")
    to_light = w / diffuse
    if not fit.residual < (1.0 - _RESIDUAL_MARGIN) * fit.fallback_residual:
        return replace(fit, reason="residual no better than the fallback light's")
    # The camera gain scales both terms; keep the fallback's total so that the brightest shading stays in range.
    ambient = max(ambient, 0.0)
    s = (fallback.ambient + fallback.diffuse) / (ambient + diffuse)
    light = Light(direction_cam=tuple((-to_light).tolist()), ambient=ambient * s, diffuse=diffuse * s,
                  specular=fallback.specular)
    return replace(fit, light=light, fitted=True)


def fit_light_at(renderer: Renderer, mesh, cam_from_obj: np.ndarray, K: np.ndarray, query_rgb: np.ndarray,
                 query_mask: Optional[np.ndarray], fallback: Light,
                 params: LightFitParams = LightFitParams()) -> LightFit:
    """:func:`fit_light` on a query crop at a pose: the base colour and normals rendered there
    (:meth:`~refpose_cv.render.Renderer.render_surface`), on the crop area-downsampled to about :data:`_FIT_SIDE`.

    Parameters
    ----------
    renderer, mesh : the renderer and the object (mm).
    cam_from_obj : (4, 4) float mm, the pose.
    K : (3, 3) float, the crop's camera.
    query_rgb : (S, S, 3) uint8 BGR, the query crop.
    query_mask : (S, S) bool query mask on the crop, or None (box only: the render's mask alone).
    fallback, params : as in :func:`fit_light`.
    """
    if query_rgb.ndim != 3 or query_rgb.dtype != np.uint8:
        raise ImageError(f"query_rgb: expected (S, S, 3) uint8, got {query_rgb.shape} {query_rgb.dtype}")
    if query_mask is not None and np.shape(query_mask) != query_rgb.shape[:2]:
        raise InputError(f"query_mask: expected {query_rgb.shape[:2]}, got {np.shape(query_mask)}")
    surface = renderer.render_surface(mesh, cam_from_obj, K, query_rgb.shape[:2])
    f = max(1, query_rgb.shape[0] // _FIT_SIDE)
    mask = surface.mask if query_mask is None else surface.mask & np.asarray(query_mask, bool)
    q, a, normals, inside = (_downsampled(x, f) for x in (to_gray(query_rgb), to_gray(surface.albedo),
                                                           surface.normals, mask.astype(np.float32)))
    # Area averages of unit normals, made unit again; the fit keeps the pixels wholly on the (visible) object.
    length = np.sqrt(np.einsum("ijk,ijk->ij", normals, normals))
    valid = (inside > 0.999) & (length > 0.5)
    return fit_light(q, a, normals / np.maximum(length, 1e-6)[..., None], valid, fallback=fallback, params=params)


def _downsampled(image: np.ndarray, factor: int) -> np.ndarray:
    """``image`` (H, W[, C]) float32 area-averaged over ``factor`` x ``factor`` blocks (itself for factor 1)."""
    if factor == 1:
        return image
    h, w = image.shape[0] // factor, image.shape[1] // factor
    return cv2.resize(np.ascontiguousarray(image[:h * factor, :w * factor]), (w, h), interpolation=cv2.INTER_AREA)
