"""Template viewpoints: N camera directions on the sphere, each looking at the object's centre."""

from __future__ import annotations

import numpy as np

from .geometry import look_at_cam_from_obj, make_pose

__all__ = ["fibonacci_sphere", "template_poses"]


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` near-uniform unit vectors (n, 3) float64 (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def template_poses(n: int, center_obj: np.ndarray, distance_mm: float) -> np.ndarray:
    """``cam_from_obj`` poses (n, 4, 4) of N cameras on a sphere around ``center_obj``.

    Each camera sits at ``center + distance * d`` for a direction ``d`` of :func:`fibonacci_sphere`
    and looks at the centre, image "up" along the object's +z where possible. The in-plane angle
    is not sampled here: it is searched explicitly at selection time.
    """
    c = np.asarray(center_obj, dtype=np.float64)
    poses = np.empty((n, 4, 4))
    for i, d in enumerate(fibonacci_sphere(n)):
        R = look_at_cam_from_obj(d)
        poses[i] = make_pose(R, np.array([0.0, 0.0, distance_mm]) - R @ c)
    return poses
