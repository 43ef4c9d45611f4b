"""Silhouette correspondences for refinement: the rendered contour matched to query edges.

Optical flow has little to follow inside a textureless object; its outline is what remains.
For points on the reference silhouette (whose 3D point is known from G_r), the nearest query
edge along the silhouette normal with a compatible orientation gives a 2D target (the
classical moving-edges search of model-based trackers). With a query mask, the mask's own
boundary is the edge map.

Such a match fixes the contour along its normal only, yet PnP takes it as a point pair, which also holds the
point still along the contour; :func:`tangential_motion` supplies that part from the flow
(``EstimatorConfig.silhouette_slide``). On a visible mask, :func:`boundary_trust` weighs each match by whether
it can be the object's own boundary rather than an occluder's or the image border's
(``EstimatorConfig.silhouette_occlusion``).

With a query mask, :func:`subpixel_mask_matches` puts both boundaries where their blurred masks cross 1/2 along the
normal, at sub-pixel precision, instead of at the nearest edge pixel (``EstimatorConfig.silhouette_subpixel``): the
pixel search of :func:`contour_matches` on the mask's inner boundary (``m ^ erode(m)``, two pixels thick across
diagonal steps, inward ties first) finds the query's boundary a mean 0.15 crop px inside the rendered one at the true
pose, which holds refinement's depth ~0.3 % too far.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from .constants import CONTOUR_CANNY_THRESHOLDS
from .errors import InputError

__all__ = ["query_edges", "silhouette_points", "contour_matches", "subpixel_mask_matches", "boundary_trust",
           "tangential_motion"]


def query_edges(gray_u8: np.ndarray, mask: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
    """Edge map (S, S) bool and unit gradient directions (S, S, 2) float32 of the query crop.

    With a mask the edges are the mask's boundary; otherwise Canny edges of the image.
    """
    if mask is not None:
        m = mask.astype(np.uint8)
        edges = (m ^ cv2.erode(m, np.ones((3, 3), np.uint8))).astype(bool)
        src = cv2.GaussianBlur(m.astype(np.float32), (0, 0), 1.5)
    else:
        src = cv2.GaussianBlur(gray_u8, (0, 0), 1.2)
        edges = cv2.Canny(src, *CONTOUR_CANNY_THRESHOLDS, L2gradient=True) > 0
        src = src.astype(np.float32)
    gx = cv2.Sobel(src, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(src, cv2.CV_32F, 0, 1, ksize=3)
    n = np.sqrt(gx * gx + gy * gy) + 1e-9
    return edges, np.stack([gx / n, gy / n], axis=-1)


def silhouette_points(mask: np.ndarray, *, step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Every ``step``-th pixel of a silhouette's outer contour with its outward unit normal.

    mask : (S, S) bool silhouette. Returns (points (n, 2) int u, v px, inside the mask; normals (n, 2) float32,
    from the gradient of the blurred mask); points where that gradient vanishes are left out.
    """
    m = mask.astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2), int), np.zeros((0, 2), np.float32)
    pts = np.concatenate([c.reshape(-1, 2) for c in contours])[::step]  # (n, 2) u, v inside the mask
    blur = cv2.GaussianBlur(m.astype(np.float32), (0, 0), 2.0)
    gx = cv2.Sobel(blur, cv2.CV_32F, 1, 0, ksize=3)[pts[:, 1], pts[:, 0]]
    gy = cv2.Sobel(blur, cv2.CV_32F, 0, 1, ksize=3)[pts[:, 1], pts[:, 0]]
    norm = np.sqrt(gx * gx + gy * gy)
    keep = norm > 1e-6
    return pts[keep], -np.stack([gx[keep], gy[keep]], 1) / norm[keep, None]  # outward normal


