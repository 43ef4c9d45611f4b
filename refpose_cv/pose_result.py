"""What an estimator returns for one object: :class:`PoseResult`, a pose or a failure as a value.

A failed estimate is not an exception and not an identity pose: it is a falsy ``PoseResult`` with a
``reason``. Its pose attributes do not exist; reading one raises :class:`FailedEstimateError`, which names
the reason (in the spirit of scikit-image's ``FailedEstimation``)::

    res = est.estimate(image, K, bbox=box)
    if res:                       # res.success
        cv2.drawFrameAxes(image, K, None, res.rvec, res.tvec, 50)
    else:
        log.warning("no pose: %s", res.reason)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .errors import FailedEstimateError
from .geometry import rvec_tvec_from_pose

__all__ = ["PoseResult", "FailedEstimateError"]


@dataclass(frozen=True, eq=False)
class PoseResult:
    """The estimate for one object in one image. Build it with :meth:`from_pose` or :meth:`failure`.

    success : bool; also the result's truth value. When False, ``reason`` says why, and the pose
        attributes (``R``, ``t``, ``rvec``, ``tvec``, ``cam_from_obj``) raise :class:`FailedEstimateError`.
    reason : str, why the estimate failed ("" on success).
    score : float in [0, 1], the method's agreement of the pose with the image (higher is better; 0 on failure).
    timings : dict stage -> seconds (templates, selection, warping_pnp, [keypoints,] refinement, total).
    obj_id : the object's id or label.
    coarse_cam_from_obj : (4, 4) float64 mm, the pose before refinement (the winning hypothesis' P0), or None.

    Pose attributes (success only)
    ------------------------------
    R : (3, 3) float64, rotation of ``cam_from_obj`` (OpenCV camera frame).
    t : (3,) float64, translation in mm.
    rvec, tvec : (3, 1) float64, OpenCV's Rodrigues vector and translation (mm).
    cam_from_obj : (4, 4) float64, ``x_cam = R @ x_obj + t``.
    """

    success: bool
    reason: str = ""
    score: float = 0.0
    timings: dict = field(default_factory=dict)
    obj_id: object = None
    coarse_cam_from_obj: Optional[np.ndarray] = None
    _pose: Optional[np.ndarray] = field(default=None, repr=False)

    @classmethod
    def from_pose(cls, cam_from_obj: np.ndarray, *, score: float, timings: dict, obj_id=None,
                  coarse_cam_from_obj: Optional[np.ndarray] = None) -> "PoseResult":
        """A successful result at ``cam_from_obj`` (4, 4) float64 mm (copied)."""
        pose = np.array(cam_from_obj, dtype=np.float64)
        return cls(True, "", float(score), dict(timings), obj_id, coarse_cam_from_obj, pose)

    @classmethod
    def failure(cls, reason: str, *, timings: Optional[dict] = None, obj_id=None) -> "PoseResult":
        """A failed result saying ``reason``."""
        return cls(False, str(reason), 0.0, dict(timings or {}), obj_id)

    def __bool__(self) -> bool:
        return bool(self.success)

    def _checked_pose(self, name: str) -> np.ndarray:
        if not self.success or self._pose is None:
            raise FailedEstimateError(f"PoseResult.{name}: the estimate of object {self.obj_id!r} failed "
                                      f"({self.reason or 'no reason given'}); check `result.success` first")
        return self._pose

    @property
    def cam_from_obj(self) -> np.ndarray:
        """(4, 4) float64, mm."""
        return self._checked_pose("cam_from_obj")

    @property
    def R(self) -> np.ndarray:
        """(3, 3) float64 rotation of ``cam_from_obj``."""
        return self._checked_pose("R")[:3, :3].copy()

    @property
    def t(self) -> np.ndarray:
        """(3,) float64 translation, mm."""
        return self._checked_pose("t")[:3, 3].copy()

    @property
    def rvec(self) -> np.ndarray:
        """(3, 1) float64 Rodrigues vector (OpenCV's ``rvec``)."""
        return rvec_tvec_from_pose(self._checked_pose("rvec"))[0]

    @property
    def tvec(self) -> np.ndarray:
        """(3, 1) float64 translation, mm (OpenCV's ``tvec``)."""
        return rvec_tvec_from_pose(self._checked_pose("tvec"))[1]

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats, mm); the pose entries only on success."""
        d = {"obj_id": self.obj_id, "success": self.success, "reason": self.reason, "score": self.score,
             "timings_s": {k: round(v, 5) for k, v in self.timings.items()}}
        if self.success:
            d.update(R=self.R.tolist(), t_mm=self.t.tolist(), rvec=self.rvec.ravel().tolist(),
                     tvec_mm=self.tvec.ravel().tolist())
        return d
