"""The estimated box mask's boundary moved onto the image's edges (``EstimatorConfig.box_mask_snap``; issue 9).

The box mask (:mod:`refpose_cv.boxseg`, :mod:`refpose_cv.objmask`) is found on a 128-pixel crop of the enlarged
box, so its boundary is quantised to crop pixels and GrabCut's smoothness rounds it inward at corners and thin
parts (its extent is 3-5 % short of the GT mask's on the decision sets; where it runs along the object it is on
the GT edge to about 0.3 px: RESULTS.md, "Box-mask boundary, ninth session"). Here every boundary point of the
mask moves along its outward normal, at the image's own resolution, to the strongest colour edge within
``radius`` crop pixels:

1. the outward normal of each contour point from the gradient of the blurred mask (holes too);
2. the colour profile along the normal, sampled every ``step`` pixels of the image (bilinear, lightly blurred),
   and its colour change per pixel between neighbouring samples, weighted by a Gaussian prior on the offset;
3. a point's confidence: how far its strongest change stands above the profile's ends, relative to it; a
   point below ``min_confidence`` or ``min_edge`` keeps its place (offset 0);
4. the offsets smoothed along the contour (running median), the moved polygon kept in the box and filled.

Images are (H, W, 3) uint8 BGR, masks (H, W) bool, boxes [x, y, w, h] pixels with pixel centres at integers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from .crop import validate_bbox
from .errors import InputError

__all__ = ["SnapParams", "SnapResult", "snap_mask_to_edges", "untrusted_boundary"]


@dataclass(frozen=True)
class SnapParams:
    """Parameters of :func:`snap_mask_to_edges`.

    radius : how far a boundary point may move along its normal, in pixels of the box mask's crop (the image
        pixels per crop pixel are ``enlarge * max(w, h) / crop_size``; at least ``min_radius_px`` image pixels).
    min_radius_px : the smallest search radius in image pixels.
    crop_size, enlarge : the box mask's crop (:class:`refpose_cv.boxseg.SegmenterParams`), for the radius' unit.
    step : sample spacing along the normal, image pixels.
    blur_px : sigma of the Gaussian blur of the image before the profiles, image pixels.
    prior : sigma of the Gaussian prior on the offset, as a multiple of the radius.
    min_edge : smallest colour change a point moves to, in 8-bit colour units per image pixel (Euclidean in BGR).
    min_confidence : smallest (peak - max(ends)) / peak of a point's profile for it to move.
    smooth : half-window of the running median of the offsets along the contour, in crop pixels.
    """

    radius: float = 4.0
    min_radius_px: float = 3.0
    crop_size: int = 128
    enlarge: float = 1.4
    step: float = 0.5
    blur_px: float = 0.7
    prior: float = 1.0
    min_edge: float = 6.0
    min_confidence: float = 0.5
    smooth: float = 2.0

    def __post_init__(self):
        if not (self.radius > 0 and self.min_radius_px > 0 and self.crop_size >= 16 and self.enlarge >= 1.0
                and 0 < self.step <= 2.0 and self.blur_px >= 0 and self.prior > 0 and self.min_edge >= 0
                and 0 <= self.min_confidence < 1 and self.smooth >= 0):
            raise InputError(f"SnapParams: expected radius, min_radius_px, prior > 0, crop_size >= 16, enlarge >= 1, "
                             f"0 < step <= 2, blur_px, min_edge, smooth >= 0, 0 <= min_confidence < 1, got {self}")

    def radius_px(self, bbox: np.ndarray) -> float:
        """The search radius in image pixels for the box ``bbox`` [x, y, w, h] px."""
        scale = self.enlarge * max(float(bbox[2]), float(bbox[3])) / self.crop_size
        return max(self.radius * scale, self.min_radius_px)


@dataclass(frozen=True)
class SnapResult:
    """What :func:`snap_mask_to_edges` did.

    mask : (H, W) bool, the snapped mask.
    points : (N, 2) float64, the contour points before the move, image pixels (x, y).
    moved : (N, 2) float64, the same points after the move (on the snapped mask's edge), image pixels.
    offsets : (N,) float64, the (smoothed) move of each point along its outward normal, image pixels.
    confidence : (N,) float64 in [0, 1], each point's edge confidence (0 where it did not qualify).
    """

    mask: np.ndarray
    points: np.ndarray
    moved: np.ndarray
    offsets: np.ndarray
    confidence: np.ndarray


def _roi(bbox: np.ndarray, pad: float, hw: tuple) -> tuple:
    """(x0, y0, x1, y1) int: the box grown by ``pad`` px, inside the image of shape ``hw``."""
    H, W = hw
    x0, y0 = max(int(np.floor(bbox[0] - pad)), 0), max(int(np.floor(bbox[1] - pad)), 0)
    x1 = min(int(np.ceil(bbox[0] + bbox[2] + pad)) + 1, W)
    y1 = min(int(np.ceil(bbox[1] + bbox[3] + pad)) + 1, H)
    return x0, y0, x1, y1


def _contour_normals(mask: np.ndarray, sigma: float) -> tuple:
    """(contours: list of (Ni, 2) int arrays (x, y), normals: list of (Ni, 2) float64 outward unit normals) of
    the (h, w) bool ``mask``, holes included (their normals point into the hole)."""
    cnts, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    # The blurred mask falls outward: its negative gradient is the outward normal, for outer and hole contours.
    soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma)
    gx, gy = cv2.Sobel(soft, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(soft, cv2.CV_32F, 0, 1, ksize=3)
    out_c, out_n = [], []
    for c in cnts:
        p = c[:, 0].astype(np.int64)
        if len(p) < 8:
            continue  # specks: nothing to snap
        n = -np.stack([gx[p[:, 1], p[:, 0]], gy[p[:, 1], p[:, 0]]], 1).astype(np.float64)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(norm > 1e-6, n / np.maximum(norm, 1e-6), 0.0)
        out_c.append(p)
        out_n.append(n)
    return out_c, out_n


def _edge_offsets(image: np.ndarray, base: np.ndarray, normals: np.ndarray, radius: float,
                  params: SnapParams) -> tuple:
    """(offset (N,), confidence (N,)): the strongest colour edge along each normal from the boundary points
    ``base`` (N, 2) px of the (h, w, 3) float32 ``image``, within ``radius`` px; offset 0 where not confident."""
    t = np.arange(-radius - 0.5 * params.step, radius + 0.5 * params.step + 1e-9, params.step)
    pts = base[:, None, :] + t[None, :, None] * normals[:, None, :]  # (N, T, 2)
    # Bilinear colour samples along each normal, then the colour change per pixel between neighbours.
    cols = cv2.remap(image, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)  # (N, T, 3)
    change = np.linalg.norm(np.diff(cols, axis=1), axis=2) / params.step  # (N, T-1) at the midpoints
    mid = 0.5 * (t[1:] + t[:-1])
    score = change * np.exp(-0.5 * (mid / (params.prior * radius)) ** 2)[None]
    k = np.argmax(score, axis=1)
    peak = change[np.arange(len(k)), k]
    # Confidence: the peak against the profile's two ends (an edge blurred over a few pixels keeps a high
    # median, but a lone edge falls off towards both ends; texture or two edges in the window do not).
    ends = np.maximum(change[:, 0], change[:, -1])
    conf = np.clip((peak - ends) / np.maximum(peak, 1e-6), 0.0, 1.0)
    ok = (peak >= params.min_edge) & (conf >= params.min_confidence)
    return np.where(ok, mid[k], 0.0), np.where(ok, conf, 0.0)


def _running_median(x: np.ndarray, half: int) -> np.ndarray:
    """Running median of the closed contour's values ``x`` (N,) over ``2 * half + 1`` neighbours."""
    if half < 1 or len(x) < 2 * half + 1:
        return x
    idx = (np.arange(len(x))[:, None] + np.arange(-half, half + 1)[None]) % len(x)
    return np.median(x[idx], axis=1)


def snap_mask_to_edges(image_bgr: np.ndarray, mask: np.ndarray, bbox, *,
                       params: SnapParams = SnapParams()) -> Optional[SnapResult]:
    """Move the boundary of an estimated box mask onto the strongest nearby colour edges.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 BGR image.
    mask : (H, W) bool, the object's estimated mask inside ``bbox`` (e.g. :func:`refpose_cv.boxseg.estimate_box_mask`).
    bbox : [x, y, w, h] detection box, pixels; the snapped mask stays inside it.
    params : :class:`SnapParams`.

    Returns
    -------
    :class:`SnapResult`, or None when the mask has no contour to move (empty, or only specks).
    """
    image_bgr, mask = np.asarray(image_bgr), np.asarray(mask)
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
        raise InputError(f"image_bgr: expected (H, W, 3) uint8 BGR, got {image_bgr.dtype} {image_bgr.shape}")
    if mask.shape != image_bgr.shape[:2] or mask.dtype != bool:
        raise InputError(f"mask: expected an {image_bgr.shape[:2]} bool mask like the image, got "
                         f"{mask.dtype} {mask.shape}")
    box = validate_bbox(bbox, image_bgr.shape[:2])
    radius = params.radius_px(box)
    x0, y0, x1, y1 = _roi(box, radius + 3.0, image_bgr.shape[:2])
    sub = mask[y0:y1, x0:x1]
    contours, normals = _contour_normals(sub, max(1.0, 0.5 * radius))
    if not contours:
        return None
    img = image_bgr[y0:y1, x0:x1].astype(np.float32)
    if params.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), params.blur_px)
    half = int(round(params.smooth * radius / params.radius))  # the smoothing window in image pixels
    moved, all_p, all_m, all_o, all_c = [], [], [], [], []
    lo = np.array([box[0] - 0.5 - x0, box[1] - 0.5 - y0])
    hi = np.array([box[0] + box[2] - 0.5 - x0, box[1] + box[3] - 0.5 - y0])
    for p, n in zip(contours, normals):
        base = p + 0.5 * n  # the mask's edge lies half a pixel out from its boundary pixels' centres
        off, conf = _edge_offsets(img, base, n, radius, params)
        off = _running_median(off, half)
        q = np.clip(base + (off - 0.5)[:, None] * n, lo, hi)  # back to the centres of the outermost pixels
        moved.append(np.round(q * 16).astype(np.int32).reshape(-1, 1, 2))
        all_p.append(base + [x0, y0])
        all_m.append(np.clip(base + off[:, None] * n, lo, hi) + [x0, y0])
        all_o.append(off)
        all_c.append(conf)
    out_sub = np.zeros(sub.shape, np.uint8)
    cv2.fillPoly(out_sub, moved, 1, lineType=cv2.LINE_8, shift=4)  # holes stay holes: polygons fill even-odd
    out = np.zeros(mask.shape, bool)
    out[y0:y1, x0:x1] = out_sub.astype(bool)
    return SnapResult(mask=out, points=np.concatenate(all_p), moved=np.concatenate(all_m),
                      offsets=np.concatenate(all_o), confidence=np.concatenate(all_c))


