"""Coarse pose: ranked template candidates -> hypotheses -> DIS warping of G -> medoid -> PnP (P0).

Paper Sec. 3: the k selected templates' geometry G_S is carried onto the query by optical
flow, the k candidate maps are fused by a per-pixel medoid into G_q, and PnP/RANSAC on
(pixel, G_q) gives the initial pose P0.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import cv2
import numpy as np

from .config import CoarseParams
from .crop import ImageQuery
from .flow import FlowEstimator, flow_and_valid, warp_geometry
from .geometry import make_pose, ray_rotation, rotation_about_z, rotation_angle_deg
from .mesh import Mesh
from .photometric import local_normalize, to_gray
from .pnp import PnPResult, RansacParams, correspondences_from_map, pnp_seed, solve_pnp
from .render import Renderer, RenderOutput
from .resolution import degrade_to
from .selection.base import rotate_about_center
from .templates import TemplateBank
from .voting import medoid_vote

__all__ = ["Candidate", "rank_candidates", "group_hypotheses", "keep_seeds", "seed_pose", "coarse_pose",
           "coarse_poses", "CoarseResult"]


@dataclass(frozen=True)
class Candidate:
    """A template seen under one in-plane angle.

    template : index into the bank.
    angle : in-plane angle (radians) by which the query crop is rotated to match the template.
    score : selector score (higher is better).
    R : (3, 3) float64, the rotation of ``cam_from_obj`` this candidate implies for the query.
    """

    template: int
    angle: float
    score: float
    R: np.ndarray


def rank_candidates(scores: np.ndarray, angles: np.ndarray, bank: TemplateBank, *, limit: int) -> list:
    """The ``limit`` best (angle, template) pairs of a (A, N) score table, best first
    (``limit``: :attr:`EstimatorConfig.candidate_limit <refpose_cv.config.EstimatorConfig.candidate_limit>`).

    A query crop rotated on screen by ``angle`` (camera rotation Rz(-angle)) that matches
    template ``n`` implies ``R_query = Rz(angle) @ R_n``.
    """
    flat = scores.ravel()
    limit = min(limit, flat.size)
    top = np.argpartition(-flat, limit - 1)[:limit]
    top = top[np.argsort(-flat[top])]
    n_t = scores.shape[1]
    out = []
    for i in top:
        a, n = divmod(int(i), n_t)
        R = rotation_about_z(angles[a]) @ bank.cam_from_obj[n, :3, :3]
        out.append(Candidate(n, float(angles[a]), float(flat[i]), R))
    return out


def group_hypotheses(candidates: list, *, hypotheses: int, k: int, separation_deg: float, neighbour_deg: float) -> list:
    """Split ranked candidates into up to ``hypotheses`` groups of at most ``k``.

    Seeds are picked greedily in score order, each at least ``separation_deg`` from earlier seeds
    (non-maximum suppression in rotation space). Each group holds its seed and the next best
    candidates within ``neighbour_deg`` of it, from distinct templates: the top-k of that hypothesis.
    """
    seeds: list = []
    for c in candidates:
        if all(rotation_angle_deg(c.R, s.R) >= separation_deg for s in seeds):
            seeds.append(c)
            if len(seeds) == hypotheses:
                break
    groups = []
    for s in seeds:
        group, used = [s], {s.template}
        for c in candidates:
            if len(group) == k:
                break
            if c.template not in used and rotation_angle_deg(c.R, s.R) < neighbour_deg:
                group.append(c)
                used.add(c.template)
        groups.append(group)
    return groups


def keep_seeds(logits: np.ndarray, scores: np.ndarray, *, hypotheses: int, keep_first: int = 0,
               prior_weight: float = 0.0) -> list:
    """Indices (ascending, so the selector's order is kept) of the ``hypotheses`` seeds to warp and refine.

    Parameters
    ----------
    logits : (n,) float, the verifier's logit of each seed's pose (higher: its render matches the query).
    scores : (n,) float, the selector's score of each seed, in the selector's order (best first).
    hypotheses : how many seeds to keep; keep_first : the first this many are kept whatever their logit.
    prior_weight : weight of the selector's score, standardised over the seeds, added to the logit.
    """
    logits, scores = np.asarray(logits, np.float64), np.asarray(scores, np.float64)
    n = len(logits)
    if n <= hypotheses:
        return list(range(n))
    spread = scores.std()
    rank = logits + prior_weight * ((scores - scores.mean()) / spread if spread > 0 else 0.0)
    kept = list(range(min(keep_first, hypotheses)))
    rest = [int(i) for i in np.argsort(-rank[len(kept):], kind="stable") + len(kept)]
    return sorted(kept + rest[:hypotheses - len(kept)])


@dataclass(frozen=True)
class CoarseResult:
    """P0 of one hypothesis.

    pnp : PnPResult (``cam_from_obj`` (4, 4) mm or None).
    mask : (S, S) bool, where the voted G_q is defined on the query crop.
    """

    pnp: PnPResult
    mask: np.ndarray


def _warp_candidate(q_norm, q_mask, cand: Candidate, tpl: RenderOutput, flow: FlowEstimator, fb_check: bool,
                    t_norm=None):
    """G of one candidate template (``tpl``: its render) carried onto the (unrotated) query crop; returns (G, valid).
    ``t_norm``: the template's locally normalised gray (S, S) uint8, when computed before."""
    t_norm = local_normalize(to_gray(tpl.rgb)) if t_norm is None else t_norm
    q_rot = rotate_about_center(q_norm, cand.angle)
    f, ok = flow_and_valid(flow, q_rot, t_norm, fb_check)
    g_rot, valid_rot = warp_geometry(tpl.geometry, tpl.mask, f, ok)
    # Back to the crop's own pixel grid (nearest: 3D points are never blended).
    g = rotate_about_center(g_rot, -cand.angle, interpolation=cv2.INTER_NEAREST)
    valid = rotate_about_center(valid_rot, -cand.angle, interpolation=cv2.INTER_NEAREST)
    if q_mask is not None:
        valid &= q_mask
    return g, valid


class _Warps:
    """The warps of one query crop, each (template, in-plane angle) computed once: neighbouring hypotheses' groups
    share candidates (on the bench ~4 of the 16 per estimate), and a warp depends only on the candidate, its render
    and the query, so the repeated ones are the same arrays (DIS is deterministic).

    q_norm : (S, S) uint8, the query crop's locally normalised gray; q_mask : (S, S) bool or None.
    """

    def __init__(self, q_norm: np.ndarray, q_mask, fb_check: bool):
        self.q_norm, self.q_mask, self.fb_check = q_norm, q_mask, fb_check
        self._warps: dict = {}  # (template, angle) -> (G (S, S, 3) float32 mm, valid (S, S) bool), read-only
        self._norms: dict = {}  # template -> its render's locally normalised gray (S, S) uint8

    def warp(self, cand: Candidate, tpl: RenderOutput, flow: FlowEstimator) -> tuple:
        """:func:`_warp_candidate` of ``cand`` (its render ``tpl``), computed on its first request."""
        key = (int(cand.template), float(cand.angle))
        out = self._warps.get(key)
        if out is None:
            t_norm = self._norms.get(key[0])
            if t_norm is None:
                t_norm = self._norms[key[0]] = local_normalize(to_gray(tpl.rgb))
            out = self._warps[key] = _warp_candidate(self.q_norm, self.q_mask, cand, tpl, flow, self.fb_check,
                                                     t_norm)
        return out


def coarse_pose(
    query: ImageQuery,
    group: list,
    bank: TemplateBank,
    mesh: Mesh,
    renderer: Renderer,
    flow: FlowEstimator,
    params: CoarseParams,
    *,
    rng,
    warps: "_Warps | None" = None,
) -> CoarseResult:
    """P0 from one group of k candidates.

    Parameters
    ----------
    query : the query crop: image (S, S, 3) uint8 BGR, the crop's camera K (3, 3), mask (S, S) bool or None.
    group : list of :class:`Candidate` (the hypothesis' top-k).
    bank, mesh, renderer : the templates, their mesh (mm) and the renderer that re-renders them.
    flow : DIS flow from the rotated query to each template.
    params : :class:`~refpose_cv.config.CoarseParams` (``reproj_px``, ``max_points``, ``fb_check`` and
        ``match_resolution`` are used here).
    rng : numpy Generator of the point sampling and RANSAC.
    warps : the query's :class:`_Warps` shared with the other groups of this query (:func:`coarse_poses`);
        None: this group's own.
    """
    # Resolution matching: templates degraded to the crop's resolution (query.upsampling s) before flow.
    upsampling = query.upsampling if params.match_resolution else 1.0
    if warps is None:
        warps = _Warps(local_normalize(to_gray(query.image)), query.mask, params.fb_check)
    g, m = _vote(warps, group, _renders(bank, renderer, mesh, group, upsampling), flow)
    img_pts, obj_pts = correspondences_from_map(g, m, max_points=params.max_points, rng=rng)
    pnp = solve_pnp(img_pts, obj_pts, query.K, reproj_px=params.reproj_px, rng=rng)
    return CoarseResult(pnp, m)


def _renders(bank: TemplateBank, renderer: Renderer, mesh: Mesh, group: list, upsampling: float) -> list:
    """The group's template renders; with ``upsampling`` s > 1 their appearance degraded to the query crop's
    resolution (resolution matching, :func:`~refpose_cv.resolution.degrade_to`; G and masks stay exact)."""
    tpls = [bank.render(renderer, mesh, c.template) for c in group]  # the bank's memo keeps the sharp renders
    if upsampling <= 1.0:
        return tpls
    return [dataclasses.replace(t, rgb=degrade_to(t.rgb, upsampling)) for t in tpls]


def _vote(warps: _Warps, group: list, tpls: list, flow: FlowEstimator) -> tuple:
    """G_q (S, S, 3) float32 mm and its mask (S, S) bool: the medoid of the group's warped template maps."""
    gs, vs = zip(*[warps.warp(c, t, flow) for c, t in zip(group, tpls)])
    return medoid_vote(np.stack(gs), np.stack(vs))


def coarse_poses(query: ImageQuery, groups: list, bank: TemplateBank, mesh: Mesh, renderer: Renderer,
                 flow: FlowEstimator, params: CoarseParams, *, rng, pool=None) -> list:
    """:func:`coarse_pose` of every group, in order (a list of CoarseResult).

    With a :class:`~refpose_cv.parallel.WorkerPool`, the groups' warps and votes run in its threads, then their
    PnPs; the result is the serial one: the templates are rendered, and the random draws (point sampling, each
    RANSAC's seed) made, here in the serial order, and every thread has its own flow estimator. The query is
    normalised once and a candidate shared by several groups warped once (:class:`_Warps`; in threads, two may
    warp it at once: the same arrays).
    """
    warps = _Warps(local_normalize(to_gray(query.image)), query.mask, params.fb_check)
    if pool is None:
        return [coarse_pose(query, g, bank, mesh, renderer, flow, params, rng=rng, warps=warps) for g in groups]
    upsampling = query.upsampling if params.match_resolution else 1.0  # resolution matching
    tpls = [_renders(bank, renderer, mesh, g, upsampling) for g in groups]  # the bank's memo as serially
    votes = pool.map(lambda job: _vote(warps, job[0], job[1], pool.flow(flow)), list(zip(groups, tpls)))
    draws = []
    for g, m in votes:
        img_pts, obj_pts = correspondences_from_map(g, m, max_points=params.max_points, rng=rng)
        seed = pnp_seed(rng) if len(img_pts) >= RansacParams().min_points else None  # solve_pnp draws only then
        draws.append((img_pts, obj_pts, seed))
    pnps = pool.map(lambda d: solve_pnp(d[0], d[1], query.K, reproj_px=params.reproj_px, cv_seed=d[2]), draws)
    return [CoarseResult(p, m) for p, (_, m) in zip(pnps, votes)]


def pose_from_candidate(cand: Candidate, bank: TemplateBank, mesh: Mesh, K_crop: np.ndarray) -> np.ndarray:
    """A rough ``cam_from_obj`` from a candidate alone (rotation of the candidate, the template's
    distance rescaled to the crop's focal length); a fallback when PnP fails."""
    pose = bank.cam_from_obj[cand.template]
    distance = float((pose[:3, :3] @ mesh.center + pose[:3, 3])[2])
    z = distance * K_crop[0, 0] / bank.K[cand.template][0, 0]
    ray = np.linalg.solve(K_crop, [(bank.size - 1) / 2.0, (bank.size - 1) / 2.0, 1.0])
    return make_pose(cand.R, ray * z - cand.R @ mesh.center)


def seed_pose(cand: Candidate, bank: TemplateBank, mesh: Mesh, K_crop: np.ndarray) -> np.ndarray:
    """The ``cam_from_obj`` (4, 4) mm a candidate implies for the query crop, as seen along the crop's centre ray:
    :func:`pose_from_candidate` with the rotation turned by the ray's rotation (a template is seen along the
    optical axis; the crop's object is seen along the ray through the crop's centre), so its render in the crop
    looks like the template turned by the candidate's in-plane angle. Used to rank seeds by their render."""
    pose = pose_from_candidate(cand, bank, mesh, K_crop)
    R = ray_rotation(K_crop, bank.size) @ cand.R
    return make_pose(R, pose[:3, :3] @ mesh.center + pose[:3, 3] - R @ mesh.center)
