"""Telling a pose from its flip: silhouette-keeping flips of an object and appearance measures that survive lighting.

A box turned 180 degrees about one of its axes, or a can turned end over end, casts the same outline: edge and
silhouette scores (:mod:`refpose_cv.scoring`) rate a pose and its flip alike, and on such objects most final
errors are flips (150-180 degrees). The printing inside the outline differs. This module

* lists an object's candidate flips: rotations by 180 degrees about its principal (and object-frame) axes
  through its bounding-box centre (:func:`flip_transforms`), which are symmetries of a box's or a cylinder's
  shape, and about the camera ray through that centre, which keeps any point-symmetric outline
  (:func:`flip_candidates`);
* renders a pose and its flips on one crop of the query (:func:`rate_poses`) and keeps the flips whose
  silhouette matches the pose's (:func:`choose_flip`), and
* rates each render against the query with an appearance measure (:data:`MEASURES`) chosen to survive the
  render/photo gap: log-chromaticity correlation (per-channel gains and Lambertian shading cancel in colour
  ratios), multi-scale local NCC of gray, census-transform agreement, mutual information, or the gradient
  correlation of :mod:`refpose_cv.appearance`.

Frames: ``cam_from_obj`` (4, 4) float64, mm; ``obj_from_flipped`` (4, 4) maps the flipped object's points into
the object frame, so the flipped pose is ``cam_from_obj @ obj_from_flipped``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal, Optional, Sequence

import cv2
import numpy as np

from .appearance import gradient_ncc
from .crop import ImageQuery, crop_image, make_crop
from .geometry import validate_pose
from .errors import InputError, InputTypeError
from .mesh import Mesh
from .photometric import to_gray
from .render import Renderer
from .templates import TEMPLATE_LIGHT

__all__ = ["MEASURES", "FlipParams", "flip_transforms", "revolution_axis", "spin_transforms", "flip_candidates",
           "appearance_measure", "render_on_crop", "compared_region", "rate_poses", "rate_aligned", "choose_flip",
           "best_flip", "top_flips"]

#: Appearance measures :func:`appearance_measure` knows.
MEASURES = ("chroma", "lncc", "census", "mi", "gradient")

Measure = Literal["chroma", "lncc", "census", "mi", "gradient"]


@dataclass(frozen=True)
class FlipParams:
    """How a refined pose is compared with its flips.

    measure : the appearance measure (:data:`MEASURES`).
    size : side of the crop the pose and its flips are rendered and compared on, pixels.
    min_iou : a flip is a candidate only if its silhouette's IoU with the pose's is at least this (it keeps
        the outline, so edges and silhouette cannot tell them apart).
    margin : a candidate replaces the best hypothesis only if rated more than this above it.
    min_pixels : fewer compared pixels than this: no decision (the pose is kept).
    hypotheses : how many of the best hypotheses (by agreement) are compared with their flips.
    weight : weight of appearance against the outline agreement in a candidate's rating.
    spin : 0 (off) or n >= 2: for a mesh that is nearly a body of revolution (:func:`revolution_axis`), the family
        also holds the turns about that axis by k 360/n degrees and the same composed with a half turn across it
        (:func:`flip_candidates`): a textured can or capsule's flips are half turns at any phase about it.
    spin_top : 0 (all) or k >= 1: of those spin members that keep the outline, only the k rated best by appearance
        alone go on to ``extra`` (verifier, encoder) and can win (:func:`choose_flip`, :func:`top_flips`): the
        colour ratios are cheap, ``extra`` is not.
    spin_size : 0 or a side in [16, 1024] pixels: with ``spin_top``, the spin members are first rated (outline and
        colour ratios) on a crop of this side, and only the ``spin_top`` best are rendered on the family's crop
        (``size``) and rated with it; 0: every member is rendered on that crop.
    spin_noise : with ``spin``, each spin member's appearance is lowered by the standard deviation of the
        appearance over its family's spin members that keep the outline (with ``spin_size``, their ratings on that
        crop): the members that go on are the best of up to 2 (n - 1) draws by appearance, so a member picked by
        noise alone stands about that spread above a typical one; a print that fixes the spin raises the right
        member by more. False: no such penalty.
    """

    measure: Measure = "chroma"
    size: int = 128
    min_iou: float = 0.85
    margin: float = 0.05
    min_pixels: int = 200
    hypotheses: int = 2
    weight: float = 1.0
    spin: int = 0
    spin_top: int = 0
    spin_size: int = 0
    spin_noise: bool = False

    def __post_init__(self):
        if self.measure not in MEASURES:
            raise InputError(f"measure: expected one of {MEASURES}, got {self.measure!r}")
        if not (isinstance(self.size, (int, np.integer)) and 16 <= self.size <= 1024):
            raise InputError(f"size: expected an int in [16, 1024] pixels, got {self.size!r}")
        if not 0.0 <= self.min_iou <= 1.0:
            raise InputError(f"min_iou: expected a value in [0, 1], got {self.min_iou!r}")
        if not np.isfinite(self.margin) or self.margin < 0:
            raise InputError(f"margin: expected a finite value >= 0, got {self.margin!r}")
        if not (isinstance(self.hypotheses, (int, np.integer)) and self.hypotheses >= 1):
            raise InputError(f"hypotheses: expected an int >= 1, got {self.hypotheses!r}")
        if not np.isfinite(self.weight) or self.weight < 0:
            raise InputError(f"weight: expected a finite value >= 0, got {self.weight!r}")
        if isinstance(self.spin, bool) or not isinstance(self.spin, (int, np.integer)) \
                or not (self.spin == 0 or 2 <= self.spin <= 36):
            raise InputError(f"spin: expected 0 or an int in [2, 36], got {self.spin!r}")
        if isinstance(self.spin_top, bool) or not isinstance(self.spin_top, (int, np.integer)) or self.spin_top < 0:
            raise InputError(f"spin_top: expected an int >= 0, got {self.spin_top!r}")
        if isinstance(self.spin_size, bool) or not isinstance(self.spin_size, (int, np.integer)) \
                or not (self.spin_size == 0 or 16 <= self.spin_size <= 1024):
            raise InputError(f"spin_size: expected 0 or an int in [16, 1024] pixels, got {self.spin_size!r}")
        if not isinstance(self.spin_noise, (bool, np.bool_)):
            raise InputError(f"spin_noise: expected True or False, got {self.spin_noise!r}")


def _principal_axes(mesh: Mesh) -> np.ndarray:
    """(3, 3) rows: the principal axes of the mesh surface (area-weighted triangle centroids), object frame."""
    return _principal_moments(mesh)[1]


def _principal_moments(mesh: Mesh) -> tuple:
    """(3,) ascending second moments, mm^2, and (3, 3) rows: the principal axes of the mesh surface
    (area-weighted triangle centroids), object frame."""
    v, f = mesh.vertices.astype(np.float64), mesh.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    cen = (a + b + c) / 3.0
    w = area / max(area.sum(), 1e-12)
    mu = w @ cen
    d = cen - mu
    cov = (d * w[:, None]).T @ d
    moments, vecs = np.linalg.eigh(cov)
    return moments, vecs.T


_REVOLUTION_RTOL = 0.05
"""Two principal moments this close (relative) make the third principal axis a candidate axis of revolution."""


def revolution_axis(mesh: Mesh) -> Optional[np.ndarray]:
    """(3,) unit axis, object frame, about which ``mesh`` is nearly a body of revolution (the principal axis whose
    moment differs from the two others, those within ``_REVOLUTION_RTOL`` of each other), snapped to the frame's
    axis within 10 degrees; None when no two moments are that close (or all three are). A square-section box
    qualifies too: the turns that change its outline are then dropped by the flip check's IoU test."""
    return _revolution_axis(*_principal_moments(mesh))


