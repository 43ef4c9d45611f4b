"""An upper bound on a box-only estimate's depth from its detection box (issue 9, seventh session, branch depth).

A detection box of the visible part (BOP's ``bbox_visib``) says where the object is seen, not how large it is:
under occlusion the object's projection is larger than the box. Its size is therefore no estimate of the
depth (a depth from the box's size puts an occluded object too far away). But it is a bound: the visible part
lies inside the object's projection, so the projection's extent is at least the box's, in width and in height.
A pose whose projection is narrower or lower than the box is too far away (or turned wrong), whatever the
occlusion.

The coarse poses P0 break that bound often: PnP on warped template geometry fixes depth worst of the six
degrees of freedom (``benchmarks/translation_errors.py``: on the h7 set the winning P0 is a median 0.22
diameters off along the viewing ray and 0.03 across it), and refinement's flow-based updates recover a large
depth error only partly in M iterations. :func:`bound_depth_by_box` moves such a pose along the viewing ray
through the object's centre until its projection covers the box up to ``tolerance``; a pose that covers the box
is returned unchanged, so an occluded object is never pulled towards its visible part's size.

Poses are ``cam_from_obj`` (4, 4) float64, mm; boxes [x, y, w, h] pixels (BOP convention, pixel centres at
integers); ``K`` (3, 3).
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .geometry import project_points
from .mesh import Mesh

__all__ = ["projection_extent", "box_coverage", "bound_depth_by_box"]


def projection_extent(points: np.ndarray, cam_from_obj: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(2,) float64 px: width and height of the projection of object points (N, 3) mm (the mesh's vertices:
    the silhouette's extent) at ``cam_from_obj``, between the extreme pixel centres."""
    uv = project_points(points, cam_from_obj, K)
    return uv.max(axis=0) - uv.min(axis=0)


def box_coverage(points: np.ndarray, cam_from_obj: np.ndarray, K: np.ndarray, bbox) -> float:
    """How far the projection covers the box: min over width and height of projection extent / box extent
    (box extent between its extreme pixel centres, ``w - 1`` and ``h - 1``). At least 1 for a pose whose
    projection can hold the box; below 1 for one too far away (or turned wrong)."""
    w, h = float(bbox[2]), float(bbox[3])
    ext = projection_extent(points, cam_from_obj, K)
    return float(min(ext[0] / max(w - 1.0, 1.0), ext[1] / max(h - 1.0, 1.0)))


def bound_depth_by_box(cam_from_obj: np.ndarray, mesh: Mesh, K: np.ndarray, bbox, *, tolerance: float = 0.05,
                       steps: int = 2) -> np.ndarray:
    """``cam_from_obj`` (4, 4) moved along the ray through the object's centre until its projection covers the
    visible box ``bbox`` to ``1 - tolerance`` (:func:`box_coverage`); unchanged when it already does.

    Parameters
    ----------
    cam_from_obj : (4, 4) float64 mm, the pose (its rotation is kept).
    mesh : the object (mm); its vertices give the projection's extent.
    K : (3, 3) camera of the image the box is in.
    bbox : [x, y, w, h] px, the detection box of the object's visible part.
    tolerance : coverage shortfall allowed before the pose is moved, and left after (a detector's box may be a
        little larger than the object); in [0, 0.5).
    steps : scalings applied (the extent scales with the inverse depth only up to perspective; two suffice).

    Returns
    -------
    (4, 4) float64 mm, a new array.
    """
    if not 0.0 <= tolerance < 0.5:
        raise InputError(f"tolerance: expected a number in [0, 0.5), got {tolerance!r}")
    pose = np.array(cam_from_obj, dtype=np.float64)
    points = mesh.vertices.astype(np.float64)
    centre = mesh.center
    target = 1.0 - tolerance
    for _ in range(max(int(steps), 1)):
        cover = box_coverage(points, pose, K, bbox)
        if cover >= target or cover <= 0.0:
            break
        # The projection's size goes with 1 / depth: scale the centre's distance by cover / target.
        c_cam = pose[:3, :3] @ centre + pose[:3, 3]
        pose[:3, 3] += (cover / target - 1.0) * c_cam
    return pose
