"""Is a final pose physically plausible for its detection? One check, run once per estimate.

An estimator that returns ``success=True`` promises a pose a user can draw. The check here turns
the estimates that cannot be right into failures with a reason:

* the translation is not finite, or the object lies behind the camera (``t_z <= 0``);
* the depth ``t_z`` is outside ``DEPTH_RANGE`` times the distance implied by the detection: an
  object of diameter ``D`` (mm) seen by a camera of focal length ``f`` (px) fills a box of side
  about ``s = f D / z``, so ``z_box = f D / max(w, h)``;
* the object rendered at the pose has no pixel inside the detection box.
"""

from __future__ import annotations

import numpy as np

from .constants import DEPTH_RANGE
from .crop import make_crop

__all__ = ["pose_implausibility", "box_distance_mm", "OVERLAP_RENDER_PX"]

OVERLAP_RENDER_PX = 64
"""Side of the small render of the box region used to test that the pose overlaps the box."""


def box_distance_mm(bbox, K: np.ndarray, diameter_mm: float) -> float:
    """Distance (mm) at which an object of ``diameter_mm`` fills a box ``[x, y, w, h]`` (px).

    Uses the geometric mean of fx and fy (K (3, 3), px) and the box's larger side.
    """
    f = float(np.sqrt(K[0, 0] * K[1, 1]))
    return f * float(diameter_mm) / max(float(bbox[2]), float(bbox[3]), 1e-9)


def _overlaps_box(cam_from_obj: np.ndarray, K: np.ndarray, bbox, mesh, renderer) -> bool:
    """Whether the mesh rendered at ``cam_from_obj`` covers any pixel of the box ``[x, y, w, h]``."""
    # Render only the box's square at low resolution: cheap, and enough to see any overlap.
    crop = make_crop(bbox, K, size=OVERLAP_RENDER_PX, enlarge=1.0)
    mask = renderer.render(mesh, cam_from_obj, crop.K, (crop.size, crop.size), color=False).mask
    x, y, w, h = (float(v) for v in bbox)
    # The box's pixel edges in crop pixels; the square is the box's larger side, so one axis is padded.
    (u0, v0), (u1, v1) = crop.to_crop(np.array([[x - 0.5, y - 0.5], [x + w - 0.5, y + h - 0.5]]))
    c0, r0 = max(int(np.floor(u0 + 0.5)), 0), max(int(np.floor(v0 + 0.5)), 0)
    c1, r1 = min(int(np.ceil(u1 + 0.5)), crop.size), min(int(np.ceil(v1 + 0.5)), crop.size)
    return bool(mask[r0:r1, c0:c1].any())


def pose_implausibility(cam_from_obj, K: np.ndarray, bbox, mesh, renderer) -> str:
    """Why a final pose cannot be right for its detection, or ``""`` when it is plausible.

    Parameters
    ----------
    cam_from_obj : ndarray of shape (4, 4), float64, t in mm.
    K : ndarray of shape (3, 3), the image's camera matrix (px).
    bbox : (4,) detection box [x, y, w, h] in image pixels.
    mesh : Mesh (mm); its diameter sets the expected distance, and it is rendered for the overlap test.
    renderer : Renderer used for the overlap render (one 64 x 64 render).

    Returns
    -------
    str : empty when plausible, otherwise the reason (for ``PoseResult.reason``).
    """
    pose = np.asarray(cam_from_obj, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return "implausible pose: not finite"
    tz = float(pose[2, 3])
    if tz <= 0.0:
        return f"implausible pose: the object is behind the camera (t_z = {tz:.4g} mm)"
    z_box = box_distance_mm(bbox, K, mesh.diameter)
    lo, hi = DEPTH_RANGE[0] * z_box, DEPTH_RANGE[1] * z_box
    if not lo <= tz <= hi:
        return (f"implausible pose: depth t_z = {tz:.4g} mm is outside [{lo:.4g}, {hi:.4g}] mm, "
                f"{DEPTH_RANGE[0]:g} to {DEPTH_RANGE[1]:g} x the {z_box:.4g} mm implied by the box size")
    if not _overlaps_box(pose, K, bbox, mesh, renderer):
        return "implausible pose: the object rendered at the pose does not overlap the detection box"
    return ""