def _revolution_axis(m: np.ndarray, axes: np.ndarray) -> Optional[np.ndarray]:
    """:func:`revolution_axis` from the mesh's ascending principal moments ``m`` (3,) and axes (3, 3) rows."""
    low = m[1] - m[0] <= _REVOLUTION_RTOL * m[1]
    high = m[2] - m[1] <= _REVOLUTION_RTOL * m[2]
    if low == high:
        return None
    axis = axes[2] if low else axes[0]
    frame = np.eye(3)[int(np.argmax(np.abs(axis)))]
    return frame if abs(float(axis @ frame)) > np.cos(np.radians(10.0)) else axis


def spin_transforms(mesh: Mesh, n: int) -> np.ndarray:
    """(2 (n - 1), 4, 4) float64 ``obj_from_flipped``: the turns by k 360/n degrees (k = 1 .. n-1) about the mesh's
    :func:`revolution_axis` through its bounding-box centre, then each composed with the half turn about the
    principal axis most nearly perpendicular to it; (0, 4, 4) when the mesh has no such axis."""
    from .bop.symmetry import rotations_about_axis

    moments, axes = _principal_moments(mesh)
    axis = _revolution_axis(moments, axes)
    if axis is None:
        return np.zeros((0, 4, 4))
    c = 0.5 * (np.asarray(mesh.bbox_min, np.float64) + np.asarray(mesh.bbox_max, np.float64))
    across = min(axes, key=lambda a: abs(float(a @ axis)))
    across = across - (across @ axis) * axis
    spins = np.tile(np.eye(4), (n - 1, 1, 1))
    spins[:, :3, :3] = rotations_about_axis(2.0 * np.pi * np.arange(1, n) / n, axis)
    spins[:, :3, 3] = c - spins[:, :3, :3] @ c
    return np.concatenate([spins, _half_turn(across / np.linalg.norm(across), c)[None] @ spins])