def untrusted_boundary(result: SnapResult, *, band_px: float = 3.0) -> np.ndarray:
    """Where the snapped mask's boundary has no image edge to support it (``box_mask_snap_trust``).

    A boundary point whose profile held no confident edge (``confidence`` 0) is as likely clutter, shadow or an
    occluder's region as the object's outline; the silhouette term then ignores the mask's boundary there.

    Parameters
    ----------
    result : a :class:`SnapResult`.
    band_px : how far from such a point the boundary counts as unsupported, image pixels.

    Returns
    -------
    (H, W) bool: pixels within ``band_px`` of an unsupported point and nearer to it than to any supported one.
    """
    shape = result.mask.shape
    ok = result.confidence > 0
    dist = []
    for sel in (ok, ~ok):
        canvas = np.full(shape, 255, np.uint8)
        q = np.rint(result.moved[sel]).astype(np.int64)
        q = q[(q[:, 0] >= 0) & (q[:, 0] < shape[1]) & (q[:, 1] >= 0) & (q[:, 1] < shape[0])]
        canvas[q[:, 1], q[:, 0]] = 0
        dist.append(cv2.distanceTransform(canvas, cv2.DIST_L2, 3) if len(q) else np.full(shape, np.inf, np.float32))
    return (dist[1] <= band_px) & (dist[1] < dist[0])
