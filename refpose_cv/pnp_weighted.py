"""Weighted robust PnP: each correspondence counts with its own weight, instead of being repeated.

Refinement weighs its silhouette correspondences against the flow ones by repeating them (``contour_weight``
times the flow points' number: ~5,100 points per PnP, 80 % of them copies). :func:`solve_pnp_weighted` solves
the same problem on the unique points with a weight each (a copy count, or any positive per-point weight):

- RANSAC: samples of 5 points drawn with probability proportional to the weight, each solved by EPnP from
  scratch (``RansacParams.weighted_kernel="epnp"``, as ``cv2.solvePnPRansac``'s kernel) or by Gauss-Newton steps
  from the starting pose (``"gauss_newton"``: all samples of a batch at once in NumPy), a model's consensus the
  weight sum of its inliers, the number of samples adapted to the weighted inlier share at confidence 0.999
  (OpenCV's rule), at most ``ransac.iterations``;
- then a weighted Levenberg-Marquardt on the best model's inliers (:func:`refine_weighted_lm`), which minimises
  the same cost as an LM on the repeated points (sum of squared reprojection errors, each copy counted).

With integer weights this is the repeated-points solve's problem, not its arithmetic: RANSAC draws other samples,
so a pose can differ where RANSAC's choice is ambiguous; the LM's minimum is the same (tests).

The LM also takes point-to-line matches (:func:`refine_point_line_lm`), which count along an image normal only:
refinement finishes its PnP with the silhouette matches as such (``EstimatorConfig.silhouette_normal``).
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from .geometry import make_pose
from .errors import InputError
from .pnp import PnPResult, RansacParams, pnp_seed

__all__ = ["solve_pnp_weighted", "refine_weighted_lm", "refine_point_line_lm", "ransac_iterations_needed",
           "KERNELS"]

_SAMPLE = 5  # points per RANSAC sample (EPnP), as OpenCV's PnP RANSAC
_BATCH = {"gauss_newton": 16, "epnp": 8}  # samples solved and scored together, per kernel
_KERNEL_STEPS = 3  # Gauss-Newton steps of a sample's solve
KERNELS = ("epnp", "gauss_newton")
"""How :func:`solve_pnp_weighted` solves a RANSAC sample: EPnP from scratch (OpenCV's kernel, one call per sample)
or Gauss-Newton steps from the starting pose (all samples of a batch at once in NumPy; ~15 % faster per PnP)."""
_CONFIDENCE = 0.999


def ransac_iterations_needed(inlier_share: float, sample: int, max_iterations: int,
                             confidence: float = _CONFIDENCE) -> int:
    """Samples needed to draw one all-inlier sample with ``confidence``, at most ``max_iterations``
    (the rule of OpenCV's ``RANSACUpdateNumIters``); ``inlier_share`` in [0, 1]."""
    num = np.log(max(1.0 - confidence, np.finfo(float).tiny))
    denom = 1.0 - float(inlier_share) ** sample
    if denom < np.finfo(float).tiny:
        return 0
    denom = np.log(denom)
    if denom >= 0 or -num >= max_iterations * (-denom):
        return max_iterations
    return int(round(num / denom))


def _project(R: np.ndarray, t: np.ndarray, obj: np.ndarray, K: np.ndarray) -> tuple:
    """(pixels (..., n, 2), depth (..., n), camera points (..., n, 3)) of ``obj`` (..., n, 3) or (n, 3) at
    R (..., 3, 3), t (..., 3)."""
    p = obj @ np.swapaxes(R, -1, -2) + t[..., None, :]
    z = p[..., 2]
    zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
    u = (K[0, 0] * p[..., 0] + K[0, 1] * p[..., 1]) / zs + K[0, 2]
    v = (K[1, 1] * p[..., 1]) / zs + K[1, 2]
    return np.stack([u, v], -1), z, p


def _jacobian(p: np.ndarray, t: np.ndarray, uv: np.ndarray, K: np.ndarray) -> tuple:
    """d(u, v)/d(omega, dt) of points at camera coordinates p (..., n, 3), pixels uv (..., n, 2), for the update
    R <- exp([omega]x) R, t <- t + dt: (J_u, J_v), each (..., n, 6)."""
    z = p[..., 2:3]
    z = np.where(np.abs(z) > 1e-12, z, 1e-12)
    q = p - t[..., None, :]
    one, zero = np.ones_like(z), np.zeros_like(z)
    a_u = np.concatenate([K[0, 0] * one, K[0, 1] * one, K[0, 2] - uv[..., 0:1]], -1) / z
    a_v = np.concatenate([zero, K[1, 1] * one, K[1, 2] - uv[..., 1:2]], -1) / z
    return np.concatenate([_cross(q, a_u), a_u], -1), np.concatenate([_cross(q, a_v), a_v], -1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (3), as ``np.cross`` without its axis handling."""
    a0, a1, a2 = a[..., 0:1], a[..., 1:2], a[..., 2:3]
    b0, b1, b2 = b[..., 0:1], b[..., 1:2], b[..., 2:3]
    return np.concatenate([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _rotations(omega: np.ndarray) -> np.ndarray:
    """exp([omega]x) (b, 3, 3) of rotation vectors omega (b, 3), radians (Rodrigues' formula)."""
    th = np.linalg.norm(omega, axis=1)
    k = omega / np.where(th > 1e-15, th, 1.0)[:, None]
    Kx = np.zeros((len(omega), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1.0 - np.cos(th))[:, None, None]
    return np.eye(3) + s * Kx + c * (Kx @ Kx)


def _draw(cum_w: np.ndarray, rng, count: int) -> np.ndarray:
    """(count, 5) indices of 5-point samples, each point drawn with probability proportional to its weight."""
    picks = np.searchsorted(cum_w, rng.random((count, _SAMPLE)) * cum_w[-1], side="right")
    return np.minimum(picks, len(cum_w) - 1)


def _epnp_models(obj, img, K, cum_w, rng, count: int) -> tuple:
    """Poses R (b, 3, 3), t (b, 3) of ``count`` weighted 5-point samples, each solved by EPnP (those that solved)."""
    Rs, ts = [], []
    for s in _draw(cum_w, rng, count):
        try:
            ok, rvec, tvec = cv2.solvePnP(obj[s], img[s], K, None, flags=cv2.SOLVEPNP_EPNP)
        except cv2.error:  # a degenerate sample
            ok = False
        if ok and np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec)):
            Rs.append(cv2.Rodrigues(rvec)[0])
            ts.append(tvec.ravel())
    if not Rs:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.stack(Rs), np.stack(ts)


def _sample_models(obj, img, K, cum_w, R0, t0, rng, count: int) -> tuple:
    """Poses R (b, 3, 3), t (b, 3) of ``count`` 5-point samples drawn with probability proportional to the weight,
    each solved by Gauss-Newton steps from (R0, t0) (all samples at once: the refinement's start is near)."""
    picks = _draw(cum_w, rng, count)
    o, x = obj[picks], img[picks]  # (b, 5, 3), (b, 5, 2)
    R = np.broadcast_to(R0, (count, 3, 3)).copy()
    t = np.broadcast_to(t0, (count, 3)).copy()
    for _ in range(_KERNEL_STEPS):
        uv, _, p = _project(R, t, o, K)
        J = np.concatenate(_jacobian(p, t, uv, K), -2)  # (b, 10, 6)
        r = np.concatenate([uv[..., 0] - x[..., 0], uv[..., 1] - x[..., 1]], -1)  # (b, 10)
        A = np.swapaxes(J, 1, 2) @ J + 1e-9 * np.eye(6)
        step = -np.linalg.solve(A, (np.swapaxes(J, 1, 2) @ r[..., None]))[..., 0]
        R = _rotations(step[:, :3]) @ R
        t = t + step[:, 3:]
    good = np.all(np.isfinite(t), axis=1) & np.all(np.isfinite(R), axis=(1, 2))
    return R[good], t[good]


def _inliers(R: np.ndarray, t: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray, thr2: float) -> np.ndarray:
    """(b, n) bool: squared reprojection error under ``thr2`` px^2 and in front of the camera, at each of the poses
    R (b, 3, 3), t (b, 3) (:func:`_project`'s arithmetic, without its stacked outputs)."""
    p = obj @ np.swapaxes(R, -1, -2) + t[..., None, :]
    z = p[..., 2]
    zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
    du = (K[0, 0] * p[..., 0] + K[0, 1] * p[..., 1]) / zs + K[0, 2] - img[:, 0]
    dv = (K[1, 1] * p[..., 1]) / zs + K[1, 2] - img[:, 1]
    return (du * du + dv * dv < thr2) & (z > 0)


def _weighted_ransac(points: tuple, K, start: tuple, reproj_px: float, ransac: RansacParams, rng,
                     kernel: str = "gauss_newton") -> Optional[tuple]:
    """Best (R (3, 3), t (3,), inlier mask (n,) bool) of the weighted RANSAC on ``points`` (object (n, 3) mm,
    image (n, 2) px, weights (n,)), or None when no sample solved (``kernel``: :data:`KERNELS`; the Gauss-Newton
    one starts from ``start``, (R (3, 3), t (3,)))."""
    obj, img, w = points
    R0, t0 = start
    cum_w = np.cumsum(w)
    total = cum_w[-1]
    thr2 = float(reproj_px) ** 2
    best, best_score = None, -1.0
    needed, done = ransac.iterations, 0
    while done < needed:
        count = min(_BATCH[kernel], needed - done)
        if kernel == "epnp":
            Rs, ts = _epnp_models(obj, img, K, cum_w, rng, count)
        else:
            Rs, ts = _sample_models(obj, img, K, cum_w, R0, t0, rng, count)
        done += count
        if not len(Rs):
            continue
        inl = _inliers(Rs, ts, obj, img, K, thr2)
        scores = inl.astype(np.float64) @ w
        j = int(np.argmax(scores))
        if scores[j] > best_score:
            best, best_score = (Rs[j], ts[j], inl[j]), float(scores[j])
            needed = min(needed, ransac_iterations_needed(best_score / total, _SAMPLE, ransac.iterations))
    return best


def refine_weighted_lm(obj: np.ndarray, img: np.ndarray, w: np.ndarray, K: np.ndarray, R: np.ndarray,
                       t: np.ndarray, *, max_iterations: int = 20, eps: float = 1e-7) -> tuple:
    """Levenberg-Marquardt on the weighted squared reprojection error, from (R, t).

    Parameters
    ----------
    obj : (n, 3) float64 mm; img : (n, 2) float64 px; w : (n,) float64 > 0, each point's weight (an integer
        weight counts as that many copies of the point).
    K : (3, 3) camera (no skew in the second row).
    R, t : (3, 3), (3,) float64 starting ``cam_from_obj`` rotation and translation (mm).
    max_iterations : LM steps at most (OpenCV's ``solvePnPRefineLM``: 20).
    eps : stop when the step's norm (rad, mm) falls below this.

    Returns
    -------
    (R (3, 3) float64, t (3,) float64): the minimum of sum_i w_i |proj(R X_i + t) - x_i|^2 found. The rotation
    is updated on the left by ``exp([omega]x)``, so no Rodrigues singularity is met.
    """
    return refine_point_line_lm((obj, img, w), _NO_LINES, K, R, t, max_iterations=max_iterations, eps=eps)


_NO_LINES = (np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))


def _point_line_cost(R: np.ndarray, t: np.ndarray, points: tuple, lines: tuple, K: np.ndarray) -> tuple:
    """(point residuals (n, 2) px, their camera points (n, 3) mm, line residuals along the normals (m,) px, line
    pixels (m, 2), line camera points (m, 3) mm, the weighted cost) at (R, t) (:func:`refine_point_line_lm`'s
    arguments); all but the cost are the state :func:`_point_line_system` linearises at."""
    obj, img, w = points
    uv, _, p = _project(R, t, obj, K)
    r = uv - img
    cost = float(np.sum(w * np.sum(r * r, axis=1)))
    if not len(lines[0]):
        return r, p, np.zeros(0), np.zeros((0, 2)), np.zeros((0, 3)), cost
    uv_l, _, p_l = _project(R, t, lines[0], K)
    along = np.sum((uv_l - lines[1]) * lines[2], axis=1)
    return r, p, along, uv_l, p_l, cost + float(np.sum(lines[3] * along * along))


def _point_line_system(t: np.ndarray, points: tuple, lines: tuple, K: np.ndarray, state: tuple):
    """(J (2 n + m, 6), residuals (2 n + m,)) at the pose of ``state``, the first five of :func:`_point_line_cost`'s
    (its projections reused, not computed again); ``t`` (3,) is that pose's translation."""
    r, p, along, uv_l, p_l = state
    J = np.concatenate(_jacobian(p, t, r + points[1], K))
    res = np.concatenate([r[:, 0], r[:, 1]])
    if not len(lines[0]):
        return J, res
    lu, lv = _jacobian(p_l, t, uv_l, K)
    return np.concatenate([J, lines[2][:, :1] * lu + lines[2][:, 1:] * lv]), np.concatenate([res, along])


def refine_point_line_lm(points: tuple, lines: tuple, K: np.ndarray, R: np.ndarray, t: np.ndarray, *,
                         max_iterations: int = 20, eps: float = 1e-7) -> tuple:
    """Levenberg-Marquardt on weighted point pairs plus weighted point-to-line matches, from (R, t): minimises

        sum_i w_i |proj(R X_i + t) - x_i|^2 + sum_j v_j (n_j . (proj(R Y_j + t) - y_j))^2

    A point-to-line match counts along its unit image normal n_j only: a silhouette match, which says where the
    outline lies across the contour and nothing along it (``EstimatorConfig.silhouette_normal``). Without lines
    this is :func:`refine_weighted_lm`.

    ``points``: (object points X (n, 3) float64 mm, image points x (n, 2) float64 px, weights w (n,) float64 > 0);
    ``lines``: (object points Y (m, 3) float64 mm, image points y (m, 2) float64 px on the lines, unit image normals
    n (m, 2) float64, weights v (m,) float64 > 0), m may be 0; ``K``, ``R``, ``t``, ``max_iterations``, ``eps`` and
    the returned (R (3, 3), t (3,)) float64 as :func:`refine_weighted_lm`'s.
    """
    R, t = np.array(R, dtype=np.float64), np.array(t, dtype=np.float64).reshape(3)
    lam = 1e-3
    *state, c = _point_line_cost(R, t, points, lines, K)
    ww = np.concatenate([points[2], points[2], lines[3]])
    for _ in range(max_iterations):
        J, res = _point_line_system(t, points, lines, K, state)
        A = (J * ww[:, None]).T @ J
        b = J.T @ (ww * res)
        while True:
            try:
                step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), b)
            except np.linalg.LinAlgError:
                return R, t
            R_new = cv2.Rodrigues(step[:3].reshape(3, 1))[0] @ R
            t_new = t + step[3:]
            *state_new, c_new = _point_line_cost(R_new, t_new, points, lines, K)
            if c_new <= c:
                R, t, state, c = R_new, t_new, state_new, c_new
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
            if lam > 1e12:
                return R, t
        if np.linalg.norm(step) < eps:
            break
    return R, t


