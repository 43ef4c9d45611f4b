"""The learned refiner (paper Sec. 3.2): the geometry network, then the relative-pose network or PnP.

Each of up to M iterations crops the query around the reference's projection at the current pose
(:mod:`refpose_cv.refine_views`), renders the reference I_r, G_r there and runs the **geometry network**
f(I_q, I_r, G_r^pos) -> G_q^pos and a mask. Then, by ``mode``:

- ``"learned"``: the **relative-pose network** g(G_q^pos, G_r^pos) predicts the pose step;
- ``"hybrid"``: G_q^pos is decoded back to object coordinates and PnP/RANSAC from the current pose
  gives the next pose (the classical refiner's machinery, :func:`refpose_cv.pnp.solve_pnp`).

Both networks are ONNX files in ``models_onnx/`` run by onnxruntime on the CPU; no torch here. The
agreement at the final pose is measured as the classical refiner measures it, so that hypotheses
refined either way compare alike.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from .crop import ImageQuery, crop_image
from .errors import InputError
from .geometry import rotation_angle_deg
from .mesh import Mesh
from .onnx_session import OnnxModel, open_model
from .photometric import local_normalize, to_gray
from .pnp import correspondences_from_map, solve_pnp
from .posenc import decode_posenc, denormalize_coords, posenc
from .refine import RefineState, projected_bbox
from .refine_views import (apply_delta, geometry_channels, image_channels, query_image, reference_crops,
                           render_reference)
from .render import Renderer
from .scoring import render_compare_score
from .templates import TEMPLATE_LIGHT

__all__ = ["LearnedRefiner", "LearnedRefineParams", "refine_learned", "default_model_paths", "hybrid_pose",
           "iterate_steps"]


@dataclass(frozen=True)
class LearnedRefineParams:
    """Parameters of :func:`refine_learned` (paper symbol in brackets)."""

    mode: Literal["learned", "hybrid"] = "learned"
    """"learned": the relative-pose network gives each step; "hybrid": PnP on the estimated G_q."""
    iterations: int = 5
    """[M] steps at most (fewer once converged)."""
    reproj_px: float = 1.5
    """RANSAC threshold of the hybrid's PnP, network-crop pixels."""
    max_points: int = 1500
    """Correspondences sampled for each PnP."""
    converge_deg: float = 0.1
    """Stop when the rotation update is below this (and the translation update below ``converge_rel``)."""
    converge_rel: float = 0.001
    """Translation update relative to the object's distance below which refinement stops."""

    def __post_init__(self):
        if self.mode not in ("learned", "hybrid"):
            raise InputError(f"mode: expected 'learned' or 'hybrid', got {self.mode!r}")
        if int(self.iterations) < 0:
            raise InputError(f"iterations: expected >= 0, got {self.iterations!r}")


def default_model_paths() -> tuple:
    """(geometry_net.onnx, relpose_net.onnx) shipped in ``models_onnx/``."""
    from models_onnx import model_path

    return model_path("geometry_net.onnx"), model_path("relpose_net.onnx")


class LearnedRefiner(OnnxModel):
    """onnxruntime sessions of the geometry and relative-pose networks (CPU).

    Parameters
    ----------
    geometry_path, relpose_path : ONNX files (default: the shipped ones).
    threads : intra-op threads of each session.

    ``stage_seconds`` accumulates the time spent rendering, in the geometry network and in the pose
    step (relpose network or PnP) until :meth:`pop_timings`.
    """

    def __init__(self, geometry_path=None, relpose_path=None, *, threads: int = 2):
        g_default, r_default = default_model_paths()
        hint = "train it with 'refpose train refiner' (extra 'train')"
        self._hold(geometry=open_model(Path(geometry_path or g_default), what="the geometry network", hint=hint,
                                       threads=threads, argument="geometry_path"),
                   relpose=open_model(Path(relpose_path or r_default), what="the relative-pose network", hint=hint,
                                      threads=threads, argument="relpose_path"))
        meta = self._live("geometry").get_modelmeta().custom_metadata_map
        self.pe = meta.get("ablation", "none") != "no_pe"
        self.size = int(meta.get("size", "64"))
        self.stage_seconds: dict = {}

    def _tick(self, name: str, t0: float) -> None:
        self.stage_seconds[name] = self.stage_seconds.get(name, 0.0) + time.perf_counter() - t0

    def pop_timings(self) -> dict:
        """The accumulated stage times (seconds), reset."""
        out, self.stage_seconds = self.stage_seconds, {}
        return out

    def geometry(self, query_img: np.ndarray, ref_img: np.ndarray, ref_geo: np.ndarray) -> tuple:
        """(u (S, S, 3) float32 normalised coordinates, mask probability (S, S) float32) of the query."""
        session = self._live("geometry")
        t0 = time.perf_counter()
        code, logit = session.run(None, {"query": query_img[None], "reference": ref_img[None],
                                           "ref_geometry": ref_geo[None]})
        self._tick("refine_geometry_net", t0)
        c = code[0].transpose(1, 2, 0)
        u = decode_posenc(c) if self.pe else c
        return u, 1.0 / (1.0 + np.exp(-logit[0, 0]))

    def delta(self, query_code: np.ndarray, ref_code: np.ndarray) -> np.ndarray:
        """The relative-pose network's step (9,) for (C + 1, S, S) query and reference codes."""
        session = self._live("relpose")
        t0 = time.perf_counter()
        out = session.run(None, {"query_code": query_code[None], "ref_code": ref_code[None]})[0][0]
        self._tick("refine_pose_step", t0)
        return out.astype(np.float64)


