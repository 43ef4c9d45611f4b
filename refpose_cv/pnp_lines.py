"""Pose refinement on point pairs plus point-to-line matches: a silhouette match counts along its normal only.

A silhouette match says where the object's outline lies along the contour's normal, nothing along the contour.
Refinement's PnP takes it as a point pair, its position along the contour held by the flow's tangential motion
there (``EstimatorConfig.silhouette_slide``); the silhouette weighing five times the flow, a bias of the flow (the
reference is shaded under another light than the query) then counts five times along the contour too, and
refinement started at the true pose drifts away from it (benchmarks/RESULTS.md, "Refinement drift from the true
pose", thirteenth session). :func:`refine_point_line_lm` minimises

    sum_i w_i |proj(R X_i + t) - x_i|^2 + sum_j v_j (n_j . (proj(R Y_j + t) - y_j))^2

(the flow's point pairs X_i -> x_i, the silhouette's Y_j -> y_j with unit image normals n_j), by Levenberg-Marquardt
from a starting pose (``EstimatorConfig.silhouette_normal``).
"""

from __future__ import annotations

import cv2
import numpy as np

from .pnp_weighted import _jacobian, _project

__all__ = ["refine_point_line_lm"]


def _residuals(R: np.ndarray, t: np.ndarray, points: tuple, lines: tuple, K: np.ndarray) -> tuple:
    """(residuals (2 n + m,) px: the point pairs' u then v errors, the lines' normal errors; pixels (n, 2) and
    (m, 2) of the two sets at (R, t))."""
    uv_p, _, _ = _project(R, t, points[0], K)
    uv_l, _, _ = _project(R, t, lines[0], K)
    along = np.sum((uv_l - lines[1]) * lines[2], axis=1)
    return np.concatenate([uv_p[:, 0] - points[1][:, 0], uv_p[:, 1] - points[1][:, 1], along]), uv_p, uv_l


def _stacked_jacobian(R: np.ndarray, t: np.ndarray, points: tuple, lines: tuple, K: np.ndarray, uv_p, uv_l):
    """(2 n + m, 6) Jacobian of :func:`_residuals` for the update R <- exp([omega]x) R, t <- t + dt."""
    p_p = points[0] @ R.T + t
    p_l = lines[0] @ R.T + t
    ju, jv = _jacobian(p_p, t, uv_p, K)
    lu, lv = _jacobian(p_l, t, uv_l, K)
    return np.concatenate([ju, jv, lines[2][:, :1] * lu + lines[2][:, 1:] * lv])


def refine_point_line_lm(points: tuple, lines: tuple, K: np.ndarray, R: np.ndarray, t: np.ndarray, *,
                         max_iterations: int = 20, eps: float = 1e-7) -> tuple:
    """Levenberg-Marquardt on the weighted point-pair and point-to-line errors (module docstring), from (R, t).

    Parameters
    ----------
    points : (object points (n, 3) float64 mm, image points (n, 2) float64 px, weights (n,) float64 > 0).
    lines : (object points (m, 3) float64 mm, image points (m, 2) float64 px on the lines, unit image normals
        (m, 2) float64, weights (m,) float64 > 0); n + m >= 3 with the weights' sum > 0.
    K : (3, 3) camera (no skew in the second row).
    R, t : (3, 3), (3,) float64 starting ``cam_from_obj`` rotation and translation (mm).
    max_iterations : LM steps at most (as :func:`~refpose_cv.pnp_weighted.refine_weighted_lm`).
    eps : stop when the step's norm (rad, mm) falls below this.

    Returns
    -------
    (R (3, 3) float64, t (3,) float64): the minimum found; the start where no step lowers the cost.
    """
    R, t = np.array(R, dtype=np.float64), np.array(t, dtype=np.float64).reshape(3)
    w = np.concatenate([points[2], points[2], lines[3]]).astype(np.float64)
    r, uv_p, uv_l = _residuals(R, t, points, lines, K)
    cost, lam = float(w @ (r * r)), 1e-3
    for _ in range(max_iterations):
        J = _stacked_jacobian(R, t, points, lines, K, uv_p, uv_l)
        A = (J * w[:, None]).T @ J
        b = J.T @ (w * r)
        while True:
            try:
                step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), b)
            except np.linalg.LinAlgError:
                return R, t
            R_new = cv2.Rodrigues(step[:3].reshape(3, 1))[0] @ R
            t_new = t + step[3:]
            r_new, uv_p_new, uv_l_new = _residuals(R_new, t_new, points, lines, K)
            c_new = float(w @ (r_new * r_new))
            if c_new <= cost:
                R, t, r, uv_p, uv_l, cost = R_new, t_new, r_new, uv_p_new, uv_l_new, c_new
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
            if lam > 1e12:
                return R, t
        if np.linalg.norm(step) < eps:
            break
    return R, t