def contour_matches(
    ref_mask: np.ndarray,
    ref_geometry: np.ndarray,
    edges: np.ndarray,
    edge_dirs: np.ndarray,
    *,
    search_px: int = 12,
    step: int = 2,
    min_cos: float = 0.8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Match the reference silhouette to query edges along its normals, with the signed offset of each match.

    Parameters
    ----------
    ref_mask : (S, S) bool reference silhouette; ref_geometry : (S, S, 3) float32 mm, its G.
    edges : (S, S) bool query edges; edge_dirs : (S, S, 2) float32 unit gradient directions.
    search_px : half-length of the search along the normal, pixels.
    step : keep every ``step``-th contour pixel.
    min_cos : |cos| between the silhouette normal and the edge's gradient for a compatible edge.

    Returns
    -------
    (image_points (n, 2) float64 px, object_points (n, 3) float64 mm, offsets (n,) float64 px, normals (n, 2)
    float64): each offset is the distance from the silhouette point to its match along the point's outward unit
    normal (> 0: the query edge lies outside the reference silhouette, < 0: inside it); the silhouette point is
    ``image_points - offsets[:, None] * normals``.
    """
    pts, normal = silhouette_points(ref_mask, step=step)
    if len(pts) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2))
    offsets = np.arange(-search_px, search_px + 1)
    order = np.argsort(np.abs(offsets), kind="stable")  # nearest first
    offsets = offsets[order]
    s = edges.shape[0]
    cand = pts[:, None, :] + offsets[None, :, None] * normal[:, None, :]  # (n, L, 2)
    ui = np.clip(np.rint(cand[..., 0]).astype(int), 0, s - 1)
    vi = np.clip(np.rint(cand[..., 1]).astype(int), 0, s - 1)
    inside = (cand[..., 0] >= 0) & (cand[..., 0] < s) & (cand[..., 1] >= 0) & (cand[..., 1] < s)
    dirs = edge_dirs[vi, ui]  # (n, L, 2)
    compatible = np.abs((dirs * normal[:, None, :]).sum(-1)) >= min_cos
    hit = edges[vi, ui] & inside & compatible
    has = hit.any(axis=1)
    first = np.argmax(hit, axis=1)
    idx = np.nonzero(has)[0]
    target = cand[idx, first[idx]]
    obj = ref_geometry[pts[idx, 1], pts[idx, 0]].astype(np.float64)
    return (target.astype(np.float64), obj, offsets[first[idx]].astype(np.float64),
            normal[idx].astype(np.float64))


def _half_crossings(level: np.ndarray, pts: np.ndarray, normals: np.ndarray, *, search_px: int,
                    around: np.ndarray) -> np.ndarray:
    """Where ``level`` falls through 1/2 along each normal, the crossing nearest ``around``.

    level : (S, S) float32 in [0, 1], a blurred mask (0 beyond the crop); pts : (n, 2) px (u, v); normals : (n, 2)
    unit outward normals; around : (n,) px. Returns (n,) float64 px along the normal from each point (the
    linear interpolation between half-pixel samples, bilinear ones of ``level``), NaN where none lies within
    ``search_px``.
    """
    o = np.arange(-2 * search_px, 2 * search_px + 1) * 0.5  # (L,) px
    cand = pts[:, None, :] + o[None, :, None] * normals[:, None, :]  # (n, L, 2)
    val = cv2.remap(level, cand[..., 0].astype(np.float32), cand[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0.0).astype(np.float64)  # (n, L)
    a, b = val[:, :-1], val[:, 1:]
    # Inside to outside along the outward normal only: the same orientation on both sides.
    down = (a >= 0.5) & (b < 0.5)
    at = o[:-1][None, :] + 0.5 * (a - 0.5) / np.where(down, a - b, 1.0)  # (n, L - 1)
    dist = np.where(down, np.abs(at - around[:, None]), np.inf)
    k = np.argmin(dist, axis=1)
    rows = np.arange(len(pts))
    return np.where(np.isfinite(dist[rows, k]), at[rows, k], np.nan)


def subpixel_mask_matches(ref_mask: np.ndarray, ref_geometry: np.ndarray, query_mask: np.ndarray, *,
                          search_px: int = 12, step: int = 2, sigma_px: float = 1.0, min_cos: float = 0.8,
                          untrusted: Optional[np.ndarray] = None) -> tuple:
    """:func:`contour_matches` on a query mask, with both boundaries located alike at sub-pixel precision.

    Along each reference contour point's outward normal, the reference's boundary and the query's are where
    their masks, blurred alike by ``sigma_px``, cross 1/2 (the query's crossing nearest the reference's); the
    offset is their difference. The same rule on both sides makes it exact by construction where the two masks
    agree (offset 0 for identical masks, ``d`` for a mask grown by ``d``), whatever the pixel grid; the blur's
    own shift of a curved boundary (~ sigma^2 x curvature / 2) is the same on both sides and cancels.

    Parameters
    ----------
    ref_mask : (S, S) bool reference silhouette; ref_geometry : (S, S, 3) float32 mm, its G.
    query_mask : (S, S) bool query mask on the same crop.
    search_px : half-length of the search along the normal, pixels.
    step : keep every ``step``-th contour pixel.
    sigma_px : Gaussian blur of both masks, pixels (> 0).
    min_cos : cos between the normal and the query level's outward gradient at the match, at least.
    untrusted : (S, S) bool, query pixels whose boundary is not to be matched, or None.

    Returns
    -------
    As :func:`contour_matches`: (image_points (n, 2) float64 px, object_points (n, 3) float64 mm, offsets (n,)
    float64 px, normals (n, 2) float64); the silhouette point is ``image_points - offsets[:, None] * normals``.
    """
    if not float(sigma_px) > 0 or ref_mask.shape != query_mask.shape:
        raise InputError(f"sigma_px > 0 and masks of one shape expected, got {sigma_px!r}, {ref_mask.shape} and "
                         f"{query_mask.shape}")
    pts, normal = silhouette_points(ref_mask, step=step)
    if len(pts) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2))
    pf, nf = pts.astype(np.float64), normal.astype(np.float64)
    ref_level = cv2.GaussianBlur(ref_mask.astype(np.float32), (0, 0), float(sigma_px))
    query_level = cv2.GaussianBlur(query_mask.astype(np.float32), (0, 0), float(sigma_px))
    own = _half_crossings(ref_level, pf, nf, search_px=search_px, around=np.full(len(pf), 0.5))
    theirs = _half_crossings(query_level, pf, nf, search_px=search_px, around=np.where(np.isfinite(own), own, 0.5))
    keep = np.isfinite(own) & np.isfinite(theirs)
    offsets = np.where(keep, theirs - own, 0.0)
    target = pf + offsets[:, None] * nf
    s = query_mask.shape[0]
    ui = np.clip(np.rint(target[:, 0]).astype(int), 0, s - 1)
    vi = np.clip(np.rint(target[:, 1]).astype(int), 0, s - 1)
    # An orientation-compatible boundary, as contour_matches asks of its edges: the query's falls outward there.
    gx = cv2.Sobel(query_level, cv2.CV_32F, 1, 0, ksize=3)[vi, ui]
    gy = cv2.Sobel(query_level, cv2.CV_32F, 0, 1, ksize=3)[vi, ui]
    keep &= -(gx * nf[:, 0] + gy * nf[:, 1]) >= min_cos * (np.sqrt(gx * gx + gy * gy) + 1e-9)
    if untrusted is not None:
        keep &= ~untrusted[vi, ui]
    obj = ref_geometry[pts[keep, 1], pts[keep, 0]].astype(np.float64)
    return target[keep], obj, offsets[keep], nf[keep]


def boundary_trust(
    offsets: np.ndarray,
    targets: np.ndarray,
    *,
    inward_tol_px: float,
    inward_weight: float,
    outside: Optional[np.ndarray] = None,
    outside_px: int = 2,
) -> np.ndarray:
    """How far each silhouette match on a *visible* mask's boundary is the object's own outline.

    A visible mask is the object's silhouette less what occluders (and the image border) hide: it never extends
    past the object. A match that pushes the reference contour outward (``offset`` > -``inward_tol_px``) is
    the object's own boundary; one that pulls it inward by more is ambiguous, an occluder's edge or a pose
    error, and gets ``inward_weight``. A match on the mask's cut by the image border (within ``outside_px`` of
    ``outside``, the crop's pixels beyond the image) is the border's, not the object's, and gets 0.

    Parameters
    ----------
    offsets : (n,) float64 px, signed match offsets of :func:`contour_matches` (> 0 outward).
    targets : (n, 2) float64 px, the matched query points (u, v) in the crop.
    inward_tol_px : inward offsets up to this are trusted (pose noise), pixels.
    inward_weight : weight of the ambiguous (inward) matches, in [0, 1].
    outside : (S, S) bool, crop pixels outside the image, or None (no truncation known).
    outside_px : a match this close to ``outside`` is on the border's cut, pixels.

    Returns
    -------
    (n,) float64 weights in [0, 1].
    """
    offsets = np.asarray(offsets, dtype=np.float64)
    out = offsets[offsets > 0]
    # The outward matches measure the pose's own error: inward ones as far count as the object's too.
    tol = max(float(inward_tol_px), float(np.quantile(out, 0.9)) if len(out) else 0.0)
    w = np.where(offsets < -tol, float(inward_weight), 1.0)
    if outside is not None and outside.any() and len(w):
        k = 2 * int(outside_px) + 1
        near = cv2.dilate(outside.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        s = outside.shape[0]
        ui = np.clip(np.rint(targets[:, 0]).astype(int), 0, s - 1)
        vi = np.clip(np.rint(targets[:, 1]).astype(int), 0, s - 1)
        w = np.where(near[vi, ui], 0.0, w)
    return w


def tangential_motion(
    flow: np.ndarray,
    valid: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    *,
    sigma_px: float = 8.0,
    min_support: float = 0.05,
) -> np.ndarray:
    """The object's image motion along the silhouette at each contour point, from the flow inside it.

    A silhouette match fixes where the contour lies along its normal only; as a point pair in PnP it also holds
    the point still along the contour, which pins the pose where the outline alone cannot tell it (a straight
    edge slides along itself). The flow near each point (``valid`` pixels, Gaussian-weighted) says how the
    object moved there; its tangential part is added to the match, its normal part left to the edge.

    Parameters
    ----------
    flow : (S, S, 2) float32 px, query -> reference (the reference point at q + f(q) is seen at q).
    valid : (S, S) bool, pixels whose flow is trusted.
    points : (n, 2) float64 px, contour points (u, v) on the reference silhouette.
    normals : (n, 2) float64, their outward unit normals.
    sigma_px : Gaussian radius of the local average, pixels.
    min_support : points with less weighted valid area around them (share of a full neighbourhood) get 0.

    Returns
    -------
    (n, 2) float64 px, the tangential displacement reference -> query at each point.
    """
    if not len(points) or not valid.any():
        return np.zeros((len(points), 2))
    v = valid.astype(np.float32)
    wsum = cv2.GaussianBlur(v, (0, 0), sigma_px)
    s = valid.shape[0]
    ui = np.clip(np.rint(points[:, 0]).astype(int), 0, s - 1)
    vi = np.clip(np.rint(points[:, 1]).astype(int), 0, s - 1)
    support = wsum[vi, ui]
    d = np.stack([cv2.GaussianBlur(-flow[..., c] * v, (0, 0), sigma_px)[vi, ui] for c in (0, 1)], 1).astype(np.float64)
    d = np.where(support[:, None] >= min_support, d / np.maximum(support[:, None], 1e-9), 0.0)
    return d - (d * normals).sum(1, keepdims=True) * normals
