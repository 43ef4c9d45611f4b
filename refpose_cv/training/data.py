"""Training pairs for the template classifier: rendered queries, their templates, flow-accuracy labels.

One query is made as ``refpose synth`` makes images: the object at a uniform random rotation over a
photo or procedural background, random light, procedural occluders in front of it, sensor effects
(colour, gamma, blur, noise). It is cropped around its visible box with a random shift and scale
(detector jitter), exactly as the estimator crops (``make_crop(bbox, K, 256, 1.4)``), and its
geometry map is rendered in that crop for the ground-truth flow.

Which pairs: the network rescores the classical selector's top-P (angle, template) pairs at run
time, so training pairs are drawn from that distribution: some of the classical top-8, some of the
rest of its top-P, some near the ground-truth rotation (most positives) and one anywhere. Each pair
is labelled by :func:`~refpose_cv.training.labels.label_pair`.

Objects: pybullet_data's everyday meshes, its ``random_urdfs`` shapes and procedural shapes, with
random colours / textures. :func:`object_set` keeps training and held-out objects disjoint
(random_urdfs ids < 500 train, >= 500 held out; procedural shapes from separate seed streams).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from typing import Literal, Optional, Sequence

import cv2
import numpy as np

from ..config import TemplateParams
from ..constants import SYNTH_DIAMETER_RANGE_MM
from ..crop import bbox_from_mask, crop_image, make_crop
from ..errors import InputError
from ..flow import FlowEstimator
from ..geometry import rotation_about_z
from ..render import Renderer
from ..selection.base import QueryCrop, inplane_angles, rotate_about_center
from ..selection.classical import ClassicalSelector
from ..selection.onnx_classifier import network_input
from ..synth import SynthConfig, SynthObject, load_photos, procedural_objects, render_image
from ..templates import TEMPLATE_LIGHT, build_template_bank
from .labels import gt_flow, label_pair, normalized_gray, rotated_query_geometry

__all__ = ["PairConfig", "QueryView", "object_set", "sample_query", "make_object_pairs", "generate_pairs",
           "rotation_errors_deg"]

log = logging.getLogger(__name__)

#: random_urdfs ids below this train, the rest are held out.
_URDF_SPLIT = 500


@dataclass(frozen=True)
class PairConfig:
    """How training pairs are sampled and labelled."""

    queries_per_object: int = 18
    """Rendered queries per object."""
    n_templates: int = 128
    """[N] templates per object (as the estimator)."""
    n_inplane: int = 36
    """In-plane angles A searched (as the estimator)."""
    crop_size: int = 256
    """Crop side S (as the estimator)."""
    crop_enlarge: float = 1.4
    """Crop side / box side (as the estimator)."""
    input_size: int = 64
    """Network input side s."""
    top_p: int = 96
    """Classical top-P the network rescores at run time; pairs are drawn mostly from it."""
    pairs_top8: int = 3
    """Pairs per query from the classical top 8."""
    pairs_top_p: int = 2
    """Pairs per query from the rest of the classical top P."""
    pairs_near_gt: int = 3
    """Pairs per query within ``near_gt_deg`` of the ground-truth rotation."""
    pairs_random: int = 1
    """Pairs per query anywhere in the A x N table."""
    near_gt_deg: float = 20.0
    """Rotation error below which a pair counts as near the ground truth."""
    box_jitter: float = 0.08
    """Detector jitter: box centre shift and size change, fraction of the box size (uniform, +-)."""
    min_visible_px: int = 400
    """Queries with fewer visible pixels in the full image are redrawn."""
    flow_preset: str = "medium"
    """DIS preset (as the estimator)."""

    @property
    def pairs_per_query(self) -> int:
        return self.pairs_top8 + self.pairs_top_p + self.pairs_near_gt + self.pairs_random


@dataclass(frozen=True, eq=False)
class QueryView:
    """One rendered query crop with its ground truth.

    rgb : (S, S, 3) uint8 BGR crop; visible : (S, S) bool, visible object pixels.
    geometry : (S, S, 3) float32 mm, object coordinates (0 where the object is absent).
    cam_from_obj : (4, 4) mm; K : (3, 3) crop camera.
    """

    rgb: np.ndarray
    visible: np.ndarray
    geometry: np.ndarray
    cam_from_obj: np.ndarray
    K: np.ndarray


def object_set(split: Literal["train", "heldout"], *, n_procedural: int, n_urdf: int, everyday: bool = True,
               seed: int = 0) -> list:
    """Objects for training or held-out evaluation, disjoint between the two.

    Parameters
    ----------
    split : "train" (pybullet everyday meshes when ``everyday``, random_urdfs ids < 500, procedural
        shapes of stream 0) or "heldout" (random_urdfs ids >= 500, procedural shapes of stream 1).
    n_procedural, n_urdf : how many of each.
    seed : picks the random_urdfs ids and the shapes; the split stays disjoint for every seed.
    """
    if split not in ("train", "heldout"):
        raise InputError(f"split: expected 'train' or 'heldout', got {split!r}")
    streams = np.random.default_rng(seed).spawn(4)
    proc_rng = streams[0] if split == "train" else streams[1]
    pick_rng = streams[2] if split == "train" else streams[3]
    photos = load_photos()
    objects = procedural_objects(n_procedural, proc_rng, diameter_range=SYNTH_DIAMETER_RANGE_MM, texture_size=256,
                                 photos=photos)
    if n_urdf or (everyday and split == "train"):
        try:
            from ..synth import load_mesh_objects, pybullet_mesh_paths

            urdfs = sorted(pybullet_mesh_paths("random_urdfs"))
            pool = urdfs[:_URDF_SPLIT] if split == "train" else urdfs[_URDF_SPLIT:]
            paths = [pool[i] for i in pick_rng.choice(len(pool), size=min(n_urdf, len(pool)), replace=False)]
            if everyday and split == "train":
                paths = sorted(pybullet_mesh_paths("objects")) + paths
            objects += load_mesh_objects(paths, units="m", diameter_range=SYNTH_DIAMETER_RANGE_MM, rng=pick_rng,
                                         argname="pybullet", symmetries=False)  # training reads no symmetries
        except InputError as exc:  # pybullet absent: procedural shapes only
            log.warning("no pybullet meshes (%s); using procedural shapes only", exc)
    return objects


def rotation_errors_deg(R_gt: np.ndarray, template_R: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotation error (A, N) degrees of every candidate ``Rz(angle) @ R_n`` against ``R_gt`` (3, 3)."""
    B = R_gt[None] @ np.transpose(template_R, (0, 2, 1))  # (N, 3, 3): R_gt R_n^T
    Rz = np.stack([rotation_about_z(a) for a in angles])  # (A, 3, 3)
    tr = np.einsum("aij,nij->an", Rz, B)  # trace(Rz^T R_gt R_n^T)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def _jitter_box(bbox: np.ndarray, rng, jitter: float) -> np.ndarray:
    x, y, w, h = bbox
    s = 1.0 + rng.uniform(-jitter, jitter)
    cx = x + 0.5 * w + rng.uniform(-jitter, jitter) * w
    cy = y + 0.5 * h + rng.uniform(-jitter, jitter) * h
    return np.array([cx - 0.5 * w * s, cy - 0.5 * h * s, max(w * s, 2.0), max(h * s, 2.0)])


