"""Pose from 2D-3D correspondences: ``cv2.solvePnPRansac`` followed by Levenberg-Marquardt."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import cv2
import numpy as np

from .geometry import make_pose, pose_from_rvec_tvec, rvec_tvec_from_pose

__all__ = ["PnPResult", "RansacParams", "solve_pnp", "correspondences_from_map"]


@dataclass(frozen=True)
class PnPResult:
    """cam_from_obj : (4, 4) float64 mm, or None on failure; inlier_ratio in [0, 1]; n_points used."""

    cam_from_obj: Optional[np.ndarray]
    inlier_ratio: float
    n_points: int
    reason: str = ""

    @property
    def success(self) -> bool:
        return self.cam_from_obj is not None


def correspondences_from_map(geometry: np.ndarray, mask: np.ndarray, *, max_points: int, rng) -> tuple:
    """Pixels (n, 2) float64 and object points (n, 3) float64 of a geometry map, at most ``max_points`` (random)."""
    vs, us = np.nonzero(mask)
    if len(us) > max_points:
        sel = rng.choice(len(us), size=max_points, replace=False)
        vs, us = vs[sel], us[sel]
    return np.stack([us, vs], 1).astype(np.float64), geometry[vs, us].astype(np.float64)


@dataclass(frozen=True)
class RansacParams:
    """How :func:`solve_pnp` runs RANSAC.

    iterations : RANSAC iterations at most.
    min_points : fewer correspondences (or inliers) than this fail.
    solver : with a starting pose, how samples are solved: ``"iterative"`` (Levenberg-Marquardt from the start)
        or ``"sqpnp"`` (closed form, no start; 3-4 x faster on thousands of points).
    max_points : RANSAC on at most this many correspondences drawn at random (0: all); the inliers of its pose
        are then counted on all of them before the Levenberg-Marquardt refinement.
    weighted_kernel : how :func:`~refpose_cv.pnp_weighted.solve_pnp_weighted` solves a sample
        (:data:`~refpose_cv.pnp_weighted.KERNELS`: ``"epnp"`` from scratch, ``"gauss_newton"`` from the start).
    """

    iterations: int = 150
    min_points: int = 12
    solver: Literal["iterative", "sqpnp"] = "iterative"
    max_points: int = 0
    weighted_kernel: Literal["epnp", "gauss_newton"] = "epnp"


def _ransac(obj, img, K, reproj_px: float, initial, ransac: RansacParams):
    """cv2.solvePnPRansac: (ok, rvec, tvec, inlier indices (m,) or None)."""
    kwargs = dict(iterationsCount=ransac.iterations, reprojectionError=reproj_px, confidence=0.999,
                  flags=cv2.SOLVEPNP_EPNP)
    if initial is not None and ransac.solver == "sqpnp":
        try:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, K, None, **{**kwargs, "flags": cv2.SOLVEPNP_SQPNP})
            return ok, rvec, tvec, None if inliers is None else inliers.ravel()
        except cv2.error:  # SQPnP asserts on a degenerate (near-collinear) sample; the iterative solver copes
            pass
    if initial is not None:
        rvec0, tvec0 = rvec_tvec_from_pose(initial)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, K, None, rvec0.copy(), tvec0.copy(),
                                                     useExtrinsicGuess=True, **{**kwargs, "flags": cv2.SOLVEPNP_ITERATIVE})
        return ok, rvec, tvec, None if inliers is None else inliers.ravel()
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, K, None, **kwargs)
    return ok, rvec, tvec, None if inliers is None else inliers.ravel()


def _reprojection_px(obj, img, K, rvec, tvec) -> np.ndarray:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    return np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)


def pnp_seed(rng) -> int:
    """The seed of OpenCV's RANSAC that :func:`solve_pnp` draws from ``rng`` (a numpy Generator, advanced)."""
    return int(rng.integers(1 << 30))


def solve_pnp(
    image_points: np.ndarray,
    object_points: np.ndarray,
    K: np.ndarray,
    *,
    reproj_px: float = 3.0,
    initial: Optional[np.ndarray] = None,
    rng=None,
    ransac: RansacParams = RansacParams(),
    cv_seed: Optional[int] = None,
) -> PnPResult:
    """Robust PnP: RANSAC, then Levenberg-Marquardt on the inliers.

    Parameters
    ----------
    image_points : (n, 2) float64 pixels.
    object_points : (n, 3) float64 mm.
    K : (3, 3) camera of ``image_points``.
    reproj_px : RANSAC inlier threshold, pixels.
    initial : optional (4, 4) ``cam_from_obj`` used as the starting point.
    rng : seeds OpenCV's RANSAC (cv2.setRNGSeed) for repeatable results (and draws ``ransac.max_points``).
    ransac : :class:`RansacParams`.
    cv_seed : OpenCV's RANSAC seed drawn beforehand (:func:`pnp_seed`, in the order of a serial run) instead of
        from ``rng``: a PnP in a worker thread then gives the serial result (the seed is thread-local in OpenCV).
    """
    n = len(image_points)
    if n < ransac.min_points:
        return PnPResult(None, 0.0, n, f"only {n} correspondences (need {ransac.min_points})")
    if cv_seed is not None:
        cv2.setRNGSeed(int(cv_seed))
    elif rng is not None:
        rng = np.random.default_rng(rng)
        cv2.setRNGSeed(pnp_seed(rng))
    obj = np.ascontiguousarray(object_points, dtype=np.float64)
    img = np.ascontiguousarray(image_points, dtype=np.float64)
    sub = None
    if 0 < ransac.max_points < n:
        sub = np.sort((rng if rng is not None else np.random.default_rng(0)).choice(n, ransac.max_points, replace=False))
    ok, rvec, tvec, idx = _ransac(obj if sub is None else obj[sub], img if sub is None else img[sub], K,
                                  reproj_px, initial, ransac)
    if ok and idx is not None and sub is not None:
        idx = np.flatnonzero(_reprojection_px(obj, img, K, rvec, tvec) < reproj_px)
    if not ok or idx is None or len(idx) < ransac.min_points:
        return PnPResult(None, 0.0, n, "RANSAC found no consistent pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], K, None, rvec, tvec)
    pose = pose_from_rvec_tvec(rvec, tvec)
    if not np.all(np.isfinite(pose)) or pose[2, 3] <= 0:
        return PnPResult(None, 0.0, n, "PnP gave a pose behind the camera")
    # Recount inliers at the refined pose.
    err = _reprojection_px(obj, img, K, rvec, tvec)
    return PnPResult(make_pose(pose[:3, :3], pose[:3, 3]), float(np.mean(err < reproj_px)), n)