def _flip_axes(mesh: Mesh) -> np.ndarray:
    """(n, 3) unit axes, 3 <= n <= 6: the principal axes, then those object-frame axes not already among them.

    The object frame's axes are kept as well because two nearly equal principal moments (a box with a square
    section, a can) leave the principal axes in that plane arbitrary, while meshes are usually modelled
    aligned with their symmetry axes.
    """
    axes = list(_principal_axes(mesh))
    for e in np.eye(3):
        if max(abs(float(a @ e)) for a in axes) < np.cos(np.radians(10.0)):
            axes.append(e)
    return np.stack(axes)


def flip_transforms(mesh: Mesh) -> np.ndarray:
    """The 180-degree rotations about the mesh's principal axes (and object-frame axes not among them) through
    its bounding-box centre.

    Returns
    -------
    (n, 4, 4) float64, 3 <= n <= 6: ``obj_from_flipped`` for each axis (a point x goes to R (x - c) + c, c the
    box centre, mm).
    """
    if not isinstance(mesh, Mesh):
        raise InputTypeError(f"mesh: expected a refpose_cv Mesh, got {type(mesh).__name__}")
    c = 0.5 * (np.asarray(mesh.bbox_min, np.float64) + np.asarray(mesh.bbox_max, np.float64))
    return np.stack([_half_turn(axis, c) for axis in _flip_axes(mesh)])


# -- appearance measures ------------------------------------------------------------------------------------


def _log_chroma(bgr: np.ndarray, sigma: float) -> tuple:
    """(log(R/G), log(B/G)) (H, W, 2) float32 of a blurred uint8 BGR image, and its brightness (H, W) in [0, 1]."""
    x = cv2.GaussianBlur(bgr.astype(np.float32), (0, 0), sigma) + 4.0
    lc = np.stack([np.log(x[..., 2] / x[..., 1]), np.log(x[..., 0] / x[..., 1])], axis=-1)
    # x.mean(axis=-1) bit for bit (NumPy sums the three channels in order, float32, then divides by 3), ~10x faster.
    return lc, ((x[..., 0] + x[..., 1]) + x[..., 2]) / np.float32(3.0) / 255.0


#: Spread of log-chromaticity (natural-log units) below which a colour layout counts as flat: a one-colour
#: object's chroma is noise, and dividing by its own spread would turn that noise into a correlation.
CHROMA_FLOOR = 0.05


def _floored_correlation(a: np.ndarray, b: np.ndarray, floor: float) -> float:
    """Correlation of (n, c) samples whose spreads are floored at ``floor`` (flat inputs give about 0)."""
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    n = len(a)
    sa = max(float(np.sqrt((a * a).sum() / n)), floor)
    sb = max(float(np.sqrt((b * b).sum() / n)), floor)
    return float((a * b).sum() / n / (sa * sb))