def sample_query(renderer: Renderer, obj: SynthObject, rng, *, config: PairConfig, synth: SynthConfig,
                 photos: Sequence[np.ndarray], distractors: Sequence[SynthObject]) -> Optional[QueryView]:
    """Render one query of ``obj`` and crop it as the estimator would; None when too little is visible."""
    image = render_image(renderer, [obj], synth, rng, distractors=distractors, photos=photos)
    inst = image.instances[0]
    if int(inst.mask_visib.sum()) < config.min_visible_px:
        return None
    bbox = _jitter_box(bbox_from_mask(inst.mask_visib), rng, config.box_jitter)
    crop = make_crop(bbox, image.K, size=config.crop_size, enlarge=config.crop_enlarge)
    S = config.crop_size
    rgb = crop_image(image.rgb, crop)
    visible = crop_image(inst.mask_visib, crop, interpolation=cv2.INTER_NEAREST)
    ren = renderer.render(obj.mesh, inst.cam_from_obj, crop.K, (S, S), color=False)
    return QueryView(rgb, visible & ren.mask, ren.geometry, inst.cam_from_obj, crop.K)


def _choose_pairs(scores: np.ndarray, rot_err: np.ndarray, config: PairConfig, rng) -> np.ndarray:
    """Flat (angle * N + template) indices of the pairs to label, without repeats."""
    order = np.argsort(-scores.ravel())
    top8, rest = order[:8], order[8:config.top_p]
    near = np.flatnonzero(rot_err.ravel() < config.near_gt_deg)
    picks = [rng.choice(top8, size=min(config.pairs_top8, len(top8)), replace=False),
             rng.choice(rest, size=min(config.pairs_top_p, len(rest)), replace=False),
             rng.choice(near, size=min(config.pairs_near_gt, len(near)), replace=False) if len(near) else [],
             rng.choice(scores.size, size=config.pairs_random, replace=False)]
    return np.unique(np.concatenate([np.asarray(p, np.int64) for p in picks]))


