"""How close the nearest candidate of the template grid is to a random rotation: the ceiling of hit@k.

A candidate is ``Rz(angle) @ R_n`` for one of ``n_inplane`` in-plane angles and one of ``n_templates`` viewpoints
(:func:`refpose_cv.coarse.rank_candidates`). For uniformly drawn rotations this prints the angle to the nearest
candidate (mean, 90th percentile, max), its out-of-plane part (the angle between the viewing axes) and the
share within 15 degrees (the diagnosis' hit threshold) and within 7.5 degrees, and how many candidates lie
within 15 degrees. No renders, no data: seconds.

Usage::

    python benchmarks/template_grid.py [--rotations 3000] [--grid 128x36 --grid 256x36 ...]
"""

from __future__ import annotations

import argparse

import numpy as np

from refpose_cv.geometry import rotation_about_z
from refpose_cv.selection.base import inplane_angles
from refpose_cv.viewpoints import template_poses


def grid_rotations(n_templates: int, n_inplane: int) -> np.ndarray:
    """(n_inplane * n_templates, 3, 3) float64, every candidate rotation of the grid."""
    Rn = template_poses(n_templates, np.zeros(3), 1.0)[:, :3, :3]
    Rz = np.stack([rotation_about_z(a) for a in inplane_angles(n_inplane)])
    return np.einsum("aij,njk->anik", Rz, Rn).reshape(-1, 3, 3)


def random_rotations(n: int, rng) -> np.ndarray:
    """(n, 3, 3) float64 rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    q = rng.normal(size=(n, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)


def nearest(grid: np.ndarray, R: np.ndarray) -> tuple:
    """Angle (deg) from each of R (Q, 3, 3) to its nearest grid rotation, that angle's out-of-plane part
    (deg, between the two cameras' viewing axes in the object frame), both (Q,) float64, and how many grid
    rotations lie within 15 degrees of each (Q,) int64."""
    tr = np.einsum("gij,qij->qg", grid, R)  # trace(G^T R)
    best = tr.argmax(1)
    angle = np.degrees(np.arccos(np.clip((tr.max(1) - 1.0) / 2.0, -1.0, 1.0)))
    axis_cos = np.einsum("qi,qi->q", grid[best][:, 2], R[:, 2])
    within = np.count_nonzero(tr > 1.0 + 2.0 * np.cos(np.radians(15.0)), axis=1)
    return angle, np.degrees(np.arccos(np.clip(axis_cos, -1.0, 1.0))), within


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rotations", type=int, default=3000)
    ap.add_argument("--grid", action="append", help="N_TEMPLATESxN_INPLANE (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    R = random_rotations(args.rotations, np.random.default_rng(args.seed))
    print("| templates x in-plane | nearest mean | p90 | max | out-of-plane mean | max | <15 deg | <7.5 deg | candidates <15 deg |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for spec in args.grid or ["128x36", "192x36", "256x36", "128x48", "256x48"]:
        n, a = (int(v) for v in spec.lower().split("x"))
        angle, oop, within = nearest(grid_rotations(n, a), R)
        print(f"| {n} x {a} | {angle.mean():.1f} | {np.percentile(angle, 90):.1f} | {angle.max():.1f} | "
              f"{oop.mean():.1f} | {oop.max():.1f} | {np.mean(angle < 15):.3f} | {np.mean(angle < 7.5):.3f} | {within.mean():.1f} |")


if __name__ == "__main__":
    main()
