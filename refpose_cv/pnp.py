"""Pose from 2D-3D correspondences: ``cv2.solvePnPRansac`` followed by Levenberg-Marquardt."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from .geometry import make_pose, pose_from_rvec_tvec, rvec_tvec_from_pose

__all__ = ["PnPResult", "solve_pnp", "correspondences_from_map"]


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


def solve_pnp(
    image_points: np.ndarray,
    object_points: np.ndarray,
    K: np.ndarray,
    *,
    reproj_px: float = 3.0,
    iterations: int = 150,
    initial: Optional[np.ndarray] = None,
    min_points: int = 12,
    rng=None,
    ransac_solver: str = "iterative",
) -> PnPResult:
    """Robust PnP.

    Parameters
    ----------
    image_points : (n, 2) float64 pixels.
    object_points : (n, 3) float64 mm.
    K : (3, 3) camera of ``image_points``.
    reproj_px : RANSAC inlier threshold, pixels.
    initial : optional (4, 4) ``cam_from_obj`` used as the starting point.
    rng : seeds OpenCV's RANSAC (cv2.setRNGSeed) for repeatable results.
    ransac_solver : with ``initial``, how RANSAC solves its samples: ``"iterative"`` (Levenberg-Marquardt from
        ``initial``) or ``"sqpnp"`` (closed form, no start; 3-4 x faster on thousands of points). Levenberg-Marquardt
        on the inliers follows either way.
    """
    n = len(image_points)
    if n < min_points:
        return PnPResult(None, 0.0, n, f"only {n} correspondences (need {min_points})")
    if rng is not None:
        cv2.setRNGSeed(int(np.random.default_rng(rng).integers(1 << 30)))
    obj = np.ascontiguousarray(object_points, dtype=np.float64)
    img = np.ascontiguousarray(image_points, dtype=np.float64)
    kwargs = dict(iterationsCount=iterations, reprojectionError=reproj_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if initial is not None and ransac_solver == "sqpnp":
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, K, None, **{**kwargs, "flags": cv2.SOLVEPNP_SQPNP})
    elif initial is not None:
        rvec0, tvec0 = rvec_tvec_from_pose(initial)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, K, None, rvec0.copy(), tvec0.copy(),
                                                     useExtrinsicGuess=True, **{**kwargs, "flags": cv2.SOLVEPNP_ITERATIVE})
    else:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, K, None, **kwargs)
    if not ok or inliers is None or len(inliers) < min_points:
        return PnPResult(None, 0.0, n, "RANSAC found no consistent pose")
    idx = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], K, None, rvec, tvec)
    pose = pose_from_rvec_tvec(rvec, tvec)
    if not np.all(np.isfinite(pose)) or pose[2, 3] <= 0:
        return PnPResult(None, 0.0, n, "PnP gave a pose behind the camera")
    # Recount inliers at the refined pose.
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
    return PnPResult(make_pose(pose[:3, :3], pose[:3, 3]), float(np.mean(err < reproj_px)), n)