@dataclass(frozen=True)
class _PairContext:
    """What labelling the pairs of one object's queries needs: its bank, the template renders (and their
    normalised gray), the classical selector, the flow, the in-plane angles and the diameter (mm)."""

    bank: object
    tpl: list
    t_norm: list
    classical: ClassicalSelector
    flow: FlowEstimator
    angles: np.ndarray
    diameter: float


def _add_query_pairs(out: dict, q: QueryView, ctx: _PairContext, config: PairConfig, rng) -> None:
    """Choose the pairs of one query, label each, and append them to the lists of ``out``."""
    bank, angles = ctx.bank, ctx.angles
    # Half the queries are scored with their mask, half with the box only (both happen at run time).
    mask = q.visible if rng.random() < 0.5 else None
    scores = ctx.classical.score(QueryCrop(q.rgb, mask), bank.features, angles)
    rot_err = rotation_errors_deg(q.cam_from_obj[:3, :3], bank.cam_from_obj[:, :3, :3], angles)
    ranks = np.empty(scores.size, np.int64)
    ranks[np.argsort(-scores.ravel())] = np.arange(scores.size)
    q_norm = normalized_gray(q.rgb)
    for flat in _choose_pairs(scores, rot_err, config, rng):
        a, n = divmod(int(flat), scores.shape[1])
        g_rot, v_rot = rotated_query_geometry(q.geometry, q.visible, angles[a])
        f_gt, co = gt_flow(g_rot, v_rot, bank.cam_from_obj[n], bank.K[n], ctx.tpl[n].depth, ctx.tpl[n].mask,
                           depth_tol_mm=max(2.0, 0.02 * ctx.diameter))
        lab = label_pair(rotate_about_center(q_norm, angles[a]), ctx.t_norm[n], f_gt, co, v_rot, ctx.flow)
        out["query"].append(network_input(q.rgb, float(angles[a]), config.input_size, normalized=q_norm))
        out["template"].append(n)
        out["angle"].append(angles[a])
        out["label"].append(lab.accurate)
        out["epe"].append(min(lab.epe_median, 1e3))
        out["covisible"].append(lab.covisible)
        out["rot_err"].append(rot_err[a, n])
        out["rank"].append(ranks[flat])


