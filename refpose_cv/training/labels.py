"""Labels of (query, template) pairs: is the DIS flow between them accurate?

The paper labels a pair positive when its own flow network's output is accurate. Here the flow
is the one the pipeline actually uses (:class:`~refpose_cv.flow.FlowEstimator`, DIS, on
``local_normalize(to_gray(.))`` images, query crop rotated by the candidate's in-plane angle,
query -> template), and "accurate" is measured against the ground-truth flow obtained from the
rendered geometry: each visible query pixel p carries its object point G_q(p) (mm); projected
with the template's pose and camera it lands at p' and is visible there when the template's depth
at p' agrees; the ground-truth flow is p' - p.

Label (one definition, used for training and documented in the model card):

    accurate  <=>  covisible >= MIN_COVISIBLE  and  median_p |f_DIS(p) - f_GT(p)| < EPE_PX

over the covisible pixels (visible in the query *and* in the template), with
``EPE_PX = 8`` crop pixels at 256 x 256 (3 % of the crop side) and ``MIN_COVISIBLE = 0.5`` of the
query's visible pixels. The flow is the forward DIS flow (the one that carries G); the
forward-backward check only thins it out and is not part of the label.

Why 8 px: on rendered queries (occlusion, clutter, detector jitter), candidates within 15 degrees of
the true rotation have a median DIS error of 2-18 px (quartiles), those more than 40 degrees away
almost never under 10 px. A 3 px threshold labels under 2 % of the pairs positive (8 % of the
near ones), too few to learn from; 8 px labels about a quarter of the near pairs and 0.5 % of the
far ones, and is still well inside what the medoid vote + PnP/RANSAC of the coarse stage absorbs.
The overlap term rejects templates that see another side of the object, whose few covisible
pixels may happen to flow well.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..flow import FlowEstimator
from ..photometric import local_normalize, to_gray
from ..selection.base import rotate_about_center

__all__ = ["EPE_PX", "MIN_COVISIBLE", "FlowLabel", "gt_flow", "label_pair", "rotated_query_geometry"]

#: Median end-point error (crop pixels at 256 x 256) below which a pair's flow counts as accurate.
EPE_PX = 8.0
#: Fraction of the query's visible pixels that must also be visible in the template.
MIN_COVISIBLE = 0.5


@dataclass(frozen=True)
class FlowLabel:
    """The label of one pair and the numbers it came from.

    accurate : bool, the training label.
    epe_median : float, median end-point error over covisible pixels (crop pixels; inf when none).
    covisible : float, covisible pixels / visible query pixels.
    """

    accurate: bool
    epe_median: float
    covisible: float


def rotated_query_geometry(geometry: np.ndarray, visible: np.ndarray, angle: float) -> tuple:
    """The query's G (S, S, 3) float32 mm and visible mask (S, S) bool rotated like the query crop."""
    g = rotate_about_center(geometry, angle, interpolation=cv2.INTER_NEAREST)
    v = rotate_about_center(visible, angle, interpolation=cv2.INTER_NEAREST)
    return g, v


def gt_flow(q_geometry: np.ndarray, q_visible: np.ndarray, tpl_cam_from_obj: np.ndarray, tpl_K: np.ndarray,
            tpl_depth: np.ndarray, tpl_mask: np.ndarray, *, depth_tol_mm: float) -> tuple:
    """Ground-truth flow query -> template from the query's geometry map.

    Parameters
    ----------
    q_geometry : (S, S, 3) float32, object coordinates (mm) of the query pixels.
    q_visible : (S, S) bool, query pixels where the object is visible.
    tpl_cam_from_obj : (4, 4) template pose (mm); tpl_K : (3, 3) template crop camera.
    tpl_depth : (S, S) float32 mm and tpl_mask (S, S) bool of the template render.
    depth_tol_mm : a projected point is visible in the template when its depth is within this of
        the template's depth at the (nearest) pixel it lands on.

    Returns
    -------
    (flow (S, S, 2) float32, covisible (S, S) bool).
    """
    H, W = q_visible.shape
    ys, xs = np.nonzero(q_visible)  # only visible query pixels can be covisible
    R, t = tpl_cam_from_obj[:3, :3], tpl_cam_from_obj[:3, 3]
    X = q_geometry[ys, xs].astype(np.float64) @ R.T + t
    z = np.maximum(X[:, 2], 1e-6)
    uvw = X @ np.asarray(tpl_K, np.float64).T
    u, v = uvw[:, 0] / z, uvw[:, 1] / z
    ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    inside = (ui >= 0) & (ui < tpl_depth.shape[1]) & (vi >= 0) & (vi < tpl_depth.shape[0])
    ui, vi = np.clip(ui, 0, tpl_depth.shape[1] - 1), np.clip(vi, 0, tpl_depth.shape[0] - 1)
    seen = inside & tpl_mask[vi, ui] & (np.abs(tpl_depth[vi, ui] - X[:, 2]) < depth_tol_mm)
    flow = np.zeros((H, W, 2), np.float32)
    covisible = np.zeros((H, W), bool)
    ys, xs = ys[seen], xs[seen]
    flow[ys, xs, 0] = u[seen] - xs
    flow[ys, xs, 1] = v[seen] - ys
    covisible[ys, xs] = True
    return flow, covisible


def label_pair(q_norm_rot: np.ndarray, t_norm: np.ndarray, flow_gt: np.ndarray, covisible: np.ndarray,
               q_visible_rot: np.ndarray, flow: FlowEstimator, *, epe_px: float = EPE_PX,
               min_covisible: float = MIN_COVISIBLE) -> FlowLabel:
    """Label one pair: DIS flow ``q_norm_rot -> t_norm`` against ``flow_gt`` on the covisible pixels.

    Parameters
    ----------
    q_norm_rot : (S, S) uint8, ``local_normalize(to_gray(query crop))`` rotated by the candidate angle.
    t_norm : (S, S) uint8, the same for the template.
    flow_gt, covisible : from :func:`gt_flow` (on the rotated query).
    q_visible_rot : (S, S) bool, the query's visible mask, rotated.
    flow : the pipeline's flow estimator (same preset as the estimator).
    """
    n_vis = int(q_visible_rot.sum())
    n_co = int(covisible.sum())
    frac = n_co / max(n_vis, 1)
    if n_co < 20:
        return FlowLabel(False, float("inf"), frac)
    # The forward flow is the one that carries G; the forward-backward check only thins it out.
    f = flow.flow(q_norm_rot, t_norm)
    epe = np.linalg.norm(f[covisible] - flow_gt[covisible], axis=1)
    med = float(np.median(epe))
    return FlowLabel(bool(frac >= min_covisible and med < epe_px), med, frac)


def normalized_gray(rgb: np.ndarray) -> np.ndarray:
    """What DIS sees: ``local_normalize(to_gray(rgb))``, (S, S) uint8."""
    return local_normalize(to_gray(rgb))
