"""Classical render-and-compare refinement (the counterpart of the paper's learned refiner).

Each of the M iterations (paper: M = 5): crop the query around the object's projection at
the current pose, render the reference I_r, G_r there, compute DIS flow query -> reference,
carry G_r onto the query, and solve PnP from the current pose. The iterations stop early
once the update falls below the convergence thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import cv2
import numpy as np

from .contour import contour_correspondences, query_edges
from .crop import Crop, crop_image, make_crop
from .flow import FlowEstimator, warp_geometry
from .geometry import project_points, rotation_angle_deg
from .mesh import Mesh
from .photometric import local_normalize, to_gray
from .pnp import correspondences_from_map, solve_pnp
from .render import Renderer
from .scoring import render_compare_score
from .templates import TEMPLATE_LIGHT

__all__ = ["RefineState", "refine_classical", "projected_bbox"]


@dataclass
class RefineState:
    """Where a refinement stands.

    cam_from_obj : (4, 4) float64 mm, current estimate.
    iterations : updates applied so far.
    converged : the last update was below the thresholds.
    agreement : render-and-compare score in [0, 1] at ``cam_from_obj`` (:func:`~refpose_cv.scoring.render_compare_score`).
    history : list of (4, 4) poses after each update.
    """

    cam_from_obj: np.ndarray
    iterations: int = 0
    converged: bool = False
    agreement: float = 0.0
    history: list = field(default_factory=list)


def projected_bbox(mesh: Mesh, cam_from_obj: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Box [x, y, w, h] (float64 px) of the mesh's bounding-box corners projected at a pose."""
    lo, hi = mesh.bbox_min, mesh.bbox_max
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    uv = project_points(corners, cam_from_obj, K)
    a, b = uv.min(0), uv.max(0)
    return np.array([a[0], a[1], max(b[0] - a[0], 2.0), max(b[1] - a[1], 2.0)])


def _reference_crop(mesh, pose, K, size, enlarge) -> Crop:
    return make_crop(projected_bbox(mesh, pose, K), K, size=size, enlarge=enlarge)


def _textured(gray_u8: np.ndarray, mask: np.ndarray, *, keep: float = 0.5) -> np.ndarray:
    """Pixels of ``mask`` whose local structure (smallest structure-tensor eigenvalue) is in the top
    ``keep`` share: DIS interpolates flow across flat regions, and those pixels carry little information."""
    if not mask.any():
        return mask
    ev = cv2.cornerMinEigenVal(gray_u8, 5, 3)
    thr = np.quantile(ev[mask], 1.0 - keep)
    return mask & (ev >= thr)


def _reference_on_background(ref_rgb, ref_mask, query_rgb, background: str) -> np.ndarray:
    """The rendered reference over a background, so that its rim shows contrast like the query's.

    ``"query"``: the query crop itself (same clutter at the rim, but flow near the rim then prefers
    zero motion); ``"mean"``: the query's mean colour around the object (rim contrast without
    texture to lock onto); ``"black"``: the renderer's own background.
    """
    if background == "black":
        return ref_rgb
    if background == "mean":
        ring = cv2.dilate(ref_mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool) & ~ref_mask
        fill = query_rgb[ring].mean(axis=0) if ring.any() else query_rgb.reshape(-1, 3).mean(axis=0)
        bg = np.broadcast_to(fill.astype(np.uint8), query_rgb.shape)
    else:
        bg = query_rgb
    return np.where(ref_mask[..., None], ref_rgb, bg)


def refine_classical(
    image_bgr: np.ndarray,
    K: np.ndarray,
    mask: Optional[np.ndarray],
    state: RefineState,
    mesh: Mesh,
    renderer: Renderer,
    flow: FlowEstimator,
    *,
    iterations: int,
    size: int,
    enlarge: float,
    reproj_px: float,
    max_points: int,
    converge_deg: float,
    converge_rel: float,
    contour_weight: float = 0.5,
    background: str = "query",
    rng,
) -> RefineState:
    """Run up to ``iterations`` updates on ``state`` and measure the agreement at the end.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 full image; K : (3, 3) its camera.
    mask : (H, W) bool visible mask of the object or None.
    state : the starting point (updated copy returned).
    """
    pose = state.cam_from_obj.copy()
    history = list(state.history)
    done = state.iterations
    converged = False
    agreement = state.agreement
    stop = False
    for it in range(iterations + 1):
        crop = _reference_crop(mesh, pose, K, size, enlarge)
        q_rgb = crop_image(image_bgr, crop)
        q = local_normalize(to_gray(q_rgb))
        q_mask = None if mask is None else crop_image(mask, crop, interpolation=cv2.INTER_NEAREST)
        ref = renderer.render(mesh, pose, crop.K, (size, size), light=TEMPLATE_LIGHT)
        if it == iterations or converged or stop:
            # The last pass only measures how well the render at the final pose explains the query.
            agreement = render_compare_score(q, local_normalize(to_gray(ref.rgb)), ref.mask, q_mask)
            break
        r = local_normalize(to_gray(_reference_on_background(ref.rgb, ref.mask, q_rgb, background)))
        f, ok = flow.flow_checked(q, r)
        # Pixels on the rim and in flat regions carry unreliable flow: keep the inner, textured ones.
        inner = cv2.erode(ref.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        g, valid = warp_geometry(ref.geometry, inner & _textured(r, inner), f, ok)
        if q_mask is not None:
            valid &= q_mask
        img_pts, obj_pts = correspondences_from_map(g, valid, max_points=max_points, rng=rng)
        if contour_weight > 0:
            # Silhouette correspondences constrain textureless objects, where flow has little to follow.
            e, dirs = query_edges(q, q_mask)
            c_img, c_obj = contour_correspondences(ref.mask, ref.geometry, e, dirs)
            reps = int(np.ceil(contour_weight * max(len(img_pts), 1) / max(len(c_img), 1)))
            if len(c_img):
                img_pts = np.vstack([img_pts] + [c_img] * max(reps, 1))
                obj_pts = np.vstack([obj_pts] + [c_obj] * max(reps, 1))
        res = solve_pnp(img_pts, obj_pts, crop.K, reproj_px=reproj_px, initial=pose, rng=rng)
        if not res.success:
            stop = True
            continue
        new = res.cam_from_obj
        d_rot = rotation_angle_deg(pose[:3, :3], new[:3, :3])
        d_t = np.linalg.norm(new[:3, 3] - pose[:3, 3]) / max(abs(pose[2, 3]), 1.0)
        pose = new
        done += 1
        history.append(pose.copy())
        converged = d_rot < converge_deg and d_t < converge_rel
    return RefineState(pose, done, converged, agreement, history)