def _agreement(image_bgr, K, mask, mesh, pose, renderer, size=256, enlarge=1.25) -> float:
    """Render-and-compare agreement at ``pose``, measured exactly as :func:`refine_classical` measures it."""
    from .crop import make_crop

    crop = make_crop(projected_bbox(mesh, pose, K), K, size=size, enlarge=enlarge)
    q = local_normalize(to_gray(crop_image(image_bgr, crop)))
    q_mask = None if mask is None else crop_image(mask, crop, interpolation=cv2.INTER_NEAREST)
    ref = renderer.render(mesh, pose, crop.K, (size, size), light=TEMPLATE_LIGHT)
    return render_compare_score(q, local_normalize(to_gray(ref.rgb)), ref.mask, q_mask)


def _step(query: ImageQuery, pose, mesh, renderer, nets: LearnedRefiner, params: LearnedRefineParams, rng):
    """One iteration: the next pose, or None when the step fails (too few pixels, PnP failure)."""
    image_bgr, K, mask = query.image, query.K, query.mask
    t0 = time.perf_counter()
    crop, crop2 = reference_crops(mesh, pose, K, size=nets.size)
    q_rgb = query_image(image_bgr, crop2)
    ref = render_reference(renderer, mesh, pose, crop)
    nets._tick("refine_render", t0)
    u, prob = nets.geometry(image_channels(q_rgb), image_channels(ref.rgb),
                            geometry_channels(ref.geometry, ref.mask, mesh, pe=nets.pe))
    m = prob > 0.5
    if mask is not None:
        # A known visible mask removes the network's false positives on clutter.
        m &= crop_image(mask, crop, interpolation=cv2.INTER_NEAREST)
    if int(m.sum()) < 12:
        return None
    if params.mode == "learned":
        q_code = np.concatenate([(posenc(u) * m[..., None]).transpose(2, 0, 1), m[None].astype(np.float32)])
        return apply_delta(pose, nets.delta(q_code.astype(np.float32),
                                            geometry_channels(ref.geometry, ref.mask, mesh, pe=True)), crop.K, nets.size)
    t0 = time.perf_counter()
    out = hybrid_pose(u, m, mesh, crop.K, pose, params, rng)
    nets._tick("refine_pose_step", t0)
    return out


def hybrid_pose(u: np.ndarray, mask: np.ndarray, mesh: Mesh, K_crop: np.ndarray, pose: np.ndarray,
                params: LearnedRefineParams, rng) -> "np.ndarray | None":
    """The hybrid's pose step: PnP/RANSAC (from ``pose``) on an estimated query geometry, or None on failure.

    ``u`` (S, S, 3) float normalised object coordinates and ``mask`` (S, S) bool of the pixels to use, in the
    crop with camera ``K_crop`` (3, 3); ``pose`` (4, 4) mm, cam_from_obj. Also what
    ``benchmarks/refiner_oracle.py`` feeds with the true geometry.
    """
    g = denormalize_coords(u, mesh.bbox_min, mesh.bbox_max)
    img_pts, obj_pts = correspondences_from_map(g, mask, max_points=params.max_points, rng=rng)
    res = solve_pnp(img_pts, obj_pts, K_crop, reproj_px=params.reproj_px, initial=pose, rng=rng)
    return res.cam_from_obj if res.success else None


def iterate_steps(pose: np.ndarray, step, params: LearnedRefineParams) -> tuple:
    """Up to ``params.iterations`` updates ``pose = step(pose)`` (stop on None, an invalid pose or convergence).

    Returns (pose (4, 4), steps taken, converged).
    """
    pose, done, converged = pose.copy(), 0, False
    for _ in range(params.iterations):
        new = step(pose)
        if new is None or not np.all(np.isfinite(new)) or new[2, 3] <= 0:
            break
        d_rot = rotation_angle_deg(pose[:3, :3], new[:3, :3])
        d_t = np.linalg.norm(new[:3, 3] - pose[:3, 3]) / max(abs(pose[2, 3]), 1.0)
        pose, done = new, done + 1
        converged = d_rot < params.converge_deg and d_t < params.converge_rel
        if converged:
            break
    return pose, done, converged


def refine_learned(query: ImageQuery, state: RefineState, mesh: Mesh, renderer: Renderer, nets: LearnedRefiner,
                   params: LearnedRefineParams = LearnedRefineParams(), *, rng=None) -> RefineState:
    """Run up to ``params.iterations`` (M) learned updates on ``state``; the updated copy, with its agreement.

    Parameters
    ----------
    query : the full image (H, W, 3) uint8, its camera K (3, 3) and the visible mask (H, W) bool or None.
    state : the starting point (:class:`~refpose_cv.refine.RefineState`, ``cam_from_obj`` (4, 4) mm).
    mesh : the object (mm).
    renderer, nets : the GL renderer and the networks' sessions.
    params : mode, M, PnP and convergence settings.
    rng : seeds PnP sampling (hybrid).
    """
    rng = np.random.default_rng(rng)
    pose, done, converged = iterate_steps(
        state.cam_from_obj, lambda p: _step(query, p, mesh, renderer, nets, params, rng), params)
    done += state.iterations
    t0 = time.perf_counter()
    agreement = _agreement(query.image, query.K, query.mask, mesh, pose, renderer)
    nets._tick("refine_render", t0)
    return RefineState(pose, done, converged, agreement)