def make_object_pairs(obj: SynthObject, seed, config: PairConfig = PairConfig()) -> dict:
    """All pairs of one object (one renderer, one template bank).

    Returns
    -------
    dict of arrays: ``templates`` (N, 4, s, s) uint8 network inputs; per pair ``query`` (P, 4, s, s)
    uint8, ``template`` (P,) int, ``angle`` (P,) rad, ``label`` (P,) bool, ``epe`` (P,), ``covisible``
    (P,), ``rot_err`` (P,) deg, ``rank`` (P,) classical rank; ``seconds``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    synth = SynthConfig(objects_per_image=1, distractors=int(rng.integers(0, 3)), size_fraction=(0.2, 0.5))
    photos = load_photos()
    distractors = procedural_objects(4, rng, diameter_range=(40.0, 200.0), texture_size=128, photos=photos)
    classical = ClassicalSelector()
    flow = FlowEstimator(preset=config.flow_preset)
    angles = inplane_angles(config.n_inplane)
    S, s = config.crop_size, config.input_size
    out = {k: [] for k in ("query", "template", "angle", "label", "epe", "covisible", "rot_err", "rank")}
    with Renderer() as renderer:
        bank = build_template_bank(obj.mesh, renderer, classical,
                                   TemplateParams(config.n_templates, S, config.crop_enlarge), use_cache=False)
        tpl = renderer.render_many(obj.mesh, list(bank.cam_from_obj), bank.K, (S, S), light=TEMPLATE_LIGHT)
        templates = np.stack([network_input(t.rgb, 0.0, s) for t in tpl])
        ctx = _PairContext(bank, tpl, [normalized_gray(t.rgb) for t in tpl], classical, flow, angles,
                           obj.mesh.diameter)
        for _ in range(config.queries_per_object):
            q = None
            for _attempt in range(5):
                q = sample_query(renderer, obj, rng, config=config, synth=synth, photos=photos,
                                 distractors=distractors)
                if q is not None:
                    break
            if q is not None:
                _add_query_pairs(out, q, ctx, config, rng)
    res = {k: np.asarray(v) for k, v in out.items()}
    if len(res["query"]) == 0:
        res["query"] = np.zeros((0, 4, s, s), np.uint8)
    res["templates"] = templates
    res["seconds"] = time.perf_counter() - t0
    return res


def _object_task(args):
    obj, seed, config = args
    return make_object_pairs(obj, seed, config)


def generate_pairs(objects: Sequence[SynthObject], *, seed: int, config: PairConfig = PairConfig(),
                   workers: int = 1, on_object=None) -> dict:
    """Pairs of every object, concatenated; ``pair_object`` and ``template`` index into ``templates``.

    Parameters
    ----------
    objects : the object set (see :func:`object_set`).
    seed : one seed per run; object ``i`` uses the ``i``-th spawned stream (same seed, same data,
        whatever ``workers``).
    workers : processes (each with its own GL context).
    on_object : callable(done, total, seconds), progress hook.

    Returns
    -------
    dict of arrays: ``templates`` (O, N, 4, s, s) uint8, ``query`` (P, 4, s, s) uint8, ``pair_object`` (P,),
    ``template``, ``angle``, ``label``, ``epe``, ``covisible``, ``rot_err``, ``rank`` (P,), ``object_source``
    (O,) str, ``config`` (JSON of ``config``).
    """
    import json

    seeds = np.random.SeedSequence(seed).spawn(len(objects))
    tasks = [(o, sq, config) for o, sq in zip(objects, seeds)]
    results = []
    if workers <= 1:
        for i, t in enumerate(tasks):
            results.append(_object_task(t))
            if on_object:
                on_object(i + 1, len(tasks), results[-1]["seconds"])
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            for i, r in enumerate(ex.map(_object_task, tasks)):
                results.append(r)
                if on_object:
                    on_object(i + 1, len(tasks), r["seconds"])
    keys = ("query", "template", "angle", "label", "epe", "covisible", "rot_err", "rank")
    data = {k: np.concatenate([r[k] for r in results]) for k in keys}
    data["pair_object"] = np.concatenate([np.full(len(r["template"]), i, np.int64) for i, r in enumerate(results)])
    data["templates"] = np.stack([r["templates"] for r in results])
    data["object_source"] = np.array([o.source for o in objects])
    data["config"] = np.array(json.dumps(asdict(config)))
    data["label"] = data["label"].astype(bool)
    return data
