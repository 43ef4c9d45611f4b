"""Conventions and small geometric helpers shared by the whole project.

Conventions (the single place they are stated; the README repeats them):

* Camera frame: OpenCV, x right, y down, z forward.
* A pose is named by direction. ``cam_from_obj`` is a 4x4 float64 matrix with
  ``x_cam = R @ x_obj + t``; it is BOP's ``cam_R_m2c``/``cam_t_m2c`` and the
  ``rvec``/``tvec`` of ``cv2.solvePnP``. Poses compose right to left so that inner
  names cancel: ``cam_from_obj = cam_from_ref @ ref_from_obj``.
* Units: millimetres for meshes, translations and depth.
* Pixels: OpenCV's convention; pixel (u, v) has its centre at integer coordinates,
  ``u`` is the column, ``v`` the row; ``K`` maps camera points to pixels.
* Images at API boundaries: ``uint8`` BGR, H x W x 3.
* Flow: H x W x 2 ``float32`` (dx, dy); the flow from A to B pairs A(p) with B(p + f(p)).
* Geometry map G: H x W x 3 ``float32`` object coordinates in mm, with an H x W ``bool`` mask.
"""

from __future__ import annotations

import cv2
import numpy as np

from .constants import FOCAL_RANGE
from .errors import CameraError, InputError, InputTypeError

__all__ = [
    "make_pose",
    "invert_pose",
    "pose_from_rvec_tvec",
    "rvec_tvec_from_pose",
    "project_points",
    "validate_K",
    "validate_pose",
    "rotation_angle_deg",
    "look_at_cam_from_obj",
    "rotation_about_z",
    "ray_rotation",
]


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build a 4x4 pose from ``R`` (3x3) and ``t`` (3,), float64, t in mm."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_pose(a_from_b: np.ndarray) -> np.ndarray:
    """Return ``b_from_a`` for a rigid 4x4 ``a_from_b``."""
    R = a_from_b[:3, :3]
    t = a_from_b[:3, 3]
    return make_pose(R.T, -R.T @ t)


def pose_from_rvec_tvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """4x4 ``cam_from_obj`` from OpenCV's Rodrigues ``rvec`` (3,) and ``tvec`` (3,) in mm."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return make_pose(R, tvec)


def rvec_tvec_from_pose(cam_from_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV ``(rvec, tvec)``, each (3, 1) float64, of a 4x4 ``cam_from_obj``."""
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(cam_from_obj[:3, :3]))
    return rvec.reshape(3, 1), cam_from_obj[:3, 3].reshape(3, 1).copy()


def project_points(points_obj: np.ndarray, cam_from_obj: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project object points to pixels.

    Parameters
    ----------
    points_obj : ndarray of shape (N, 3), mm, object frame.
    cam_from_obj : ndarray of shape (4, 4).
    K : ndarray of shape (3, 3).

    Returns
    -------
    ndarray of shape (N, 2), float64, pixels (OpenCV centres).
    """
    p = np.asarray(points_obj, dtype=np.float64) @ cam_from_obj[:3, :3].T + cam_from_obj[:3, 3]
    z = np.where(np.abs(p[:, 2:3]) < 1e-9, 1e-9, p[:, 2:3])
    uv1 = (p / z) @ np.asarray(K, dtype=np.float64).T
    return uv1[:, :2]


def validate_K(K, *, name: str = "K", image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Check a camera matrix and return it as a (3, 3) float64 array.

    Raises :class:`CameraError` when ``K`` is not 3x3, not finite, has a
    non-positive focal length, a last row other than (0, 0, 1), or (when
    ``image_size`` = (height, width) is given) a principal point far outside the image
    or a focal length outside ``FOCAL_RANGE`` times the image's larger side
    ([1e-3, 1e7]: a K in metres, or in pixels of another image, lands outside).
    """
    if K is None:
        raise CameraError(f"{name}: expected a 3x3 camera matrix, got None")
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"{name}: expected a 3x3 numeric camera matrix, got {type(K).__name__}") from exc
    if K.shape == (9,):
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise CameraError(f"{name}: expected shape (3, 3), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise CameraError(f"{name}: contains non-finite values")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CameraError(f"{name}: focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-6):
        raise CameraError(f"{name}: last row must be (0, 0, 1), got {K[2].tolist()}")
    if image_size is not None:
        h, w = image_size
        lo, hi = FOCAL_RANGE[0] * max(h, w), FOCAL_RANGE[1] * max(h, w)
        if not (lo <= K[0, 0] <= hi and lo <= K[1, 1] <= hi):
            raise CameraError(
                f"{name}: focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g} px are implausible for a {w}x{h} image "
                f"(expected within [{lo:g}, {hi:g}] px, {FOCAL_RANGE[0]:g} to {FOCAL_RANGE[1]:g} x the image side)"
            )
        if not (-0.25 * w <= K[0, 2] <= 1.25 * w and -0.25 * h <= K[1, 2] <= 1.25 * h):
            raise CameraError(
                f"{name}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) is far outside the {w}x{h} image; "
                "is K given for another resolution?"
            )
    return K


def validate_pose(pose, *, name: str = "cam_from_obj") -> np.ndarray:
    """Check a pose and return it as a (4, 4) float64 array (t in mm).

    Raises :class:`InputTypeError` for a non-numeric ``pose`` and :class:`InputError` for one that is not a finite
    (4, 4) matrix; both name the argument ``name``.
    """
    try:
        T = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"{name}: expected a (4, 4) numeric pose, got {type(pose).__name__}") from exc
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{name}: expected a finite (4, 4) pose, got shape {T.shape}")
    return T


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle in degrees of the rotation ``R_a.T @ R_b`` (BOP's ``re``)."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def look_at_cam_from_obj(cam_pos_obj: np.ndarray, *, up_obj=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation-only part of a camera at ``cam_pos_obj`` (3,) looking at the object origin.

    Returns the 3x3 ``R`` of ``cam_from_obj`` (OpenCV camera: z towards the origin,
    y down along ``-up`` projected on the image plane).
    """
    c = np.asarray(cam_pos_obj, dtype=np.float64)
    z = -c / np.linalg.norm(c)
    up = np.asarray(up_obj, dtype=np.float64)
    if abs(np.dot(up, z)) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, -up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: camera axes expressed in the object frame


def rotation_about_z(angle_rad: float) -> np.ndarray:
    """3x3 rotation about the camera's optical axis by ``angle_rad`` (image x towards y)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ray_rotation(K_crop: np.ndarray, size: int) -> np.ndarray:
    """(3, 3) float64: the smallest rotation taking the optical axis onto the ray through the crop's centre."""
    d = np.linalg.solve(np.asarray(K_crop, dtype=np.float64), [(size - 1) / 2.0, (size - 1) / 2.0, 1.0])
    d /= np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, d)
    s, c = np.linalg.norm(v), float(d @ z)
    if s < 1e-12:
        return np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * ((1.0 - c) / (s * s))
