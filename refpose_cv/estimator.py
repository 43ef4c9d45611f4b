"""The public entry point: :class:`PoseEstimator` and its :class:`PoseResult`.

Typical use from an OpenCV program::

    from refpose_cv import PoseEstimator
    with PoseEstimator("obj.ply") as est:
        res = est.estimate(cv2.imread("frame.png"), K, bbox=[x, y, w, h])
        if res.success:
            cv2.drawFrameAxes(frame, K, None, res.rvec, res.tvec, 50)
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from typing import Optional, Union

import cv2
import numpy as np

from .coarse import coarse_pose, group_hypotheses, pose_from_candidate, rank_candidates
from .config import EstimatorConfig
from .crop import bbox_from_mask, crop_image, make_crop, validate_bbox
from .errors import DetectionError, ImageError, InputError, InputTypeError
from .flow import FlowEstimator
from .geometry import rvec_tvec_from_pose, validate_K
from .objects import CatalogEstimator
from .mesh import Mesh
from .refine import RefineState, refine_classical
from .render import Renderer
from .selection import QueryCrop, inplane_angles, make_selector
from .templates import TemplateBank, build_template_bank

__all__ = ["PoseEstimator", "PoseResult", "validate_image", "validate_query"]

log = logging.getLogger(__name__)

MeshLike = Union[Mesh, str, os.PathLike]


@dataclass
class PoseResult:
    """The estimate for one object in one image.

    success : bool; when False, ``reason`` says why and the pose fields are None.
    R : (3, 3) float64, rotation of ``cam_from_obj`` (OpenCV camera frame).
    t : (3,) float64, translation in mm.
    rvec, tvec : (3, 1) float64, OpenCV's Rodrigues vector and translation (mm).
    cam_from_obj : (4, 4) float64.
    score : float in [0, 1], render-and-compare agreement (higher is better).
    timings : dict stage -> seconds (templates, selection, warping_pnp, refinement, total).
    obj_id : the object's id or label.
    coarse_cam_from_obj : (4, 4) float64, the winning hypothesis' P0 before refinement.
    """

    success: bool
    reason: str = ""
    R: Optional[np.ndarray] = None
    t: Optional[np.ndarray] = None
    rvec: Optional[np.ndarray] = None
    tvec: Optional[np.ndarray] = None
    cam_from_obj: Optional[np.ndarray] = None
    score: float = 0.0
    timings: dict = field(default_factory=dict)
    obj_id: object = None
    coarse_cam_from_obj: Optional[np.ndarray] = None

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats, mm)."""
        d = {"obj_id": self.obj_id, "success": self.success, "reason": self.reason, "score": self.score,
             "timings_s": {k: round(v, 5) for k, v in self.timings.items()}}
        if self.success:
            d.update(R=self.R.tolist(), t_mm=self.t.tolist(), rvec=self.rvec.ravel().tolist(),
                     tvec_mm=self.tvec.ravel().tolist())
        return d


