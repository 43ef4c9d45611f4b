"""The public entry point: :class:`PoseEstimator` and its :class:`PoseResult`.

Typical use from an OpenCV program::

    from refpose_cv import PoseEstimator
    with PoseEstimator("obj.ply") as est:
        res = est.estimate(cv2.imread("frame.png"), K, bbox=[x, y, w, h])
        if res.success:
            cv2.drawFrameAxes(frame, K, None, res.rvec, res.tvec, 50)
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import logging
import time
from typing import Optional

import cv2
import numpy as np

from .appearance import pose_appearance
from .blas import BlasThreads, limited_blas
from .box_depth import bound_depth_by_box
from .constants import MAX_BOX_TO_IMAGE
from .coarse import coarse_poses, group_hypotheses, keep_seeds, pose_from_candidate, rank_candidates, seed_pose
from .config import CoarseParams, EstimatorConfig
from .crop import Crop, ImageQuery, bbox_from_mask, crop_image, make_crop, validate_bbox
from .errors import DetectionError, ImageError, InputTypeError
from .flow import FlowEstimator
from .keypoints import TemplateKeypointCollector, box_region, cached_template_keypoints, keypoint_hypotheses
from .geometry import validate_K, validate_pose
from .objects import CatalogEstimator
from .parallel import ConcurrentFlow, WorkerPool
from .plausibility import pose_implausibility
from .mesh import Mesh
from .pose_result import PoseResult
from .refine import RefineState, first_step, projected_bbox, query_light_at, refine_classical
from .render import Renderer, RenderReuse
from .selection import QueryCrop, inplane_angles, selector_from_config
from .resolution import RESOLUTION_LEVELS, nearest_level, upsampling_factor
from .templates import TemplateBank, build_template_bank, level_features

__all__ = ["PoseEstimator", "PoseResult", "validate_image", "validate_query"]

log = logging.getLogger(__name__)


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


def _validate_mask(mask, image_size: tuple) -> np.ndarray:
    """(H, W) bool of a bool/integer/float mask; NaN or a non-numeric mask raises, naming ``mask``."""
    try:
        mask = np.asarray(mask)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"mask: expected an (H, W) bool/uint8 array, got {type(mask).__name__}") from exc
    if mask.dtype.kind not in "biuf":
        raise InputTypeError(f"mask: expected an (H, W) bool, integer or float array, got dtype {mask.dtype}")
    if mask.shape != tuple(image_size):
        raise DetectionError(f"mask: expected shape {tuple(image_size)} like the image, got {mask.shape}")
    if mask.dtype.kind == "f" and not np.all(np.isfinite(mask)):
        raise DetectionError("mask: contains NaN or infinite values; expected 0/1 (or bool)")
    mask = mask.astype(bool)
    if not mask.any():
        raise DetectionError("mask: the mask is empty")
    return mask


def _check_box_against(bbox: np.ndarray, image_size: tuple, mask) -> None:
    """Reject a box far larger than the image, and a mask with no pixel inside its box."""
    H, W = image_size
    x, y, w, h = bbox
    if w > MAX_BOX_TO_IMAGE * W or h > MAX_BOX_TO_IMAGE * H:
        raise DetectionError(
            f"bbox: the box is {w:g} x {h:g} px, over {MAX_BOX_TO_IMAGE:g} x the {W}x{H} image; "
            "expected [x, y, w, h] in this image's pixels"
        )
    if mask is not None:
        x0, y0 = max(int(np.floor(x)), 0), max(int(np.floor(y)), 0)
        x1, y1 = min(int(np.ceil(x + w)), W), min(int(np.ceil(y + h)), H)
        if x1 <= x0 or y1 <= y0 or not mask[y0:y1, x0:x1].any():
            raise DetectionError(f"mask: no pixel of the mask lies inside bbox [{x:g}, {y:g}, {w:g}, {h:g}]")


def validate_query(image_bgr, K, bbox, mask) -> tuple:
    """Checked (image (H, W, 3) uint8, K (3, 3), bbox (4,), mask (H, W) bool or None); errors name the argument.

    Besides shapes and types: K's focal lengths must be plausible for the image (see
    :func:`~refpose_cv.geometry.validate_K`), the box at most ``MAX_BOX_TO_IMAGE`` times the image in
    each side, a float mask free of NaN, and a mask given with a box must have pixels inside it.
    """
    image = validate_image(image_bgr, name="image_bgr")
    H, W = image.shape[:2]
    K = validate_K(K, image_size=(H, W))
    if mask is not None:
        mask = _validate_mask(mask, (H, W))
    if bbox is None:
        if mask is None:
            raise DetectionError("bbox: give a detection box [x, y, w, h] or a mask")
        bbox = bbox_from_mask(mask)
    bbox = validate_bbox(bbox, (H, W))
    _check_box_against(bbox, (H, W), mask)
    return image, K, bbox, mask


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
        self._levels: dict = {}  # mesh hash -> {level: selector features} of resolution_select, made on first use
        self._keypoints: dict = {}  # obj id -> TemplateKeypoints, extracted on first use (keypoint_hypotheses > 0)
        self._collected: dict = {}  # obj id -> TemplateKeypoints taken from the bank's renders, until first used
        self._cache_dir = cache_dir
        self._use_cache = use_cache
        self._selector = selector_from_config(config)
        fb = config.fb_threshold_px
        self._flow_fast = FlowEstimator(preset=config.hypothesis_flow_preset, fb_threshold_px=fb)
        self._flow_dis = FlowEstimator(preset=config.flow_preset, fb_threshold_px=fb)
        # Flow method per stage (issue 9 item 4): warping the templates, and refining the winner.
        self._flow_warp = self._flow_fast if config.flow_method_warp == "dis" else FlowEstimator(
            preset=config.hypothesis_flow_preset, fb_threshold_px=fb, method=config.flow_method_warp)
        self._flow = self._flow_dis if config.flow_method_refine == "dis" else FlowEstimator(
            preset=config.flow_preset, fb_threshold_px=fb, method=config.flow_method_refine)
        self._pool = WorkerPool(config.workers) if config.workers > 1 else None  # threads over the hypotheses
        self._blas = BlasThreads.find() if config.blas_threads > 0 else None  # numpy's BLAS threads per call
        if self._pool is not None:  # refinement's flow checks compute their two directions at once (warping: plain)
            wrapped = {id(f): ConcurrentFlow(f, self._pool) for f in (self._flow_fast, self._flow_dis, self._flow)}
            self._flow_fast, self._flow_dis, self._flow = (wrapped[id(f)] for f in (self._flow_fast, self._flow_dis,
                                                                                    self._flow))
        self._scanner = None  # whole-image LINE-2D box proposals, made on the first estimate without a detection
        self._learned = learned_refiner  # the learned refiner's ONNX sessions (a missing model fails here)
        self._final_encoder = self._own_encoder = None  # final_encoder_weight's encoder (the selector's if it has one)
        self._verifier = None  # final_verifier's HeadVerifier, opened on first use
        self._segmenter = None  # box_mask "learned"/"learned_grabcut": the BoxSegmenter, opened on first use
        if config.refiner != "classical" and self._learned is None:
            from .refine_learned import LearnedRefiner

            self._learned = LearnedRefiner()
        self._models_of = None  # the estimator that holds the verifier and encoder opened on first use (None: this)
        self._masked = self._twin(config.mask_config()) if config.mask_preset else None  # queries with a mask

    def _twin(self, config: EstimatorConfig) -> "PoseEstimator":
        """This estimator under ``config`` (``mask_preset``'s per-query fields set): a view that shares its
        renderer, selector, flows, worker threads, template banks and the models opened on first use (only this
        estimator closes them)."""
        twin = copy.copy(self)
        twin.config, twin._masked, twin._models_of = config, None, self
        return twin

    def close(self) -> None:
        """Free the GL context (when owned), the selector's and the learned refiner's sessions. Safe to call twice."""
        if hasattr(self._selector, "close"):
            self._selector.close()
        if self._verifier is not None:
            self._verifier.close()
            self._verifier = None
        if self._segmenter is not None:
            self._segmenter.close()
            self._segmenter = None
        if self._own_encoder is not None:
            self._own_encoder.close()
            self._own_encoder = self._final_encoder = None
        if self._learned is not None:
            self._learned.close()
            self._learned = None
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        super().close()

    def template_bank(self, obj_id=None) -> TemplateBank:
        """The template bank of ``obj_id``, built (or read from the cache) on first use."""
        key = self._resolve_id(obj_id)
        bank = self._banks.get(key)
        if bank is None:
            # The template keypoints come from the renders the bank is built from (none when it is read from the
            # cache), extracted on OpenCV's thread count while the next templates render (the same keypoints).
            collector = None
            if self.config.keypoint_hypotheses > 0 and key not in self._keypoints:
                collector = TemplateKeypointCollector(self.config.keypoint_params().descriptor,
                                                      threads=max(1, cv2.getNumThreads()))
            with collector if collector is not None else contextlib.nullcontext():
                bank = build_template_bank(self.mesh(key), self._renderer, self._selector,
                                           self.config.template_params(), cache_dir=self._cache_dir,
                                           use_cache=self._use_cache, on_render=collector)
                self._banks[key] = bank
                if collector is not None and not bank.from_cache:
                    self._collected[key] = collector.result(bank, self.mesh(key))
        return bank

    def prepare(self, obj_id=None) -> TemplateBank:
        """Build (or read from the cache) everything an estimate of ``obj_id`` reads on first use: its template
        bank and, with ``keypoint_hypotheses`` > 0, its template keypoints, both written to the cache
        (``refpose templates`` pre-builds a cache this way). Returns the bank."""
        key = self._resolve_id(obj_id)
        with limited_blas(self._blas, self.config.blas_threads):
            bank = self.template_bank(key)
            if self.config.keypoint_hypotheses > 0 and key not in self._keypoints:
                self._keypoints[key] = cached_template_keypoints(
                    bank, self.mesh(key), self._renderer, descriptor=self.config.keypoint_params().descriptor,
                    cache_dir=self._cache_dir, use_cache=self._use_cache, collected=self._collected.pop(key, None))
        return bank

    def _level_features(self, bank: TemplateBank, mesh: Mesh, s: float) -> dict:
        """The bank's selector features at the resolution level nearest to the crop's upsampling ``s``
        (resolution matching, :mod:`refpose_cv.resolution`); all levels are made on the first call for a mesh."""
        levels = self._levels.get(mesh.content_hash)
        if levels is None:
            levels = self._levels[mesh.content_hash] = level_features(
                bank, mesh, self._renderer, self._selector, self.config.template_params(), RESOLUTION_LEVELS,
                cache_dir=self._cache_dir, use_cache=self._use_cache)
        return levels[nearest_level(s)]

    def _select(self, q_crop: ImageQuery, bank: TemplateBank, params: CoarseParams, trace: Optional[dict],
                mesh: Optional[Mesh] = None) -> list:
        """Groups of candidates (one per hypothesis, at most k each) for the query crop, best first. ``mesh``: the
        bank's mesh, which ``resolution_select`` needs to render its levels (without it, the sharp bank scores)."""
        angles = inplane_angles(params.n_inplane)
        features = self._level_features(bank, mesh, q_crop.upsampling) \
            if self.config.resolution_select and mesh is not None else bank.features
        scores = self._selector.score(QueryCrop(q_crop.image, q_crop.mask), features, angles)
        ranked = rank_candidates(scores, angles, bank, limit=params.candidate_limit)
        # hypothesis_seeds: more seeds than hypotheses, the verifier keeps the best (_kept_seeds)
        groups = group_hypotheses(ranked, hypotheses=max(params.hypotheses, self.config.hypothesis_seeds), k=params.k,
                                  separation_deg=params.separation_deg, neighbour_deg=params.neighbour_deg)
        if trace is not None:
            trace.update(crop_K=q_crop.K, ranked_R=np.stack([r.R for r in ranked[:16]]),
                         seeds_R=np.stack([g[0].R for g in groups]))
        return groups

    def _coarse_starts(self, q_crop: ImageQuery, groups: list, bank: TemplateBank, mesh: Mesh,
                       params: CoarseParams, rng) -> list:
        """P0 (4, 4) of every hypothesis; where PnP fails, the seed candidate's rough pose. With
        ``hypothesis_k_rest`` every group but the first warps only its first candidates."""
        rest = self.config.hypothesis_k_rest
        warped = [g if i == 0 or rest <= 0 else g[:rest] for i, g in enumerate(groups)]
        results = coarse_poses(q_crop, warped, bank, mesh, self._renderer, self._flow_warp, params, rng=rng,
                               pool=self._pool)
        return [co.pnp.cam_from_obj if co.pnp.success else pose_from_candidate(group[0], bank, mesh, q_crop.K)
                for co, group in zip(results, groups)]

    def _kept_seeds(self, query: ImageQuery, bbox: np.ndarray, mesh: Mesh, groups: list, poses: list,
                    trace: Optional[dict]) -> list:
        """Indices of the ``hypotheses`` groups kept of the ``hypothesis_seeds`` ones: each seed's pose ``poses``
        (4, 4) mm rendered in the query crop and scored by the verifier (:func:`~refpose_cv.coarse.keep_seeds`).
        The trace's ``seeds_R`` become the kept seeds'; ``seed_pool`` receives every seed's rotation, logit,
        selector score and whether it was kept."""
        c = self.config
        logits = self._verifier_model().score(query.image, query.K, query.mask, bbox, mesh, self._renderer, poses)
        scores = np.array([g[0].score for g in groups])
        kept = keep_seeds(logits, scores, hypotheses=c.hypotheses, keep_first=c.hypothesis_seed_keep,
                          prior_weight=c.hypothesis_seed_prior_weight)
        if trace is not None:
            trace.update(seeds_R=np.stack([groups[i][0].R for i in kept]),
                         seed_pool=dict(R=np.stack([g[0].R for g in groups]), logit=logits, score=scores,
                                        kept=np.isin(np.arange(len(groups)), kept)))
        return kept

    def _keypoint_starts(self, q_crop: ImageQuery, region: np.ndarray, key, rng, timings: dict) -> list:
        """P0 (4, 4) of the keypoint hypotheses (:mod:`refpose_cv.keypoints`) found in ``region`` (S, S) bool
        of the crop. The templates' keypoints are extracted (or read from the cache) on first use and counted
        in ``timings["templates"]``; the query's matching and PnP in ``timings["keypoints"]``."""
        params = self.config.keypoint_params()
        t0 = time.perf_counter()
        tk = self._keypoints.get(key)
        if tk is None:
            self.prepare(key)
            tk = self._keypoints[key]
            timings["templates"] = timings.get("templates", 0.0) + time.perf_counter() - t0
        t0 = time.perf_counter()
        found = keypoint_hypotheses(q_crop, region, tk, params, rng=rng)
        timings["keypoints"] = time.perf_counter() - t0
        return [h.cam_from_obj for h in found]

    def _refine_hypotheses(self, query: ImageQuery, mesh: Mesh, starts: list, rng, trace: Optional[dict] = None,
                           estimated_mask: bool = False, box: Optional[np.ndarray] = None,
                           crop_box: Optional[np.ndarray] = None) -> tuple:
        """Refine every hypothesis a little, keep the best by render-and-compare, finish it (M in all).

        Returns (index of the winning start, its RefineState); ``trace`` (optional) receives each
        hypothesis' pose and agreement after the first iterations. ``box`` [x, y, w, h]: the detection box of
        a query without a given mask (the box-only evidence of ``mask_iterate`` / ``final_encoder_weight``);
        ``crop_box`` [x, y, w, h]: the box the query crop was made around (``final_verifier``).
        """
        c = self.config
        params = c.refine_params(with_mask=query.mask is not None)
        if estimated_mask:  # the mask of box_mask is an estimate: its contour weighs less than a given mask's
            params = c.estimated_mask_refine_params()
        if params.query_light and c.refine_light_scope == "query":  # one light for every refinement of this query
            query = dataclasses.replace(query, light=query_light_at(query, starts[0], mesh, self._renderer, params))
        first_query = query
        several = len(starts) > 1
        first = min(c.hypothesis_iterations, c.refine_iterations) if several else c.refine_iterations
        # hypothesis_keep_score="verifier": the verifier's view made before the pruning, which ranks by it too
        early = (self._query_verifier(query, mesh, crop_box) if several and c.hypothesis_keep_score == "verifier"
                 and c.final_verifier != "none" else None)
        if several:  # hypothesis_prune_margin: only the starts ``kept`` are compared (and pruned ones stay in the trace)
            everyone, kept = self._pruned_first(query, mesh, starts, c.hypothesis_refine_params(params), first, rng,
                                                early)
            states = [everyone[i] for i in kept]
        else:
            everyone, kept = [self._finish(query, RefineState(starts[0]), mesh, params, first, rng)], [0]
            states = everyone
        scores = [s.agreement for s in states]
        if box is not None and several and (c.mask_iterate != "none" or c.final_encoder_weight > 0):
            query, states, scores, params = self._box_evidence(query, mesh, states, box, params, rng)
        if c.appearance_weight > 0 and several:
            # Texture agreement tells apart hypotheses whose outlines coincide (refpose_cv.appearance).
            scores = [a + c.appearance_weight * pose_appearance(
                query.image, query.K, query.mask, mesh, self._renderer, s.cam_from_obj,
                projected_bbox(mesh, s.cam_from_obj, query.K)) for a, s in zip(scores, states)]
        # The verifier's view of this query (crop encoded once, each pose scored once), for the choice and flips.
        verify = early if early is not None and query is first_query else (
            self._query_verifier(query, mesh, crop_box) if c.final_verifier != "none" and several else None)
        if verify is not None:
            scores = self._verified(verify, states, scores, trace)
            if trace is not None:  # every pose it will score (hypotheses, flip candidates): verifier v2's data
                trace["verifier_query"] = verify
        best_i = int(np.argmax(scores))
        if trace is not None:
            trace["hypotheses"] = [(s.cam_from_obj.copy(), float(s.agreement)) for s in everyone]
            trace["pruned"] = ~np.isin(np.arange(len(everyone)), kept)
        best = states[best_i]
        if c.flip_measure != "none" and several:
            feats = self._flip_features(query, mesh, states[best_i], crop_box, estimated_mask)
            # The flip check (and the recheck) renders each family on one crop, then its encoder term the same poses
            # on the same crop: those are given back, not drawn again (RenderReuse).
            reuse = RenderReuse(self._renderer)
            extra = self._flip_extra(verify, feats, (query, mesh, reuse))  # the flip check's and the recheck's
            best_i, best = self._flip_check(query, mesh, states, scores, trace, extra, reuse)
        rest = c.refine_iterations - best.iterations
        if rest > 0 and not best.converged:
            best = self._finish(query, best, mesh, params, rest, rng)
        if c.flip_measure != "none" and c.flip_recheck and several:
            best = self._flip_recheck(query, mesh, best, params, rng, trace, extra, feats, renderer=reuse)
        return kept[best_i], best

    def _pruned_first(self, query: ImageQuery, mesh: Mesh, starts: list, params, iterations: int, rng,
                      verify=None) -> tuple:
        """(RefineState of every start after its first ``iterations``, indices of the starts still compared).

        With ``hypothesis_prune_margin`` or ``hypothesis_keep`` (and ``iterations`` >= 2) every start gets one
        iteration first; those :func:`kept_hypotheses` drops stop there (pruned), the others get the rest
        (a start that converged or whose PnP failed stops as it would have in one run). Without it, every start is
        kept and refined as :meth:`_first_iterations` does. ``verify`` (``hypothesis_keep_score="verifier"``): the
        query's verifier; the pruning then ranks agreement + ``final_verifier_weight`` x its logit, as the final
        choice does."""
        margin, keep = self.config.hypothesis_prune_margin, self.config.hypothesis_keep
        if (margin <= 0 and keep <= 0) or iterations < 2:
            return self._first_iterations(query, mesh, starts, params, iterations, rng), list(range(len(starts)))
        states = self._first_iterations(query, mesh, starts, params, 1, rng)
        ranked = [s.agreement for s in states]
        if verify is not None:
            ranked = self._verified(verify, states, ranked, None)
        kept = kept_hypotheses(ranked, margin, keep)
        for i in kept:  # continues from the measuring render of the first iteration (RefineState.view)
            if states[i].iterations == 1 and not states[i].converged:
                states[i] = self._refine(query, states[i], mesh, self._flow_fast, params, iterations - 1, rng)
        return states, kept

    def _first_iterations(self, query: ImageQuery, mesh: Mesh, starts: list, params, iterations: int, rng) -> list:
        """The RefineState of every start after its first ``iterations``; with worker threads (classical refiner)
        the same states as one after the other. With ``hypothesis_rng="own"`` each start draws from its own stream
        (seeded from ``rng`` in order) and the threads refine them at once; with one shared stream they compute
        each start's first view and flow ahead of the serial chain."""
        pool = self._pool if self.config.refiner == "classical" else None
        if self.config.hypothesis_rng == "shared":
            if pool is None:
                return [self._refine(query, RefineState(p), mesh, self._flow_fast, params, iterations, rng)
                        for p in starts]
            # One stream: the chain stays serial, but each start's first view, flow and silhouette (no random draw)
            # are computed ahead in the pool threads.
            ahead = [pool.ahead(lambda p=p: first_step(query, p, mesh, self._renderer, pool.flow(self._flow_fast),
                                                       params)) for p in starts]
            return [refine_classical(query, RefineState(p), mesh, self._renderer, self._flow_fast, params,
                                     iterations=iterations, rng=rng, first=a.result()) for p, a in zip(starts, ahead)]
        rngs = [np.random.default_rng(int(s)) for s in rng.integers(1 << 62, size=len(starts))]
        if pool is None:
            return [self._refine(query, RefineState(p), mesh, self._flow_fast, params, iterations, r)
                    for p, r in zip(starts, rngs)]
        return pool.map(lambda job: refine_classical(query, RefineState(job[0]), mesh, self._renderer,
                                                     pool.flow(self._flow_fast), params, iterations=iterations,
                                                     rng=job[1]), zip(starts, rngs))

    def _box_evidence(self, query: ImageQuery, mesh: Mesh, states: list, box: np.ndarray, params, rng) -> tuple:
        """Box-only evidence (:mod:`refpose_cv.box_evidence`) after the hypotheses' first iterations: the mask
        estimated again from the best one's silhouette (``mask_iterate``; the hypotheses' agreement measured
        again on it) and the encoder similarity (``final_encoder_weight``). Returns (query, states, scores, params)."""
        from .box_evidence import encoder_similarity, iterated_mask

        c = self.config
        first = (query, states, params)
        if c.mask_iterate != "none":
            best = states[int(np.argmax([s.agreement for s in states]))]
            mask = iterated_mask(query.image, query.K, box, mesh, self._renderer, best.cam_from_obj, query.mask,
                                 c.mask_iterate)
            if mask is not None:
                query = ImageQuery(query.image, query.K, mask, light=query.light)
                params = c.estimated_mask_refine_params()
                extra = min(c.mask_iterate_refine, max(c.refine_iterations - max(s.iterations for s in states), 0))
                states = [self._refine(query, s, mesh, self._flow_fast, params, extra, rng) if extra else
                          dataclasses.replace(s, agreement=refine_classical(
                              query, s, mesh, self._renderer, self._flow_fast, params, iterations=0, rng=rng).agreement)
                          for s in states]
        scores = [s.agreement for s in states]
        if c.final_encoder_weight > 0:
            sim = encoder_similarity(self._encoder(), query.image, query.K, mesh, self._renderer,
                                     [s.cam_from_obj for s in states], box,
                                     mask=query.mask if c.final_encoder_black else None)
            scores = [a + c.final_encoder_weight * float(e) for a, e in zip(scores, sim)]
        if c.mask_iterate_rank_only:
            query, states, params = first
        return query, states, scores, params

    def _verifier_model(self):
        """The HeadVerifier of ``final_verifier`` (the learned network also when it is "none", for
        ``hypothesis_seeds``), opened on first use on the selector's encoder session."""
        from .verifier import HeadVerifier, selection_encoder_of

        c, owner = self.config, self._models_of or self
        if owner._verifier is None:
            head = c.final_verifier == "head"
            shared = selection_encoder_of(self._selector) if c.encoder_model_scope == "all" else None
            owner._verifier = HeadVerifier(shared, crop_size=c.crop_size,
                                           enlarge=c.crop_enlarge, input_size=c.encoder_input_size,
                                           encoder_model=c.evidence_encoder_path(),
                                           model_path=None if head else c.verifier_path(),
                                           argument="model_path" if head else "verifier_model")
        return owner._verifier

    def _query_verifier(self, query: ImageQuery, mesh: Mesh, crop_box: Optional[np.ndarray]):
        """The ``final_verifier``'s :class:`~refpose_cv.verifier.QueryVerifier` of this query (the verifier opened on
        first use), or None without a crop box."""
        if crop_box is None:
            return None
        return self._verifier_model().for_query(query.image, query.K, query.mask, crop_box, mesh, self._renderer)

    def _verified(self, verify, states: list, scores: list, trace: Optional[dict]) -> list:
        """``scores`` plus ``final_verifier_weight`` times the verifier's logit of each hypothesis
        (:mod:`refpose_cv.verifier`); the trace receives ``verifier`` (logits) and ``scores_before``."""
        c = self.config
        logits = verify.score([s.cam_from_obj for s in states])
        if trace is not None:
            trace.update(verifier=logits, scores_before=[float(v) for v in scores])
        return [float(a) + c.final_verifier_weight * float(v) for a, v in zip(scores, logits)]

    def _encoder(self):
        """The AppearanceEncoder of ``final_encoder_weight`` and ``flip_encoder_weight``: the selector's (with
        ``encoder_model_scope="all"``), else one of its own opened on first use (closed with the estimator)."""
        from .box_evidence import encoder_of
        from .encoder import AppearanceEncoder

        owner = self._models_of or self
        if owner._final_encoder is None:
            owner._final_encoder = encoder_of(self._selector) if self.config.encoder_model_scope == "all" else None
            if owner._final_encoder is None:
                owner._own_encoder = AppearanceEncoder(self.config.evidence_encoder_path(),
                                                       input_size=self.config.encoder_input_size)
                owner._final_encoder = owner._own_encoder
        return owner._final_encoder

    def _finish(self, query: ImageQuery, state: RefineState, mesh: Mesh, params, rest: int, rng) -> RefineState:
        """The winner's last ``rest`` iterations; with ``flow_refine_last_only`` the refinement flow method
        runs only in the last of them (DIS at ``flow_preset`` before)."""
        if self.config.flow_refine_last_only and rest > 1 and self._flow is not self._flow_dis:
            state = self._refine(query, state, mesh, self._flow_dis, params, rest - 1, rng)
            if state.converged:
                return state
            rest = 1
        return self._refine(query, state, mesh, self._flow, params, rest, rng)

    def _flip_features(self, query: ImageQuery, mesh: Mesh, best: RefineState, crop_box: Optional[np.ndarray],
                       estimated_mask: bool):
        """With ``flip_feature_weight``: the query's :class:`~refpose_cv.flip_features.QueryFeatures` (keypoints
        inside a given mask, else inside the box; the crop around the box, or the best hypothesis' projection)."""
        from .flip_features import FeatureParams, QueryFeatures

        c = self.config
        if c.flip_feature_weight <= 0:
            return None
        box = crop_box if crop_box is not None else projected_bbox(mesh, best.cam_from_obj, query.K)
        return QueryFeatures(query.image, query.K, None if estimated_mask else query.mask, box, mesh, self._renderer,
                             FeatureParams(descriptor=c.flip_feature_descriptor))

    def _flip_extra(self, verify, feats=None, seen=None):
        """A flip family (m, 4, 4) (its hypothesis first) -> what is added to each candidate's rating: with
        ``final_verifier_flips`` the verifier's weighted logits relative to the hypothesis' (which its score
        already holds), with ``feats`` (:meth:`_flip_features`) ``flip_feature_weight`` times each one's feature
        agreement, with ``flip_encoder_weight`` that weight times each one's encoder similarity relative to the
        hypothesis' (:meth:`_flip_encoder_score`). ``verify``: the query's
        :class:`~refpose_cv.verifier.QueryVerifier` or None; ``seen``: (query, mesh) or (query, mesh, renderer),
        needed for the encoder term (``renderer``: what it renders with; the estimator's by default)."""
        c = self.config
        verify = verify if c.final_verifier_flips else None
        encoded = seen if c.flip_encoder_weight > 0 and seen is not None else None
        if verify is None and feats is None and encoded is None:
            return None

        def extra(family):
            out = np.zeros(len(family))
            if verify is not None and len(family) > 1:  # the hypothesis alone: relative to itself, 0
                v = verify.score(list(family))
                out += c.final_verifier_weight * (v - v[0])
            if feats is not None:
                out += c.flip_feature_weight * feats.score(list(family))
            if encoded is not None and len(family) > 1:
                out += c.flip_encoder_weight * self._flip_encoder_score(family, *encoded)
            return out

        return extra

    def _flip_encoder_score(self, family: np.ndarray, query: ImageQuery, mesh: Mesh, renderer=None) -> np.ndarray:
        """(m,) float64: each pose of ``family`` (m, 4, 4) mm's stride-8 encoder similarity to the query on one
        crop around the first, minus the first's (cells counted inside the silhouette and the query mask), rendered
        by ``renderer`` (default: the estimator's)."""
        from .box_evidence import encoder_similarity

        renderer = self._renderer if renderer is None else renderer
        sim = encoder_similarity(self._encoder(), query.image, query.K, mesh, renderer, list(family),
                                 projected_bbox(mesh, family[0], query.K), mask=query.mask, output="feat8",
                                 black=False, within_mask=True)
        return sim - sim[0]

    def _flip_check(self, query: ImageQuery, mesh: Mesh, states: list, scores: list, trace: Optional[dict],
                    extra=None, renderer=None) -> tuple:
        """(index, RefineState) of the hypothesis, or silhouette-keeping flip of one, whose appearance explains
        the query best (:func:`refpose_cv.flips.choose_flip`, rendering with ``renderer``, default the
        estimator's); a flip is a new start and gets all M iterations."""
        from .flips import choose_flip

        renderer = self._renderer if renderer is None else renderer
        pose, h, flip = choose_flip(query, mesh, renderer, [s.cam_from_obj for s in states], scores,
                                    self.config.flip_params(check=True), extra=extra)
        if trace is not None:
            trace["flip"] = (h, flip)
        state = states[h]
        return h, state if flip == 0 else RefineState(pose, 0, False, state.agreement)

    def _flip_recheck(self, query: ImageQuery, mesh: Mesh, state: RefineState, params, rng,
                      trace: Optional[dict], extra=None, feats=None, *, renderer=None) -> RefineState:
        """The refined pose, or its flip refined M iterations when that one's appearance explains the query better:
        the refined pose is aligned better than the hypotheses were, so appearance is surer of it. ``renderer``:
        what the family is rendered with (default: the estimator's), the one ``extra``'s encoder term renders with
        (a :class:`~refpose_cv.render.RenderReuse`, which then gives the family's renders back)."""
        from .flips import choose_flip

        if self.config.flip_recheck_refine:
            return self._flip_recheck_refined(query, mesh, state, params, rng, trace, extra, feats)
        renderer = self._renderer if renderer is None else renderer
        if self.config.flip_refine_top > 0:
            return self._flip_recheck_top(query, mesh, state, params, rng, trace, extra, renderer=renderer)
        pose, _, flip = choose_flip(query, mesh, renderer, [state.cam_from_obj], [state.agreement],
                                    self.config.flip_params(), extra=extra)
        if trace is not None:
            trace["flip_recheck"] = flip
        if flip == 0:
            return state
        return self._refine(query, RefineState(pose), mesh, self._flow, params, self.config.refine_iterations, rng)

    def _flip_recheck_refined(self, query: ImageQuery, mesh: Mesh, state: RefineState, params, rng,
                              trace: Optional[dict], extra=None, feats=None) -> RefineState:
        """``flip_recheck_refine``: the refined pose's best outline-keeping flip (:func:`refpose_cv.flips.best_flip`)
        refined M iterations, kept when, both aligned, it is rated (agreement + appearance + ``extra``) more than
        ``flip_margin`` above the pose and, with ``feats``, has more feature evidence (an untextured object,
        where agreement noise alone would decide, keeps its pose): a flip tens of degrees off rates poorly until
        aligned."""
        from .flips import best_flip, rate_aligned

        fp = self.config.flip_params()
        flip = best_flip(query, mesh, self._renderer, state.cam_from_obj, fp, extra=extra)
        if flip is None:
            return state
        other = self._refine(query, RefineState(flip), mesh, self._flow, params, self.config.refine_iterations, rng)
        poses = np.stack([state.cam_from_obj, other.cam_from_obj])
        rated, _ = rate_aligned(query, mesh, self._renderer, poses, [state.agreement, other.agreement], fp,
                                extra=extra)
        won = bool(rated[1] > rated[0] + fp.margin)
        if won and feats is not None:
            counts = feats.evidence(list(poses))
            won = bool(counts[1] > counts[0])
        if trace is not None:
            trace["flip_recheck"] = int(won)
        return other if won else state

    def _flip_recheck_top(self, query: ImageQuery, mesh: Mesh, state: RefineState, params, rng,
                          trace: Optional[dict], extra=None, *, renderer=None) -> RefineState:
        """``flip_refine_top``: the final pose's best outline-keeping flips (:func:`refpose_cv.flips.top_flips`),
        each refined ``flip_refine_iterations`` iterations as a hypothesis is, then rated with the pose on one crop
        (agreement + appearance + ``extra``); the best replaces the pose when rated more than ``flip_margin``
        above it and is finished to M iterations. The trace's ``flip_recheck``: 0 (kept) or the winner's rank + 1.
        ``renderer``: what the flips and the rated poses are drawn with (default: the estimator's), as in
        :meth:`_flip_recheck`; refinement draws with the estimator's own."""
        from .flips import rate_aligned, top_flips

        c, fp = self.config, self.config.flip_params()
        clean = dataclasses.replace(fp, min_iou=max(fp.min_iou, c.flip_refine_min_iou))  # which flips are refined
        renderer = self._renderer if renderer is None else renderer
        flips = top_flips(query, mesh, renderer, state.cam_from_obj, clean, c.flip_refine_top, extra=extra)
        k = min(c.flip_refine_iterations, c.refine_iterations)
        others = [self._refine(query, RefineState(f), mesh, self._flow_fast, c.hypothesis_refine_params(params), k,
                               rng) for f in flips]
        won = 0
        if others:
            poses = np.stack([state.cam_from_obj] + [o.cam_from_obj for o in others])
            rated, pixels = rate_aligned(query, mesh, renderer, poses,
                                         [state.agreement] + [o.agreement for o in others], fp, extra=extra)
            rated[pixels < fp.min_pixels] = -np.inf
            i = int(np.argmax(rated[1:])) + 1
            won = i if pixels[0] >= fp.min_pixels and rated[i] > rated[0] + fp.margin else 0
        if trace is not None:
            trace["flip_recheck"] = won
        if not won:
            return state
        best, rest = others[won - 1], c.refine_iterations - others[won - 1].iterations
        return self._finish(query, best, mesh, params, rest, rng) if rest > 0 and not best.converged else best

    def _refine(self, query: ImageQuery, state: RefineState, mesh: Mesh, flow, params, iterations: int, rng):
        """The configured refiner (``config.refiner``) from ``state``: a RefineState."""
        if self.config.refiner == "classical":
            return refine_classical(query, state, mesh, self._renderer, flow, params, iterations=iterations, rng=rng)
        from .refine_learned import LearnedRefineParams, refine_learned

        learned = LearnedRefineParams(mode=self.config.refiner, iterations=iterations,
                                      converge_deg=params.converge_deg, converge_rel=params.converge_rel)
        return refine_learned(query, state, mesh, self._renderer, self._learned, learned, rng=rng)

    def refine(self, image_bgr: np.ndarray, K, cam_from_obj, *, bbox=None, mask=None, obj_id=None) -> PoseResult:
        """Refine a given pose with the configured refiner (M = ``config.refine_iterations``), no coarse stage.

        ``cam_from_obj`` : (4, 4) float mm, the starting pose; other arguments as :meth:`estimate` (the box
        defaults to the projection of the object at the start). The refined pose passes the same plausibility
        check as :meth:`estimate`'s (a failure with the reason otherwise). Timings: ``refinement`` and ``total``.
        """
        self._check_open()
        if mask is not None and self._masked is not None:  # mask_preset: the preset's fields for this query
            return self._masked.refine(image_bgr, K, cam_from_obj, bbox=bbox, mask=mask, obj_id=obj_id)
        with limited_blas(self._blas, self.config.blas_threads):  # blas_threads: numpy's BLAS threads meanwhile
            return self._refined(image_bgr, K, cam_from_obj, bbox, mask, obj_id)

    def _refined(self, image_bgr: np.ndarray, K, cam_from_obj, bbox, mask, obj_id) -> PoseResult:
        """:meth:`refine`'s work (its arguments), once the query is known to be this configuration's."""
        key = self._resolve_id(obj_id)
        mesh = self.mesh(key)  # loaded once per object, not timed
        t0 = time.perf_counter()
        start = validate_pose(cam_from_obj)
        if bbox is None and mask is None:
            bbox = projected_bbox(mesh, start, validate_K(K))
        image, K, bbox, mask = validate_query(image_bgr, K, bbox, mask)
        _, best = self._refine_hypotheses(ImageQuery(image, K, mask), mesh, [start],
                                          np.random.default_rng(self.config.seed))
        timings = {"refinement": time.perf_counter() - t0}
        return self._result(best, start, key, timings, t0, K=K, bbox=bbox, mesh=mesh)

    def detect(self, image_bgr: np.ndarray, K, *, obj_id=None):
        """Estimate without a detection: LINE-2D box proposals over the whole image, the pipeline on the best few,
        the highest render-and-compare score kept. Returns a :class:`~refpose_cv.detect.Detection` (its
        ``result`` is the PoseResult; ``chosen`` the box it came from)."""
        from .detect import Line2DScanner

        self._check_open()
        if self._scanner is None:
            self._scanner = Line2DScanner(self._renderer)
        return self._scanner.estimate(self, image_bgr, K, obj_id=obj_id)

    # -- estimation ------------------------------------------------------------------------
    def estimate(self, image_bgr: np.ndarray, K, *, bbox=None, mask=None, obj_id=None,
                 trace: Optional[dict] = None) -> PoseResult:
        """Estimate the 6D pose of one object.

        Parameters
        ----------
        image_bgr : (H, W, 3) uint8 BGR (or (H, W) gray), as ``cv2.imread`` returns.
        K : (3, 3) camera matrix of the image.
        bbox : [x, y, w, h] detection box in pixels (BOP convention); derived from ``mask`` if omitted.
        mask : (H, W) bool/uint8 visible mask of the object (optional, improves selection and scoring).
            With neither ``bbox`` nor ``mask`` the object is searched in the whole image (:meth:`detect`).
        obj_id : which object (needed when the estimator holds several).
        trace : optional dict that receives the intermediate results, for diagnosis
            (:mod:`refpose_cv.diagnose`): ``crop_K`` (3, 3), ``ranked_R`` (n, 3, 3) rotations of the
            16 best candidates, ``seeds_R`` (h, 3, 3) of the hypotheses' seeds, ``coarse`` (h, 4, 4)
            P0 of each hypothesis, ``hypotheses`` [(pose (4, 4), agreement)], ``pruned`` (h,) bool (the hypotheses
            ``hypothesis_prune_margin`` stopped after one iteration; the compared ones are the others, and
            ``verifier`` and ``scores_before`` below hold those only) and ``best`` (index); with
            ``keypoint_hypotheses`` also ``keypoint_from`` (the hypotheses from that index on came from keypoints);
            with ``hypothesis_seeds`` also ``seed_pool`` (every seed's ``R`` (n, 3, 3), verifier ``logit``,
            selector ``score`` and ``kept`` (n,) bool; ``seeds_R`` holds the kept ones); with ``final_verifier``
            and several hypotheses also ``verifier`` (their logits), ``scores_before`` and ``verifier_query`` (the
            :class:`~refpose_cv.verifier.QueryVerifier`: ``scored()`` gives every pose it rated, flip candidates too);
            with ``depth_polish`` and no mask also ``depth_polish`` (:meth:`~refpose_cv.depth_polish.DepthPolish.as_trace`).

        Returns
        -------
        PoseResult; on failure it is falsy, ``success`` is False and ``reason`` says why. Bad input raises
        a ValueError/TypeError subclass naming the argument.
        """
        if bbox is None and mask is None:
            return self.detect(image_bgr, K, obj_id=obj_id).result
        self._check_open()
        if mask is not None and self._masked is not None:  # mask_preset: the preset's fields for this query
            return self._masked.estimate(image_bgr, K, bbox=bbox, mask=mask, obj_id=obj_id, trace=trace)
        with limited_blas(self._blas, self.config.blas_threads):  # blas_threads: numpy's BLAS threads meanwhile
            return self._estimated(image_bgr, K, bbox, mask, obj_id, trace)

    def _estimated(self, image_bgr: np.ndarray, K, bbox, mask, obj_id, trace: Optional[dict]) -> PoseResult:
        """:meth:`estimate`'s work (its arguments), once the query is known to be this configuration's and to
        have a box or a mask."""
        t_start = time.perf_counter()
        image, K, bbox, mask = validate_query(image_bgr, K, bbox, mask)
        key, mesh, bank, seconds = self._object(obj_id)
        timings = {"templates": seconds}
        query, estimated_mask = self._full_query(image, K, bbox, mask, timings)
        rng = np.random.default_rng(self.config.seed)
        starts = self._coarse_stage(query, bbox, (key, mesh, bank), rng, timings, trace)
        if self.config.box_depth_bound and mask is None:  # box only: no P0 farther than its box allows
            starts = [bound_depth_by_box(p, mesh, K, bbox, tolerance=self.config.box_depth_tolerance) for p in starts]

        t0 = time.perf_counter()
        # Box-only evidence needs the box whenever no mask was given (also when box_mask estimated one).
        best_i, best = self._refine_hypotheses(query, mesh, starts, rng, trace, estimated_mask,
                                               box=bbox if mask is None else None, crop_box=bbox)
        if trace is not None:
            trace.update(coarse=np.stack(starts), best=best_i)
        timings["refinement"] = time.perf_counter() - t0
        if self.config.depth_polish and mask is None:  # box only: the depth from image edges, not the mask's
            best = self._depth_polished(image, K, best, mesh, timings, trace)
        return self._result(best, starts[best_i], key, timings, t_start, K=K, bbox=bbox, mesh=mesh)

    def _depth_polished(self, image: np.ndarray, K: np.ndarray, best: RefineState, mesh: Mesh, timings: dict,
                        trace: Optional[dict]) -> RefineState:
        """``best`` with its pose moved along the viewing ray by :func:`~refpose_cv.depth_polish.polish_depth`
        (``depth_polish``); ``timings["depth_polish"]`` (seconds), ``trace["depth_polish"]`` what it did."""
        from .depth_polish import polish_depth

        t0 = time.perf_counter()
        done = polish_depth(image, K, best.cam_from_obj, mesh, self._renderer, self.config.depth_polish_params())
        timings["depth_polish"] = time.perf_counter() - t0
        if trace is not None:
            trace["depth_polish"] = done.as_trace()
        return dataclasses.replace(best, cam_from_obj=done.cam_from_obj, view=None) if done.applied else best

    def _result(self, best: RefineState, coarse: np.ndarray, key, timings: dict, t_start: float, *, K: np.ndarray,
                bbox: np.ndarray, mesh: Mesh) -> PoseResult:
        """The PoseResult of the refined pose ``best`` (of :meth:`estimate` and :meth:`refine` alike).

        ``coarse`` (4, 4) float64 mm is its start; ``timings`` gains the learned refiner's stage times and
        ``total`` (seconds since ``t_start``). A pose that :func:`~refpose_cv.plausibility.pose_implausibility`
        rejects for the image's ``K`` (3, 3), the detection ``bbox`` [x, y, w, h] px and ``mesh`` is a failure
        whose reason says why.
        """
        if self._learned is not None:
            timings.update(self._learned.pop_timings())
        timings["total"] = time.perf_counter() - t_start
        pose = best.cam_from_obj
        reason = pose_implausibility(pose, K, bbox, mesh, self._renderer)
        if reason:
            return PoseResult.failure(reason, timings=timings, obj_id=key)
        return PoseResult.from_pose(pose, score=float(best.agreement), timings=timings, obj_id=key,
                                    coarse_cam_from_obj=coarse)

    def _full_query(self, image: np.ndarray, K: np.ndarray, bbox: np.ndarray, mask: Optional[np.ndarray],
                    timings: dict) -> tuple:
        """(ImageQuery of the full image, whether its mask is an estimate). Without a given ``mask`` and with
        ``box_mask`` on, the mask is estimated inside ``bbox`` (``timings["box_mask"]``, seconds); where no
        plausible region is found the query stays box-only (mask None)."""
        estimated = mask is None and self.config.box_mask != "none"
        untrusted = None
        if estimated:
            t0 = time.perf_counter()
            mask, untrusted = self._box_mask(image, bbox)  # None when no plausible region: box only then
            estimated = mask is not None
            timings["box_mask"] = time.perf_counter() - t0
        return ImageQuery(image, K, mask, untrusted=untrusted), estimated

    def _box_mask(self, image: np.ndarray, bbox: np.ndarray) -> tuple:
        """((H, W) bool estimate of ``box_mask`` inside ``bbox`` [x, y, w, h] px of the (H, W, 3) uint8 BGR
        ``image`` or None, its (H, W) bool untrusted boundary or None); "learned"/"learned_grabcut" open the box
        segmenter on first use. The boundary is snapped with ``box_mask_snap``, marked with ``box_mask_snap_trust``."""
        from .boxseg import BoxSegmenter, snapped_box_mask
        from .boxsnap import untrusted_boundary

        c = self.config
        if c.box_mask.startswith("learned") and self._segmenter is None:
            self._segmenter = BoxSegmenter(c.box_segmenter_path())
        mask, snapped = snapped_box_mask(c.box_mask, image, bbox, self._segmenter, c.box_snap_params())
        return mask, untrusted_boundary(snapped) if snapped is not None and c.box_mask_snap_trust else None

    def _coarse_stage(self, query: ImageQuery, bbox: np.ndarray, target: tuple, rng, timings: dict,
                      trace: Optional[dict]) -> list:
        """P0 (4, 4) float64 mm of every hypothesis: the templates' (selection, warping, PnP on the query crop),
        then the keypoints' with ``keypoint_hypotheses``. ``target`` is (key, mesh, bank) of the object;
        ``timings`` receives ``selection`` and ``warping_pnp`` (seconds), ``trace`` ``keypoint_from``."""
        key, mesh, bank = target
        c = self.config
        params = c.coarse_params()
        crop = make_crop(bbox, query.K, size=c.crop_size, enlarge=c.crop_enlarge)
        q_crop = _query_crop(query.image, query.K, query.mask, crop)

        t0 = time.perf_counter()
        groups = self._select(q_crop, bank, params, trace, mesh)
        seeds = c.hypothesis_seeds > 0 and len(groups) > c.hypotheses
        if seeds and c.hypothesis_seed_pose == "candidate":  # rough seed poses ranked before any warping
            poses = [seed_pose(g[0], bank, mesh, q_crop.K) for g in groups]
            groups = [groups[i] for i in self._kept_seeds(query, bbox, mesh, groups, poses, trace)]
        timings["selection"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        starts = self._coarse_starts(q_crop, groups, bank, mesh, params, rng)
        if seeds and c.hypothesis_seed_pose == "warp":  # every seed's P0 ranked, the kept ones keep theirs
            kept = self._kept_seeds(query, bbox, mesh, groups, starts, trace)
            groups, starts = [groups[i] for i in kept], [starts[i] for i in kept]
        timings["warping_pnp"] = time.perf_counter() - t0
        if c.keypoint_hypotheses > 0:  # keypoint poses join the template hypotheses (refpose_cv.keypoints)
            if trace is not None:
                trace["keypoint_from"] = len(starts)  # starts[keypoint_from:] came from keypoints
            starts = starts + self._keypoint_starts(q_crop, _object_region(q_crop, crop, bbox), key, rng, timings)
        return starts


def kept_hypotheses(agreements, margin: float, keep: int) -> list:
    """Indices, ascending, of the hypotheses that go on after their first iteration: those whose agreement is
    within ``margin`` of the best (``margin`` <= 0: all) and among the ``keep`` highest (ties: the earlier
    index; ``keep`` <= 0: all). ``agreements``: (n,) floats, one per hypothesis, in the starts' order."""
    a = np.asarray(agreements, dtype=np.float64)
    ok = np.ones(len(a), bool) if margin <= 0 else a >= a.max() - margin
    if 0 < keep < len(a):
        order = np.argsort(-a, kind="stable")
        ok &= np.isin(np.arange(len(a)), order[:keep])
    return [int(i) for i in np.flatnonzero(ok)]


def _object_region(q_crop: ImageQuery, crop: Crop, bbox: np.ndarray) -> np.ndarray:
    """(S, S) bool: where the object may be in the query crop, its (given or estimated) mask, else its box."""
    if q_crop.mask is not None:
        return q_crop.mask
    x, y, w, h = bbox
    return box_region(crop.size, crop.to_crop([[x - 0.5, y - 0.5], [x + w - 0.5, y + h - 0.5]]).ravel())


def _query_crop(image: np.ndarray, K: np.ndarray, mask: Optional[np.ndarray], crop: Crop) -> ImageQuery:
    """The query crop (S, S, 3) with its camera and its mask (nearest-neighbour, so it stays binary)."""
    q_mask = None if mask is None else crop_image(mask, crop, interpolation=cv2.INTER_NEAREST)
    return ImageQuery(crop_image(image, crop), crop.K, q_mask, upsampling_factor(crop))