def solve_pnp_weighted(
    image_points: np.ndarray,
    object_points: np.ndarray,
    weights: np.ndarray,
    K: np.ndarray,
    *,
    initial: np.ndarray,
    reproj_px: float = 3.0,
    rng=None,
    ransac: RansacParams = RansacParams(),
) -> PnPResult:
    """Robust PnP with a weight per correspondence (module docstring): weighted RANSAC, then weighted LM.

    Parameters
    ----------
    image_points : (n, 2) float64 px; object_points : (n, 3) float64 mm.
    weights : (n,) float64 >= 0 (a point of weight k counts as k copies; weight 0 points are dropped).
    K : (3, 3) camera of ``image_points``.
    initial : (4, 4) float64 ``cam_from_obj`` (mm) the samples' solves start from (refinement's current pose).
    reproj_px : RANSAC inlier threshold, pixels.
    rng : numpy Generator (or seed); one integer is drawn from it (as :func:`~refpose_cv.pnp.solve_pnp` draws
        OpenCV's seed), which seeds the samples' own stream, so the caller's stream advances alike.
    ransac : :class:`~refpose_cv.pnp.RansacParams` (``iterations`` and ``min_points``, counted in points;
        ``weighted_kernel``: how a sample is solved, one of :data:`KERNELS`, ``"epnp"`` from scratch as OpenCV or
        ``"gauss_newton"`` from ``initial``; ``solver`` and ``max_points`` are not used).

    Returns
    -------
    :class:`~refpose_cv.pnp.PnPResult`; ``inlier_ratio`` is the weighted share of inliers, ``n_points`` the
    weight sum rounded (the repeated-points solve's count).
    """
    kernel = ransac.weighted_kernel
    if kernel not in KERNELS:
        raise InputError(f"ransac.weighted_kernel: expected one of {KERNELS}, got {kernel!r}")
    w_all = np.asarray(weights, dtype=np.float64).reshape(-1)
    keep = w_all > 0
    obj = np.ascontiguousarray(np.asarray(object_points, dtype=np.float64)[keep])
    img = np.ascontiguousarray(np.asarray(image_points, dtype=np.float64)[keep])
    w = w_all[keep]
    n_eq = int(round(float(w.sum())))
    if n_eq < ransac.min_points:
        return PnPResult(None, 0.0, n_eq, f"only {n_eq} correspondences (need {ransac.min_points})")
    local = np.random.default_rng(pnp_seed(np.random.default_rng(rng)))  # one draw, as solve_pnp's seed
    if len(w) < _SAMPLE:
        return PnPResult(None, 0.0, n_eq, f"only {len(w)} distinct correspondences (need {_SAMPLE})")
    K = np.asarray(K, dtype=np.float64)
    initial = np.asarray(initial, dtype=np.float64)
    found = _weighted_ransac((obj, img, w), K, (initial[:3, :3], initial[:3, 3]), reproj_px, ransac, local, kernel)
    if found is None or found[2].sum() < ransac.min_points:
        return PnPResult(None, 0.0, n_eq, "RANSAC found no consistent pose")
    R0, t0, inl = found
    R, t = refine_weighted_lm(obj[inl], img[inl], w[inl], K, R0, t0)
    pose = make_pose(R, t)
    if not np.all(np.isfinite(pose)) or pose[2, 3] <= 0:
        return PnPResult(None, 0.0, n_eq, "PnP gave a pose behind the camera")
    uv, _, _ = _project(R, t, obj, K)
    ok = np.sum((uv - img) ** 2, axis=1) < float(reproj_px) ** 2
    return PnPResult(pose, float(w[ok].sum() / w.sum()), n_eq)