def validate_image(image, *, name: str = "image") -> np.ndarray:
    """Return a uint8 (H, W, 3) BGR image; gray (H, W) is expanded, BGRA dropped to BGR."""
    if not isinstance(image, np.ndarray):
        raise InputTypeError(f"{name}: expected a numpy array (as cv2.imread returns), got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ImageError(f"{name}: expected dtype uint8 (BGR, 0..255), got {image.dtype}")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = np.ascontiguousarray(image[..., :3])
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f"{name}: expected shape (H, W, 3) BGR or (H, W) gray, got {image.shape}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise ImageError(f"{name}: image of {image.shape[1]}x{image.shape[0]} px is too small")
    return image


def validate_query(image_bgr, K, bbox, mask) -> tuple:
    """Checked (image (H, W, 3) uint8, K (3, 3), bbox (4,), mask (H, W) bool or None); errors name the argument."""
    image = validate_image(image_bgr, name="image_bgr")
    H, W = image.shape[:2]
    K = validate_K(K, image_size=(H, W))
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (H, W):
            raise DetectionError(f"mask: expected shape {(H, W)} like the image, got {mask.shape}")
        mask = mask.astype(bool)
        if not mask.any():
            raise DetectionError("mask: the mask is empty")
    if bbox is None:
        if mask is None:
            raise DetectionError("bbox: give a detection box [x, y, w, h] or a mask")
        bbox = bbox_from_mask(mask)
    return image, K, validate_bbox(bbox, (H, W)), mask


class PoseEstimator(CatalogEstimator):
    """RefPose pipeline for one or several meshes.

    Parameters
    ----------
    meshes : a Mesh, a mesh path, or a dict ``obj_id -> Mesh | path``.
    config : EstimatorConfig.
    cache_dir : template cache folder (default: the user's cache dir); ``use_cache=False`` disables it.
    mesh_units : units of mesh files given by path ("mm" default, "cm", "m").
    renderer : an existing Renderer to share; otherwise one is created and owned.
    learned_refiner : a :class:`~refpose_cv.refine_learned.LearnedRefiner` to use when ``config.refiner`` is
        "learned" or "hybrid" (e.g. an ablation's networks); otherwise the shipped networks are opened.
    """

    def __init__(self, meshes, *, config: EstimatorConfig = EstimatorConfig(), cache_dir=None,
                 use_cache: bool = True, mesh_units: str = "mm", renderer: Optional[Renderer] = None,
                 learned_refiner=None):
        if not isinstance(config, EstimatorConfig):
            raise InputTypeError(f"config: expected EstimatorConfig, got {type(config).__name__}")
        self.config = config
        self._init_catalog(meshes, mesh_units=mesh_units, renderer=renderer)
        self._banks: dict = {}
        self._cache_dir = cache_dir
        self._use_cache = use_cache
        self._selector = make_selector(config.selector)
        self._flow = FlowEstimator(preset=config.flow_preset, fb_threshold_px=config.fb_threshold_px)
        self._flow_fast = FlowEstimator(preset=config.hypothesis_flow_preset, fb_threshold_px=config.fb_threshold_px)
        self._learned = learned_refiner  # the learned refiner's ONNX sessions (a missing model fails here)
        if config.refiner != "classical" and self._learned is None:
            from .refine_learned import LearnedRefiner

            self._learned = LearnedRefiner()

    def close(self) -> None:
        """Free the GL context (when owned) and the learned refiner's sessions. Safe to call twice."""
        if self._learned is not None:
            self._learned.close()
            self._learned = None
        super().close()

    def template_bank(self, obj_id=None) -> TemplateBank:
        """The template bank of ``obj_id``, built (or read from the cache) on first use."""
        key = self._resolve_id(obj_id)
        bank = self._banks.get(key)
        if bank is None:
            c = self.config
            bank = build_template_bank(self.mesh(key), self._renderer, self._selector, n_templates=c.n_templates,
                                       size=c.crop_size, enlarge=c.crop_enlarge, cache_dir=self._cache_dir,
                                       use_cache=self._use_cache)
            self._banks[key] = bank
        return bank

    def _refine_hypotheses(self, image, K, mask, mesh, starts: list, rng) -> tuple:
        """Refine every hypothesis a little, keep the best by render-and-compare, finish it (M in all).

        Returns (index of the winning start, its RefineState).
        """
        c = self.config
        kw = dict(size=c.crop_size, enlarge=c.refine_enlarge, reproj_px=c.pnp_reproj_px,
                  max_points=c.max_pnp_points, converge_deg=c.converge_deg, converge_rel=c.converge_rel,
                  contour_weight=c.contour_weight if mask is not None else c.contour_weight_box,
                  background=c.reference_background if c.reference_background != "auto"
                  else ("mean" if mask is not None else "query"), rng=rng)
        several = len(starts) > 1
        first = min(c.hypothesis_iterations, c.refine_iterations) if several else c.refine_iterations
        flow = self._flow_fast if several else self._flow
        states = [self._refine(image, K, mask, RefineState(p), mesh, flow, first, kw) for p in starts]
        best_i = int(np.argmax([s.agreement for s in states]))
        best = states[best_i]
        rest = c.refine_iterations - best.iterations
        if rest > 0 and not best.converged:
            best = self._refine(image, K, mask, best, mesh, self._flow, rest, kw)
        return best_i, best

    def _refine(self, image, K, mask, state, mesh, flow, iterations, kw) -> RefineState:
        """The configured refiner (``config.refiner``) from ``state``."""
        if self.config.refiner == "classical":
            return refine_classical(image, K, mask, state, mesh, self._renderer, flow, iterations=iterations, **kw)
        from .refine_learned import LearnedRefineParams, RefineTarget, refine_learned

        params = LearnedRefineParams(mode=self.config.refiner, iterations=iterations,
                                     converge_deg=kw["converge_deg"], converge_rel=kw["converge_rel"])
        return refine_learned(RefineTarget(image, K, mask, mesh), state, self._renderer, self._learned, params,
                              rng=kw["rng"])

    def refine(self, image_bgr: np.ndarray, K, cam_from_obj, *, bbox=None, mask=None, obj_id=None) -> PoseResult:
        """Refine a given pose with the configured refiner (M = ``config.refine_iterations``), no coarse stage.

        ``cam_from_obj`` : (4, 4) float mm, the starting pose; other arguments as :meth:`estimate` (the box
        defaults to the projection of the object at the start). Timings: ``refinement`` and ``total``.
        """
        if self._renderer is None:
            raise InputError("PoseEstimator: used after close()")
        key = self._resolve_id(obj_id)
        mesh = self.mesh(key)  # loaded once per object, not timed
        t0 = time.perf_counter()
        start = np.asarray(cam_from_obj, dtype=np.float64)
        if bbox is None and mask is None:
            from .refine import projected_bbox

            bbox = projected_bbox(mesh, start, validate_K(K))
        image, K, _, mask = validate_query(image_bgr, K, bbox, mask)
        _, best = self._refine_hypotheses(image, K, mask, mesh, [start], np.random.default_rng(self.config.seed))
        timings = {"refinement": time.perf_counter() - t0}
        if self._learned is not None:
            timings.update(self._learned.pop_timings())
        timings["total"] = timings["refinement"]
        pose = best.cam_from_obj
        if not np.all(np.isfinite(pose)) or pose[2, 3] <= 0:
            return PoseResult(False, "refinement gave no valid pose", timings=timings, obj_id=key)
        rvec, tvec = rvec_tvec_from_pose(pose)
        return PoseResult(True, "", pose[:3, :3].copy(), pose[:3, 3].copy(), rvec, tvec, pose, float(best.agreement),
                          timings, key, start)

    # -- estimation ------------------------------------------------------------------------
    def estimate(self, image_bgr: np.ndarray, K, *, bbox=None, mask=None, obj_id=None) -> PoseResult:
        """Estimate the 6D pose of one object.

        Parameters
        ----------
        image_bgr : (H, W, 3) uint8 BGR (or (H, W) gray), as ``cv2.imread`` returns.
        K : (3, 3) camera matrix of the image.
        bbox : [x, y, w, h] detection box in pixels (BOP convention); derived from ``mask`` if omitted.
        mask : (H, W) bool/uint8 visible mask of the object (optional, improves selection and scoring).
        obj_id : which object (needed when the estimator holds several).

        Returns
        -------
        PoseResult; on failure ``success`` is False and ``reason`` says why. Bad input raises
        a ValueError/TypeError subclass naming the argument.
        """
        if self._renderer is None:
            raise InputError("PoseEstimator: used after close()")
        t_start = time.perf_counter()
        image, K, bbox, mask = validate_query(image_bgr, K, bbox, mask)
        key = self._resolve_id(obj_id)
        timings = {}

        t0 = time.perf_counter()
        mesh = self.mesh(key)  # loading and template building happen once per object
        bank = self.template_bank(key)
        timings["templates"] = time.perf_counter() - t0

        c = self.config
        rng = np.random.default_rng(c.seed)
        crop = make_crop(bbox, K, size=c.crop_size, enlarge=c.crop_enlarge)
        q_rgb = crop_image(image, crop)
        q_mask = None if mask is None else crop_image(mask, crop, interpolation=cv2.INTER_NEAREST)

        t0 = time.perf_counter()
        angles = inplane_angles(c.n_inplane)
        scores = self._selector.score(QueryCrop(q_rgb, q_mask), bank.features, angles)
        ranked = rank_candidates(scores, angles, bank)
        groups = group_hypotheses(ranked, hypotheses=c.hypotheses, k=c.k, separation_deg=c.hypothesis_separation_deg,
                                  neighbour_deg=c.neighbour_deg)
        timings["selection"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        starts = []
        for group in groups:
            co = coarse_pose(q_rgb, q_mask, crop.K, group, bank, mesh, self._renderer, self._flow_fast,
                             reproj_px=c.pnp_reproj_px, max_points=c.max_pnp_points, rng=rng)
            pose0 = co.pnp.cam_from_obj if co.pnp.success else pose_from_candidate(group[0], bank, mesh, crop.K)
            starts.append(pose0)
        timings["warping_pnp"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        best_i, best = self._refine_hypotheses(image, K, mask, mesh, starts, rng)
        timings["refinement"] = time.perf_counter() - t0
        if self._learned is not None:
            timings.update(self._learned.pop_timings())
        timings["total"] = time.perf_counter() - t_start

        pose = best.cam_from_obj
        if not np.all(np.isfinite(pose)) or pose[2, 3] <= 0:
            return PoseResult(False, "no hypothesis gave a valid pose", timings=timings, obj_id=key)
        rvec, tvec = rvec_tvec_from_pose(pose)
        return PoseResult(True, "", pose[:3, :3].copy(), pose[:3, 3].copy(), rvec, tvec, pose, float(best.agreement),
                          timings, key, starts[best_i])
