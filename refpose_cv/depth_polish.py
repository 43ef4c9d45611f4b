"""Depth polish of a box-only estimate from the image's own edges (issue 9, eleventh session, branch depth11).

With a box and no mask, most of a refined pose's translation error lies along the viewing ray, and on real
photographs it is biased too far: the estimated mask's boundary lies inside the object and the silhouette term
of refinement pulls the render onto it (benchmarks/RESULTS.md, "Depth of box-only estimates"). This step does
not trust that mask. It renders the object once at the final pose, takes the outline of the render and (with
``edges="all"``) the render's own interior edges, and asks which depth along the ray through the object's
centre puts them on edges of the query image.

A change of depth by a factor λ moves ``t`` to ``t + (λ - 1) p`` (``p`` the object's centre in the camera frame);
each outline point X (camera frame, from the render's object coordinates) moves to ``X + (λ - 1) p`` and is
projected again: the outline scales by about 1 / λ about ``p``'s projection without a second render. Each λ of a
grid over ``[1 - max_change, 1 + max_change]`` is scored by an oriented truncated chamfer cost: per outline point
the distance to the nearest Canny edge of the query crop whose gradient lies within ~34° of the point's normal,
capped at ``truncate_px`` (an occluder's or clutter's missing or wrong edges cost at most the cap), averaged
over the outline and divided by the cap. The best λ is used only when its cost lies at least ``margin`` below
λ = 1's and it is an interior minimum of the grid (otherwise the pose is returned unchanged), and then only in
part: the depth moves by ``weight`` (λ - 1), the mean of the refined depth and the edges' when ``weight`` is 0.5.

Poses are ``cam_from_obj`` (4, 4) float64 mm; ``K`` (3, 3); images uint8 BGR; crop pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from .contour import query_edges, silhouette_points
from .errors import InputError
from .mesh import Mesh
from .refine_views import query_image, reference_crops
from .render import Renderer
from .templates import TEMPLATE_LIGHT

__all__ = ["DepthPolishParams", "DepthPolish", "oriented_distances", "depth_costs", "polish_depth"]

ORIENTATION_BINS = 8  # gradient orientations mod 180°, 22.5° each; a point reads its own bin and both neighbours
GRID_STEP = 0.0025  # λ grid spacing (0.25 % of the distance)
OUTLINE_STEP = 2  # every 2nd outline pixel
OUTLINE_OFFSET_PX = 0.25  # outline pixels lie inside the silhouette; its edge is half a pixel out
CROP_ENLARGE = 1.3  # the crop's side over the projection's larger side
INTERIOR_MARGIN_PX = 3  # interior edges this far inside the outline (nearer ones are the outline's own)


@dataclass(frozen=True)
class DepthPolishParams:
    """Parameters of :func:`polish_depth` (from :meth:`refpose_cv.config.EstimatorConfig.depth_polish_params`).

    max_change : largest relative depth change |λ - 1| searched, in (0, 0.5).
    margin : how far below λ = 1's the best cost must lie (costs in [0, 1], the mean capped distance over the
        cap) for the change to be applied, >= 0.
    truncate_px : cap of a point's edge distance, crop pixels, > 0.
    size : side of the crop the outline and the edges are measured in, pixels, >= 32.
    weight : share of the best λ's change that is applied, in (0, 1]: the refined depth and the edges' measure
        each err by about 1 % of the distance on the synthetic sets (the final poses of h7-b, rotation right), so
        their mean (0.5) is the better estimate, as a Gaussian prior on λ about 1 of equal variance would give.
    edges : which edges of the render are matched: "outline" (its silhouette) or "all" (also its own interior
        Canny edges: texture, creases).
    """

    max_change: float = 0.05
    margin: float = 0.0
    truncate_px: float = 2.0
    weight: float = 0.5
    size: int = 256
    edges: Literal["outline", "all"] = "all"

    def __post_init__(self):
        if not 0.0 < self.max_change < 0.5:
            raise InputError(f"max_change: expected a share in (0, 0.5), got {self.max_change!r}")
        if not 0.0 < self.weight <= 1.0:
            raise InputError(f"weight: expected a share in (0, 1], got {self.weight!r}")
        if not self.margin >= 0.0:
            raise InputError(f"margin: expected a cost difference >= 0, got {self.margin!r}")
        if not self.truncate_px > 0.0:
            raise InputError(f"truncate_px: expected a positive number of pixels, got {self.truncate_px!r}")
        if self.edges not in ("outline", "all"):
            raise InputError(f"edges: expected 'outline' or 'all', got {self.edges!r}")
        if not self.size >= 32:
            raise InputError(f"size: expected a crop side >= 32 pixels, got {self.size!r}")


@dataclass(frozen=True)
class DepthPolish:
    """What :func:`polish_depth` did.

    cam_from_obj : (4, 4) float64 mm, the pose returned (the input's when not applied).
    scale : λ of the best cost (1.0 when nothing could be measured); applied : whether the pose was moved (by
        ``weight`` (scale - 1) of the distance).
    cost_before, cost_best : the costs of λ = 1 and of the best λ, in [0, 1]; points : outline points used.
    """

    cam_from_obj: np.ndarray
    scale: float
    applied: bool
    cost_before: float
    cost_best: float
    points: int

    def as_trace(self) -> dict:
        """The record for an estimate's trace (plain numbers)."""
        return {"scale": self.scale, "applied": self.applied, "cost_before": self.cost_before,
                "cost_best": self.cost_best, "points": self.points}


def oriented_distances(edges: np.ndarray, edge_dirs: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(B, S, S) float32 px: per orientation bin b, the distance to the nearest edge whose gradient orientation
    (mod 180°) lies in bin b or a neighbour. edges (S, S) bool, edge_dirs (S, S, 2) float32 unit gradients
    (:func:`refpose_cv.contour.query_edges`), valid (S, S) bool: where the crop holds image (edges elsewhere are
    the crop's, not the image's, and are dropped)."""
    angle = np.mod(np.arctan2(edge_dirs[..., 1], edge_dirs[..., 0]), np.pi)
    bins = np.minimum((angle / np.pi * ORIENTATION_BINS).astype(int), ORIENTATION_BINS - 1)
    edges = edges & valid
    out = np.empty((ORIENTATION_BINS,) + edges.shape, np.float32)
    for b in range(ORIENTATION_BINS):
        near = edges & ((bins - b + 1) % ORIENTATION_BINS <= 2)  # bins b - 1, b, b + 1
        free = np.where(near, 0, 255).astype(np.uint8)
        out[b] = cv2.distanceTransform(free, cv2.DIST_L2, 5) if near.any() else 1e3
    return out


def _normal_bins(normals: np.ndarray) -> np.ndarray:
    """(n,) int orientation bin of (n, 2) unit normals (mod 180°)."""
    angle = np.mod(np.arctan2(normals[:, 1], normals[:, 0]), np.pi)
    return np.minimum((angle / np.pi * ORIENTATION_BINS).astype(int), ORIENTATION_BINS - 1)


def depth_costs(points_cam: np.ndarray, centre_cam: np.ndarray, K_crop: np.ndarray, normals: np.ndarray,
                distances: np.ndarray, scales: np.ndarray, truncate_px: float) -> np.ndarray:
    """(L,) float64 in [0, 1]: the capped oriented edge distance of the outline, mean over its points / cap, at
    each depth scale λ of ``scales`` (L,).

    points_cam (n, 3) float64 mm outline points in the camera frame; centre_cam (3,) mm the object's centre;
    K_crop (3, 3) the crop's camera; normals (n, 2) the points' outward unit normals (each point is read
    ``OUTLINE_OFFSET_PX`` outside its pixel centre, on the silhouette's edge); distances (B, S, S) float32 of
    :func:`oriented_distances`.
    """
    s = distances.shape[-1]
    moved = points_cam[None] + (scales[:, None, None] - 1.0) * centre_cam[None, None]  # (L, n, 3)
    uvw = moved @ K_crop.T
    uv = uvw[..., :2] / uvw[..., 2:3] + OUTLINE_OFFSET_PX * normals[None]
    uv = np.clip(uv, 0.0, s - 1.001)
    i0 = np.floor(uv).astype(int)
    f = uv - i0  # bilinear weights: a point's cost changes with λ below a pixel's step
    b = np.broadcast_to(_normal_bins(normals)[None, :], i0.shape[:2])
    d = ((1 - f[..., 0]) * (1 - f[..., 1]) * distances[b, i0[..., 1], i0[..., 0]]
         + f[..., 0] * (1 - f[..., 1]) * distances[b, i0[..., 1], i0[..., 0] + 1]
         + (1 - f[..., 0]) * f[..., 1] * distances[b, i0[..., 1] + 1, i0[..., 0]]
         + f[..., 0] * f[..., 1] * distances[b, i0[..., 1] + 1, i0[..., 0] + 1])  # (L, n)
    return np.minimum(d, truncate_px).mean(axis=1) / truncate_px


def _render_edges(renderer: Renderer, mesh: Mesh, cam_from_obj: np.ndarray, K_crop: np.ndarray, size: int,
                  interior: bool) -> tuple:
    """(points (n, 2) int crop px, unit normals (n, 2) float64, object points (n, 3) float64 mm) of the render's
    outline and, with ``interior``, of its own Canny edges (texture, creases, shading) more than
    ``INTERIOR_MARGIN_PX`` inside it."""
    out = renderer.render(mesh, cam_from_obj, K_crop, (size, size), light=TEMPLATE_LIGHT, color=interior)
    pts, normals = silhouette_points(out.mask, step=OUTLINE_STEP)
    if interior:  # the interior edges' normals are their gradients; any sign, as the orientation bins are mod 180°
        edges, dirs = query_edges(cv2.cvtColor(out.rgb, cv2.COLOR_BGR2GRAY))
        side = 2 * INTERIOR_MARGIN_PX + 1
        inner = cv2.erode(out.mask.astype(np.uint8), np.ones((side, side), np.uint8)) > 0
        ys, xs = np.nonzero(edges & inner)
        ys, xs = ys[::OUTLINE_STEP], xs[::OUTLINE_STEP]
        pts = np.concatenate([pts, np.stack([xs, ys], 1)])
        normals = np.concatenate([normals, dirs[ys, xs]])
    return pts, normals.astype(np.float64), out.geometry[pts[:, 1], pts[:, 0]].astype(np.float64)


def polish_depth(image_bgr: np.ndarray, K: np.ndarray, cam_from_obj: np.ndarray, mesh: Mesh, renderer: Renderer,
                 params: DepthPolishParams = DepthPolishParams()) -> DepthPolish:
    """Move ``cam_from_obj`` along the ray through the object's centre to where its outline meets image edges.

    image_bgr (H, W, 3) uint8 the query image, K (3, 3) its camera, cam_from_obj (4, 4) float64 mm the refined
    pose; one render in a crop around the pose's projection. Returns a :class:`DepthPolish` (its pose a new
    array); the pose is unchanged when fewer than 16 edge points are seen or no interior λ ≠ 1 is ``margin`` better.
    """
    pose = np.array(cam_from_obj, dtype=np.float64)
    crop, crop2 = reference_crops(mesh, pose, K, size=params.size, enlarge=CROP_ENLARGE)
    pts, normals, obj = _render_edges(renderer, mesh, pose, crop.K, params.size, params.edges == "all")
    if len(pts) < 16:
        return DepthPolish(pose, 1.0, False, float("nan"), float("nan"), len(pts))
    gray = cv2.cvtColor(query_image(image_bgr, crop2), cv2.COLOR_BGR2GRAY)
    edges, dirs = query_edges(gray)
    ones = np.ones(image_bgr.shape[:2], np.uint8)  # one channel: the crop and the resize act per channel
    valid = cv2.erode(query_image(ones, crop2), np.ones((5, 5), np.uint8)) > 0
    distances = oriented_distances(edges, dirs, valid)
    keep = valid[pts[:, 1], pts[:, 0]]
    pts, normals, obj = pts[keep], normals[keep], obj[keep]
    if len(pts) < 16:
        return DepthPolish(pose, 1.0, False, float("nan"), float("nan"), len(pts))
    n_steps = int(round(params.max_change / GRID_STEP))
    scales = 1.0 + GRID_STEP * np.arange(-n_steps, n_steps + 1)
    points_cam = obj @ pose[:3, :3].T + pose[:3, 3]
    centre_cam = pose[:3, :3] @ mesh.center + pose[:3, 3]
    costs = depth_costs(points_cam, centre_cam, crop.K, normals, distances, scales, params.truncate_px)
    best = int(np.argmin(costs))
    before, low = float(costs[n_steps]), float(costs[best])
    applied = 0 < best < len(scales) - 1 and best != n_steps and before - low >= params.margin
    if applied:  # the refined depth and the edges' each weigh: λ = 1 + weight (λ_best - 1)
        pose[:3, 3] += params.weight * (scales[best] - 1.0) * centre_cam
    return DepthPolish(pose, float(scales[best]), bool(applied), before, low, len(pts))