_CHROMA_SIGMAS = (2.0, 5.0)  # blur scales, pixels; the coarser tolerates the misalignment of a pose a few degrees off


def _chroma(q_bgr, r_bgr, region, query_chroma: Optional[list] = None) -> float:
    # Colour ratios cancel per-channel gains (white balance) and shading, which multiplies all channels alike.
    scores = []
    if query_chroma is None:
        query_chroma = [_log_chroma(q_bgr, sigma) for sigma in _CHROMA_SIGMAS]
    for sigma, (lq, bq) in zip(_CHROMA_SIGMAS, query_chroma):
        lr, br = _log_chroma(r_bgr, sigma)
        # Dark or blown-out pixels have no reliable colour.
        ok = region & (bq > 0.06) & (bq < 0.97) & (br > 0.06) & (br < 0.97)
        if ok.sum() < 50:
            return 0.0
        # lq[ok], lr[ok] (the same values in the same order), gathered ~9x faster than by a 2-D boolean index.
        flat = ok.ravel()
        scores.append(_floored_correlation(np.compress(flat, lq.reshape(-1, 2), axis=0),
                                           np.compress(flat, lr.reshape(-1, 2), axis=0), CHROMA_FLOOR))
    return float(np.mean(scores))


def _local_ncc_map(a: np.ndarray, b: np.ndarray, sigma: float) -> tuple:
    """Windowed NCC (H, W) of two float32 images (Gaussian window ``sigma``) and its weight sqrt(var_a var_b)."""
    ma, mb = cv2.GaussianBlur(a, (0, 0), sigma), cv2.GaussianBlur(b, (0, 0), sigma)
    va = np.maximum(cv2.GaussianBlur(a * a, (0, 0), sigma) - ma * ma, 0.0)
    vb = np.maximum(cv2.GaussianBlur(b * b, (0, 0), sigma) - mb * mb, 0.0)
    cov = cv2.GaussianBlur(a * b, (0, 0), sigma) - ma * mb
    den = np.sqrt(va * vb)
    return cov / (den + 1e-6), den


