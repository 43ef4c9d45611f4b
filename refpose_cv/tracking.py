"""Tracking one object through an image sequence: :class:`PoseTracker`.

The first frame comes from a full estimate (:class:`~refpose_cv.PoseEstimator`, from a box or a mask).
Every later frame starts from a constant-velocity prediction on SE(3),

    cam_from_obj_pred(t) = cam_from_obj(t-1) @ inv(cam_from_obj(t-2)) @ cam_from_obj(t-1),

i.e. the last frame-to-frame motion ``cam(t-1)_from_cam(t-2)``, expressed in the camera, applied once
more; it is then refined by a few cheap render-and-compare iterations (a small crop that grows for thin
silhouettes, DIS flow with sub-pixel correspondences, silhouette correspondences). When the render-and-compare
score stays below the lost threshold for ``lost_frames`` frames the track is lost: a full estimate around the
last projected box re-detects the object. Each frame says which of these happened (:attr:`TrackFrame.status`).

Frames and units follow :mod:`refpose_cv.geometry`: ``cam_from_obj``, mm, OpenCV camera.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, fields, replace
from typing import Iterable, Iterator, Literal, Optional

import cv2
import numpy as np

from .closing import Closing
from .config import EstimatorConfig, RefineParams
from .crop import ImageQuery
from .errors import ClosedError, InputError, InputTypeError
from .estimator import PoseEstimator, validate_image
from .pose_result import PoseResult
from .flow import FlowEstimator
from .geometry import make_pose, project_points, validate_K
from .mesh import Mesh
from .refine import RefineState, projected_bbox, refine_classical

__all__ = ["TrackerConfig", "TrackFrame", "PoseTracker", "predict_constant_velocity"]

log = logging.getLogger(__name__)

Status = Literal["init", "tracked", "redetected", "lost"]


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of :class:`PoseTracker` (the first frame and re-detections use the estimator's own config)."""

    refine_iterations: int = 2
    """[M] render-and-compare iterations per frame (the estimator uses 5 from a coarse pose; a frame's
    prediction is already close)."""
    crop_size: int = 128
    """Side of the refinement crop, pixels (the estimator: 256); the smallest one, see ``min_object_px``."""
    min_object_px: int = 48
    """The crop grows (in steps of 32 px, up to ``max_crop_size``) until the silhouette's width (the shorter side
    of the smallest rotated rectangle around the projected vertices) spans this many crop pixels (0: always
    ``crop_size``). The crop is square around the longer side, so a thin object would otherwise cover a thin
    band of it, too thin for flow once its rim is eroded."""
    max_crop_size: int = 256
    """Largest refinement crop, pixels."""
    refine_enlarge: float = 1.25
    """Crop side / projected box side."""
    flow_preset: Literal["ultrafast", "fast", "medium"] = "medium"
    """DIS preset of the per-frame refinement."""
    fb_threshold_px: float = 2.0
    """Forward-backward consistency threshold of the flow, crop pixels."""
    pnp_reproj_px: float = 2.0
    """RANSAC inlier threshold of PnP, crop pixels."""
    max_points: int = 600
    """Flow correspondences sampled for each PnP."""
    contour_weight: float = 1.0
    """Silhouette-to-edge correspondences as a multiple of the flow ones (0 disables)."""
    background: Literal["query", "mean", "black"] = "mean"
    """What the rendered reference is pasted on before flow (``refine._reference_on_background``): the query's mean
    colour around the object gives the rim contrast without the query's own clutter, which draws the flow to zero."""
    subpixel: bool = True
    """Sub-pixel flow correspondences (:attr:`~refpose_cv.config.RefineParams.subpixel`)."""
    converge_deg: float = 0.1
    """An iteration whose rotation update is below this (and translation below converge_rel) ends the frame."""
    converge_rel: float = 0.001
    """Translation update relative to the distance below which the frame's refinement stops."""
    lost_score: float = 0.2
    """Render-and-compare score (0..1) below which the track always counts as lost."""
    lost_ratio: float = 0.7
    """The track also counts as lost below this share of the reference score (the median score of the last
    ``reference_frames`` frames): scores differ much between objects, their sudden drops less."""
    lost_frames: int = 2
    """Consecutive frames below the lost threshold before the track counts as lost (1: the first such frame).
    Earlier ones are a dip (motion blur, a background edge crossing the rim): their pose is reported as tracked,
    without re-detection, and the next frame starts from the last good pose without velocity; a frame with no
    pose at all is always lost."""
    reference_frames: int = 10
    """Frames whose median score is the reference of ``lost_ratio``."""
    redetect: bool = True
    """Re-detect (a full estimate around the last projected box) when the track is lost."""
    velocity: float = 1.0
    """Share of the last frame-to-frame motion predicted for the next frame (0: no prediction, 1: constant velocity)."""
    seed: int = 0
    """Seed of RANSAC and point sampling (repeatable tracks)."""

    def __post_init__(self):
        if int(self.refine_iterations) < 1 or int(self.crop_size) < 32 or int(self.max_points) < 6:
            raise InputError("refine_iterations >= 1, crop_size >= 32 and max_points >= 6 expected, got "
                             f"{self.refine_iterations!r}, {self.crop_size!r}, {self.max_points!r}")
        if self.flow_preset not in ("ultrafast", "fast", "medium"):
            raise InputError(f"flow_preset: expected ultrafast|fast|medium, got {self.flow_preset!r}")
        if not 0.0 <= float(self.lost_score) <= 1.0 or not 0.0 <= float(self.lost_ratio) <= 1.0:
            raise InputError(f"lost_score / lost_ratio: expected values in [0, 1], got {self.lost_score!r}, "
                             f"{self.lost_ratio!r}")
        if int(self.min_object_px) < 0 or int(self.max_crop_size) < 32:
            raise InputError(f"min_object_px >= 0 and max_crop_size >= 32 expected, got {self.min_object_px!r}, "
                             f"{self.max_crop_size!r}")
        if int(self.lost_frames) < 1:
            raise InputError(f"lost_frames: expected a positive integer, got {self.lost_frames!r}")
        if int(self.reference_frames) < 1:
            raise InputError(f"reference_frames: expected a positive integer, got {self.reference_frames!r}")
        if not 0.0 <= float(self.velocity) <= 1.5:
            raise InputError(f"velocity: expected 0..1.5, got {self.velocity!r}")
        if self.refine_enlarge < 1.0 or self.contour_weight < 0:
            raise InputError("refine_enlarge >= 1 and contour_weight >= 0 expected")

    def with_(self, **changes) -> "TrackerConfig":
        """A copy with some fields changed (unknown names raise)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise InputError(f"unknown tracker configuration fields: {sorted(unknown)}")
        return replace(self, **changes)


@dataclass
class TrackFrame:
    """The tracker's answer for one frame.

    index : frame number (0 = the first frame given to :meth:`PoseTracker.start`).
    status : "init" (first frame, full estimate), "tracked" (refined from the prediction), "redetected"
        (the track was lost and a full estimate found the object again) or "lost" (nothing scored above
        ``lost_score``; the pose is the best attempt and the motion model is reset).
    result : PoseResult (R, t mm, score, timings); ``success`` is False only when no pose at all exists.
    seconds : wall time of this frame, s.
    """

    index: int
    status: Status
    result: PoseResult
    seconds: float

    @property
    def cam_from_obj(self) -> Optional[np.ndarray]:
        """(4, 4) float64 mm, or None when the frame has no pose."""
        return self.result.cam_from_obj if self.result.success else None

    def to_dict(self) -> dict:
        """JSON-ready record: frame, status, seconds and the pose fields of :meth:`PoseResult.to_dict`."""
        return dict(frame=self.index, status=self.status, seconds=round(self.seconds, 5), **self.result.to_dict())


def predict_constant_velocity(last: np.ndarray, prev: Optional[np.ndarray], *, share: float = 1.0) -> np.ndarray:
    """Constant-velocity prediction on SE(3): ``last @ inv(prev) @ last`` (``share`` = 1).

    Parameters
    ----------
    last, prev : (4, 4) float64 mm, ``cam_from_obj`` at t-1 and t-2 (``prev`` None: no motion known).
    share : fraction of the motion ``cam(t-1)_from_cam(t-2) = last @ inv(prev)`` applied (its rotation
        angle and translation scaled).

    Returns
    -------
    (4, 4) float64 mm, the predicted ``cam_from_obj`` at t.
    """
    if prev is None or share == 0.0:
        return last.copy()
    motion = last @ np.linalg.inv(prev)  # cam(t-1)_from_cam(t-2): the last step, in the camera frame
    if share != 1.0:
        rvec, _ = cv2.Rodrigues(motion[:3, :3])
        R, _ = cv2.Rodrigues(rvec * share)
        motion = make_pose(R, share * motion[:3, 3])
    return motion @ last


class PoseTracker(Closing):
    """Track one object of known mesh through frames of one camera.

    Parameters
    ----------
    source : a :class:`~refpose_cv.PoseEstimator` (shared, not closed by the tracker), or a Mesh / mesh
        path (an estimator is made with ``estimator_config`` and ``cache_dir``, and closed by :meth:`close`).
    config : TrackerConfig.
    obj_id : which of the estimator's objects (needed when it holds several).
    estimator_config, cache_dir, mesh_units : used only when ``source`` is a mesh.

    Use::

        with PoseTracker("obj.ply") as tracker:
            frame = tracker.start(images[0], K, bbox=[x, y, w, h])
            for image in images[1:]:
                frame = tracker.step(image, K)
    """

    def __init__(self, source, *, config: TrackerConfig = TrackerConfig(), obj_id=None,
                 estimator_config: EstimatorConfig = EstimatorConfig(box_mask="none"), cache_dir=None,
                 mesh_units: str = "mm"):
        if not isinstance(config, TrackerConfig):
            raise InputTypeError(f"config: expected TrackerConfig, got {type(config).__name__}")
        self.config = config
        # box_mask "none" by default: a re-detection's score is compared with the tracked pose's, which is
        # measured without a mask, and a score against an estimated (GrabCut) mask is not on the same scale.
        self._own = not isinstance(source, PoseEstimator)
        self.estimator = (PoseEstimator(source, config=estimator_config, cache_dir=cache_dir, mesh_units=mesh_units)
                          if self._own else source)
        self.obj_id = self.estimator._resolve_id(obj_id)
        self.mesh: Mesh = self.estimator.mesh(self.obj_id)
        self._flow = FlowEstimator(preset=config.flow_preset, fb_threshold_px=config.fb_threshold_px)
        self._params = RefineParams(size=config.crop_size, enlarge=config.refine_enlarge, reproj_px=config.pnp_reproj_px,
                                    max_points=config.max_points, converge_deg=config.converge_deg,
                                    converge_rel=config.converge_rel, contour_weight=config.contour_weight,
                                    background=config.background, subpixel=config.subpixel)
        self._rng = np.random.default_rng(config.seed)
        step = max(len(self.mesh.vertices) // 400, 1)
        self._outline_points = np.asarray(self.mesh.vertices[::step], dtype=np.float64)  # (<= ~400, 3) mm
        self._last: Optional[np.ndarray] = None
        self._prev: Optional[np.ndarray] = None
        self._scores: list = []  # scores of the last frames (the reference of lost_ratio)
        self._index = -1
        self._low = 0

    # -- lifetime --------------------------------------------------------------------------
    def close(self) -> None:
        """Close the estimator when the tracker made it. Safe to call twice."""
        if self._own and self.estimator is not None:
            self.estimator.close()
        self.estimator = None

    # -- tracking --------------------------------------------------------------------------
    def crop_size_at(self, cam_from_obj: np.ndarray, K: np.ndarray) -> int:
        """Side (px) of the refinement crop at ``cam_from_obj`` (4, 4) mm with camera ``K`` (3, 3): ``crop_size``,
        grown so that the silhouette's width spans ``min_object_px`` crop pixels (see :class:`TrackerConfig`)."""
        c = self.config
        if c.min_object_px <= 0:
            return int(c.crop_size)
        _, _, w, h = projected_bbox(self.mesh, cam_from_obj, K)
        # The silhouette's width: the shorter side of the smallest rotated rectangle around the projected vertices.
        uv = project_points(self._outline_points, cam_from_obj, K).astype(np.float32)
        width = min(cv2.minAreaRect(uv)[1])
        need = c.refine_enlarge * max(w, h) * c.min_object_px / max(width, 1.0)
        size = int(np.ceil(need / 32.0) * 32)
        return int(min(max(size, c.crop_size), max(c.max_crop_size, c.crop_size)))

    def _refine(self, image: np.ndarray, K: np.ndarray, start: np.ndarray) -> RefineState:
        """The one call of the refiner: a few cheap iterations from ``start``, with the agreement at the end."""
        params = replace(self._params, size=self.crop_size_at(start, K))
        return refine_classical(ImageQuery(image, K, None), RefineState(start), self.mesh, self.estimator.renderer,
                                self._flow, params, iterations=self.config.refine_iterations, rng=self._rng)

    def _estimate(self, image, K, bbox, mask) -> PoseResult:
        return self.estimator.estimate(image, K, bbox=bbox, mask=mask, obj_id=self.obj_id)

    def start(self, image_bgr: np.ndarray, K, *, bbox=None, mask=None) -> TrackFrame:
        """Begin a track on a frame with a full estimate from ``bbox`` [x, y, w, h] px or ``mask`` (H, W) bool.

        Parameters
        ----------
        image_bgr : (H, W, 3) uint8 BGR; K : (3, 3) camera matrix.

        Returns
        -------
        TrackFrame with status "init" (its ``result.success`` False when the estimate failed; :meth:`step`
        then re-detects around ``bbox``).
        """
        if self.estimator is None:
            raise ClosedError("PoseTracker: used after close()")
        t0 = time.perf_counter()
        res = self._estimate(image_bgr, K, bbox, mask)
        self._index = 0
        self._prev = None
        self._last = res.cam_from_obj if res.success else None
        self._scores = [res.score] if res.success else []
        self._low = 0  # consecutive frames scored below the lost threshold
        self._start_box = None if bbox is None else np.asarray(bbox, dtype=np.float64)
        return TrackFrame(0, "init", res, time.perf_counter() - t0)

    def _search_box(self, K: np.ndarray, shape: tuple) -> Optional[np.ndarray]:
        """Where to re-detect: the last pose's projected box, clipped to the image (or the first box)."""
        if self._last is None:
            return self._start_box
        x, y, w, h = projected_bbox(self.mesh, self._last, K)
        H, W = shape[:2]
        x0, y0 = max(x, 0.0), max(y, 0.0)
        x1, y1 = min(x + w, W - 1.0), min(y + h, H - 1.0)
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None  # the object has left the image
        return np.array([x0, y0, x1 - x0, y1 - y0])

    def step(self, image_bgr: np.ndarray, K) -> TrackFrame:
        """Track into the next frame.

        Parameters
        ----------
        image_bgr : (H, W, 3) uint8 BGR; K : (3, 3) camera matrix of this frame.

        Returns
        -------
        TrackFrame (status "tracked", "redetected" or "lost").
        """
        if self.estimator is None:
            raise ClosedError("PoseTracker: used after close()")
        if self._index < 0:
            raise InputError("PoseTracker.step: call start() with the first frame's box or mask first")
        t0 = time.perf_counter()
        image = validate_image(image_bgr, name="image_bgr")
        K = validate_K(K, image_size=image.shape[:2])
        self._index += 1
        c = self.config
        best = None  # (score, pose, status)
        if self._last is not None:
            pred = predict_constant_velocity(self._last, self._prev, share=c.velocity)
            state = self._refine(image, K, pred)
            if np.all(np.isfinite(state.cam_from_obj)) and state.cam_from_obj[2, 3] > 0:
                best = (state.agreement, state.cam_from_obj, "tracked")
        timings = {"refinement": time.perf_counter() - t0}
        self._low = self._low + 1 if best is None or self._is_lost(best[0]) else 0
        if self._low and (best is None or self._low >= c.lost_frames) and c.redetect:
            best = self._redetect(image, K, best, timings)
        return self._finish(best, timings, t0)

    def lost_threshold(self) -> float:
        """The score below which the current frame counts as lost (see ``lost_score`` and ``lost_ratio``)."""
        c = self.config
        ref = float(np.median(self._scores)) if self._scores else 0.0
        return max(c.lost_score, c.lost_ratio * ref)

    def _is_lost(self, score: float) -> bool:
        return score < self.lost_threshold()

    def _redetect(self, image, K, best, timings: dict):
        """A full estimate around the last projected box; kept when it scores better than the tracked pose."""
        t1 = time.perf_counter()
        box = self._search_box(K, image.shape)
        if box is not None:
            res = self._estimate(image, K, box, None)
            if res.success and (best is None or res.score > best[0]):
                best = (res.score, res.cam_from_obj, "redetected")
        timings["redetection"] = time.perf_counter() - t1
        log.info("frame %d: track lost, re-detection %s", self._index,
                 "found it" if best is not None and best[2] == "redetected" else "did not help")
        return best

    def _finish(self, best, timings: dict, t0: float) -> TrackFrame:
        """Update the motion model and wrap the frame's answer."""
        c = self.config
        if best is None:
            self._prev = None
            timings["total"] = time.perf_counter() - t0
            return TrackFrame(self._index, "lost", PoseResult.failure("no pose: the object was not found",
                                                                      timings=timings, obj_id=self.obj_id),
                              timings["total"])
        score, pose, status = best
        dip = self._is_lost(score) and self._low < c.lost_frames and status == "tracked"
        if self._is_lost(score) and not dip:
            status = "lost"
        elif status == "redetected":
            self._low = 0
        # Every frame's score joins the reference, so that it follows slow changes of appearance.
        self._scores = (self._scores + [score])[-c.reference_frames:]
        if dip:
            self._prev = None  # a short dip (blur, a passing edge): report the pose, go on from the last good one
        elif status == "tracked":
            self._prev, self._last = self._last, pose
        elif status == "redetected":
            self._prev, self._last = None, pose  # a new start: no velocity across the jump
        else:
            self._prev = None  # keep the last good pose to search around; forget the motion
        timings["total"] = time.perf_counter() - t0
        return TrackFrame(self._index, status, PoseResult.from_pose(pose, score=score, timings=timings, obj_id=self.obj_id),
                          timings["total"])

    def track(self, frames: Iterable[np.ndarray], K, *, bbox=None, mask=None) -> Iterator[TrackFrame]:
        """Track through ``frames`` (an iterable of (H, W, 3) uint8 BGR images, one camera ``K`` (3, 3)),
        starting on the first from ``bbox`` or ``mask``; yields one :class:`TrackFrame` per frame."""
        for i, image in enumerate(frames):
            yield self.start(image, K, bbox=bbox, mask=mask) if i == 0 else self.step(image, K)