def _lncc(q_gray, r_gray, region) -> float:
    # Local windows absorb lighting that varies across the object; several scales tolerate misalignment.
    scores = []
    for level in range(3):
        f = 0.5 ** level
        a = cv2.resize(q_gray, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if level else q_gray
        b = cv2.resize(r_gray, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if level else r_gray
        m = cv2.resize(region.astype(np.uint8), (a.shape[1], a.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
        if m.sum() < 20:
            break
        ncc, w = _local_ncc_map(a, b, 3.0)
        w = w[m]
        scores.append(float((ncc[m] * w).sum() / max(w.sum(), 1e-9)))
    return float(np.mean(scores)) if scores else 0.0


def _census(gray: np.ndarray) -> np.ndarray:
    """(H, W, 24) bool: is each neighbour of the 5x5 window brighter than the centre (blurred image)."""
    g = cv2.GaussianBlur(gray, (0, 0), 1.0)
    p = np.pad(g, 2, mode="edge")
    H, W = g.shape
    bits = [p[2 + dy:2 + dy + H, 2 + dx:2 + dx + W] > g for dy in range(-2, 3) for dx in range(-2, 3) if dy or dx]
    return np.stack(bits, axis=-1)


def _census_score(q_gray, r_gray, region) -> float:
    # Only the order of intensities counts: any monotonic change of brightness or contrast leaves it unchanged.
    agree = (_census(q_gray) == _census(r_gray)).mean(axis=-1)
    return float(2.0 * agree[region].mean() - 1.0)


def _mutual_information(q_gray, r_gray, region, bins: int = 16) -> float:
    a = np.clip((q_gray[region] * bins).astype(np.int64), 0, bins - 1)
    b = np.clip((r_gray[region] * bins).astype(np.int64), 0, bins - 1)
    joint = np.bincount(a * bins + b, minlength=bins * bins).reshape(bins, bins).astype(np.float64)
    joint /= joint.sum()
    pa, pb = joint.sum(1, keepdims=True), joint.sum(0, keepdims=True)
    nz = joint > 0
    mi = float((joint[nz] * np.log(joint[nz] / (pa @ pb)[nz])).sum())
    h = -float((pb[pb > 0] * np.log(pb[pb > 0])).sum())
    return mi / h if h > 1e-9 else 0.0  # normalised by the render's entropy


def appearance_measure(query_bgr: np.ndarray, render_bgr: np.ndarray, region: np.ndarray,
                       measure: Measure = "chroma", *, min_pixels: int = 50) -> float:
    """How well a render's appearance matches the query inside ``region``; higher is better (about [-1, 1]).

    Parameters
    ----------
    query_bgr, render_bgr : (S, S, 3) uint8 BGR on the same pixel grid.
    region : (S, S) bool, the pixels compared (the render's inner silhouette, with a query mask).
    measure : one of :data:`MEASURES`.
    min_pixels : with fewer pixels in ``region`` the measure is 0 (nothing to compare).
    """
    if measure not in MEASURES:
        raise InputError(f"measure: expected one of {MEASURES}, got {measure!r}")
    for name, img in (("query_bgr", query_bgr), ("render_bgr", render_bgr)):
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise InputError(f"{name}: expected an (S, S, 3) uint8 BGR image, got "
                             f"{getattr(img, 'dtype', type(img).__name__)} {getattr(img, 'shape', '')}")
    region = np.asarray(region)
    if query_bgr.shape != render_bgr.shape or region.shape != query_bgr.shape[:2] or region.dtype != bool:
        raise InputError(f"region: expected a bool mask of shape {query_bgr.shape[:2]} with images of equal shape, "
                         f"got {region.dtype} {region.shape} and images {query_bgr.shape}, {render_bgr.shape}")
    if int(region.sum()) < min_pixels:
        return 0.0
    if measure == "chroma":
        return _chroma(query_bgr, render_bgr, region)
    q, r = to_gray(query_bgr), to_gray(render_bgr)
    if measure == "lncc":
        return _lncc(q, r, region)
    if measure == "census":
        return _census_score(q, r, region)
    if measure == "mi":
        return _mutual_information(q, r, region)
    return gradient_ncc(q, r, region, min_pixels=min_pixels)


# -- poses and their flips on one crop ------------------------------------------------------------------------


@dataclass(frozen=True)
class _Rendered:
    """Renders of several poses on one crop: query (S, S, 3) uint8, renders [RenderOutput], query mask or None."""

    query: np.ndarray
    renders: list
    mask: Optional[np.ndarray]


def render_on_crop(image_bgr, K, mask, mesh, renderer, poses, bbox_xywh, size: int) -> _Rendered:
    """The query crop (size, size, 3) around ``bbox_xywh`` (enlarged 1.1), the renders of ``poses`` on it
    (RenderOutput each) and the cropped mask ((size, size) bool or None)."""
    crop = make_crop(bbox_xywh, K, size=size, enlarge=1.1)
    renders = renderer.render_many(mesh, list(poses), crop.K, (size, size), light=TEMPLATE_LIGHT)
    q_mask = None if mask is None else crop_image(mask, crop, interpolation=cv2.INTER_NEAREST)
    return _Rendered(crop_image(image_bgr, crop), renders, q_mask)


def compared_region(render_mask: np.ndarray, q_mask: Optional[np.ndarray]) -> np.ndarray:
    """The pixels (S, S) bool a render is compared on: its silhouette ``render_mask`` (S, S) bool eroded 1 px,
    inside the query mask ``q_mask`` (S, S) bool when there is one."""
    region = cv2.erode(render_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return region if q_mask is None else region & q_mask


def rate_poses(image_bgr: np.ndarray, K: np.ndarray, mask: Optional[np.ndarray], mesh: Mesh, renderer: Renderer,
               poses: Sequence[np.ndarray], bbox_xywh, params: FlipParams = FlipParams(), *,
               min_iou: float = 0.0) -> tuple:
    """Appearance of each pose against the query, all rendered on one crop around ``bbox_xywh``.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 query image; K : (3, 3) its camera; mask : (H, W) bool object mask or None.
    poses : n (4, 4) ``cam_from_obj``, mm; ``bbox_xywh`` : the crop's region [x, y, w, h], pixels.
    min_iou : poses whose silhouette's IoU with the first pose's is below this are not rated (score NaN).

    Returns
    -------
    (scores (n,) float64, iou (n,) float64 of each silhouette with the first pose's, pixels (n,) int compared)
    """
    r = render_on_crop(image_bgr, K, mask, mesh, renderer, poses, bbox_xywh, params.size)
    first = r.renders[0].mask
    ious = np.array([(first & o.mask).sum() / max((first | o.mask).sum(), 1) for o in r.renders], np.float64)
    regions = [compared_region(o.mask, r.mask) for o in r.renders]
    pixels = np.array([int(g.sum()) for g in regions])
    # The query's colour ratios are the same for every pose: computed once.
    q_chroma = [_log_chroma(r.query, sigma) for sigma in _CHROMA_SIGMAS] if params.measure == "chroma" else None
    scores = np.full(len(poses), np.nan)
    for i, (out, region) in enumerate(zip(r.renders, regions)):
        if ious[i] < min_iou:
            continue
        if q_chroma is not None and pixels[i] >= params.min_pixels:
            scores[i] = _chroma(r.query, out.rgb, region, q_chroma)
        else:
            scores[i] = appearance_measure(r.query, out.rgb, region, params.measure, min_pixels=params.min_pixels)
    return scores, ious, pixels


def _half_turn(axis: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(4, 4) rotation by 180 degrees about the unit ``axis`` through ``centre`` (object frame, mm)."""
    R = 2.0 * np.outer(axis, axis) - np.eye(3)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, centre - R @ centre
    return out


def flip_candidates(cam_from_obj: np.ndarray, mesh: Mesh, spin: int = 0) -> np.ndarray:
    """(2 (1 + n) + m, 4, 4): the pose, its n flips (:func:`flip_transforms`), then the same turned 180 degrees
    about the camera ray through the object's centre (``cam_from_obj @ obj_from_flipped``, mm); with ``spin`` >= 2,
    then the pose moved by the m :func:`spin_transforms` (none unless the mesh is nearly a body of revolution).

    The turn about the viewing ray keeps the outline of any shape whose projection is point-symmetric (a box's
    always is, nearly, at the distances of a photograph); composed with the object's own flips it gives the
    other outline-keeping candidates.
    """
    pose = validate_pose(cam_from_obj)
    own = np.concatenate([np.eye(4)[None], flip_transforms(mesh)])
    c = 0.5 * (np.asarray(mesh.bbox_min, np.float64) + np.asarray(mesh.bbox_max, np.float64))
    ray_cam = pose[:3, :3] @ c + pose[:3, 3]
    ray = _half_turn(pose[:3, :3].T @ (ray_cam / max(np.linalg.norm(ray_cam), 1e-9)), c)
    family = pose[None] @ np.concatenate([own, ray[None] @ own])
    return np.concatenate([family, pose[None] @ spin_transforms(mesh, spin)]) if spin else family


def _rated_family(query: ImageQuery, mesh: Mesh, renderer: Renderer, cam_from_obj: np.ndarray,
                  params: FlipParams) -> tuple:
    """The flip family of ``cam_from_obj`` (4, 4) mm rendered and rated on one crop around it (:func:`rate_poses`,
    IoU >= ``params.min_iou``): (family (m, 4, 4) ``cam_from_obj`` mm, index (m,) int of each member in
    ``flip_candidates(cam_from_obj, mesh, params.spin)``, appearance scores (m,) float64, pixels (m,) int,
    unrated (m,) bool: off the outline, too few pixels or a spin member past ``params.spin_top``). With
    ``params.spin_size`` (and ``spin_top``) only the ``spin_top`` spin members rated best on a crop of that side
    are in the family."""
    from .refine import projected_bbox

    base = flip_candidates(cam_from_obj, mesh)  # the pose and its outline-keeping flips; the spin members follow
    spins = base[:1] @ spin_transforms(mesh, params.spin) if params.spin else np.zeros((0, 4, 4))
    index = np.arange(len(base) + len(spins))
    box = projected_bbox(mesh, base[0], query.K)
    spread = None  # with spin_noise: the spread of the spin members' appearance, from the draws they were picked from
    if len(spins) and params.spin_top and params.spin_size:
        low = replace(params, size=params.spin_size,
                      min_pixels=int(np.ceil(params.min_pixels * (params.spin_size / params.size) ** 2)))
        app, ious, pixels = rate_poses(query.image, query.K, query.mask, mesh, renderer,
                                       np.concatenate([base[:1], spins]), box, low, min_iou=params.min_iou)
        ok = np.flatnonzero((ious[1:] >= params.min_iou) & (pixels[1:] >= low.min_pixels))
        top = ok[np.argsort(-np.nan_to_num(app[1:][ok], nan=-np.inf), kind="stable")[:params.spin_top]]
        spins, index = spins[top], np.concatenate([index[:len(base)], len(base) + top])
        spread = _spread(app[1:][ok])
    family = np.concatenate([base, spins])
    scores, ious, pixels = rate_poses(query.image, query.K, query.mask, mesh, renderer, family, box, params,
                                      min_iou=params.min_iou)
    unrated = (ious < params.min_iou) | (pixels < params.min_pixels)
    if params.spin_noise and len(spins):
        spread = _spread(scores[len(base):][~unrated[len(base):]]) if spread is None else spread
        scores = np.concatenate([scores[:len(base)], scores[len(base):] - spread])
    return family, index, scores, pixels, _spin_pruned(unrated, scores, len(base), params)


def _spread(values: np.ndarray) -> float:
    """Standard deviation of the finite ``values`` (n,) float64 (appearance ratings); 0 with fewer than two."""
    values = values[np.isfinite(values)]
    return float(values.std()) if len(values) >= 2 else 0.0


def _spin_pruned(unrated: np.ndarray, scores: np.ndarray, n_base: int, params: FlipParams) -> np.ndarray:
    """``unrated`` (n,) bool of a flip family, with ``params.spin_top`` also every spin member (those after its
    ``n_base`` first members, the :func:`flip_transforms` family) but the ``spin_top`` rated best by appearance
    ``scores`` (n,) float64 among those still rated."""
    if not (params.spin and params.spin_top):
        return unrated
    spin = np.arange(n_base, len(unrated))
    spin = spin[~unrated[spin]]
    out = unrated.copy()
    out[spin[np.argsort(-np.nan_to_num(scores[spin], nan=-np.inf), kind="stable")[params.spin_top:]]] = True
    return out


def rate_aligned(query: ImageQuery, mesh: Mesh, renderer: Renderer, poses: np.ndarray, agreements,
                 params: FlipParams = FlipParams(), *, extra=None) -> tuple:
    """Rate poses that were each refined on their own (a pose and its refined flips), on one crop around the first.

    Each is rated ``its own agreement + params.weight * appearance`` (no appearance counts 0) ``+ extra(poses)``.

    Parameters
    ----------
    poses : (n, 4, 4) ``cam_from_obj``, mm; agreements : (n,) their render-and-compare scores.
    extra : optional callable, (n, 4, 4) poses -> (n,) float scores added to every rating (e.g. a verifier's).

    Returns
    -------
    (rated (n,) float64, pixels (n,) int: each render's pixel count on the crop, as :func:`rate_poses`)
    """
    from .refine import projected_bbox

    app, _, pixels = rate_poses(query.image, query.K, query.mask, mesh, renderer, poses,
                                projected_bbox(mesh, poses[0], query.K), params)
    rated = np.asarray(agreements, np.float64) + params.weight * np.nan_to_num(app)
    if extra is not None:
        rated = rated + np.asarray(extra(poses), np.float64)
    return rated, pixels


def choose_flip(query: ImageQuery, mesh: Mesh, renderer: Renderer, poses: Sequence[np.ndarray],
                agreements: Sequence[float], params: FlipParams = FlipParams(), *, extra=None) -> tuple:
    """Among refined hypotheses and their silhouette-keeping flips, the one whose appearance best explains the query.

    Each of the ``params.hypotheses`` best hypotheses (by agreement) and its flips that keep its outline
    (IoU >= ``params.min_iou``) are rated ``agreement of the hypothesis + params.weight * appearance``: a flip
    inherits its hypothesis' outline agreement, and appearance tells them apart. The best hypothesis is replaced
    only by a candidate rated more than ``params.margin`` above it.

    Parameters
    ----------
    query : the full image (H, W, 3) uint8, its camera K (3, 3) and the object's (H, W) bool mask or None.
    poses : n >= 1 (4, 4) ``cam_from_obj`` hypotheses, mm; agreements : their n render-and-compare scores.
    extra : optional callable, (m, 4, 4) poses -> (m,) float scores added to every candidate's rating (the
        hypothesis itself included), e.g. a verifier's weighted logit (:mod:`refpose_cv.verifier`). It is called
        once per family that has a candidate to rate, on the hypothesis first and then its candidates that keep
        the outline and have enough pixels (the others are not rated, whatever it would add).

    Returns
    -------
    (pose (4, 4) float64 mm, index of its hypothesis, flip: 0 for the hypothesis itself, i >= 1 its candidate
    ``flip_candidates(pose, mesh, params.spin)[i]``)
    """
    agreements = np.asarray(agreements, np.float64)
    if len(poses) == 0 or agreements.shape != (len(poses),) or not np.all(np.isfinite(agreements)):
        raise InputError(f"agreements: expected {len(poses)} finite scores, one per pose (at least one), "
                         f"got shape {agreements.shape}")
    order = np.argsort(-agreements, kind="stable")[: params.hypotheses]
    best = (-np.inf, int(order[0]), 0, np.asarray(poses[order[0]], np.float64))
    base = None
    for h in order:
        family, index, scores, pixels, unrated = _rated_family(query, mesh, renderer, poses[h], params)
        rated = agreements[h] + params.weight * scores
        keep = np.flatnonzero(~unrated)
        if extra is not None and len(keep):
            # Only what can win is scored: the hypothesis (first) and its rated candidates.
            sub = np.concatenate([[0], keep[keep != 0]])
            rated[sub] = rated[sub] + np.asarray(extra(family[sub]), np.float64)
        rated[unrated] = -np.inf
        if base is None:  # the best hypothesis as it stands: what a candidate must beat
            base = rated[0] if pixels[0] >= params.min_pixels else np.inf
        i = int(np.argmax(rated))
        if rated[i] > best[0]:
            best = (rated[i], int(h), int(index[i]), family[i])
    if not best[0] > base + params.margin:
        return np.asarray(poses[order[0]], np.float64), int(order[0]), 0
    return best[3], best[1], best[2]


def best_flip(query: ImageQuery, mesh: Mesh, renderer: Renderer, cam_from_obj: np.ndarray,
              params: FlipParams = FlipParams(), *, extra=None) -> Optional[np.ndarray]:
    """The flip of ``cam_from_obj`` (4, 4) mm that keeps its outline (IoU >= ``params.min_iou``) and whose
    appearance (+ ``extra``, as in :func:`choose_flip`) explains the query best, whether or not it beats the pose
    itself; None when no flip keeps the outline with enough pixels. Returns (4, 4) float64 ``cam_from_obj``, mm."""
    top = top_flips(query, mesh, renderer, cam_from_obj, params, 1, extra=extra)
    return top[0] if top else None


def top_flips(query: ImageQuery, mesh: Mesh, renderer: Renderer, cam_from_obj: np.ndarray,
              params: FlipParams = FlipParams(), n: int = 2, *, extra=None) -> list:
    """The ``n`` flips of ``cam_from_obj`` (4, 4) mm that keep its outline (IoU >= ``params.min_iou``, enough
    pixels) rated best by appearance (+ ``extra``, as in :func:`choose_flip`), best first, whether or not they
    beat the pose itself. Returns a list of at most ``n`` (4, 4) float64 ``cam_from_obj``, mm (empty when no flip
    keeps the outline)."""
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise InputError(f"n: expected an int >= 1, got {n!r}")
    family, _, scores, _, unrated = _rated_family(query, mesh, renderer, cam_from_obj, params)
    keep = np.flatnonzero(~unrated)
    keep = keep[keep != 0]
    if not len(keep):
        return []
    rated = params.weight * np.nan_to_num(scores[keep])  # the outline agreement is the pose's for all of them
    if extra is not None:
        rated = rated + np.asarray(extra(family[np.concatenate([[0], keep])]), np.float64)[1:]
    order = np.argsort(-rated, kind="stable")[:n]
    return [family[keep[i]] for i in order]
