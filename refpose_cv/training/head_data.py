"""Training data of the selection head: rendered queries, the encoder selector's top-K pairs, their labels.

A query is rendered as :func:`refpose_cv.training.data.sample_query` renders them (a training object at a
uniform random rotation over a photo or procedural background, light, occluders, sensor effects, detector
jitter), and cropped as the estimator crops. Half the queries keep their visible mask, half only their box
with the GrabCut estimate the estimator makes (``box_mask="grabcut"``). The frozen encoder runs ONCE here:
what is stored per pair is the head's input (:func:`~refpose_cv.selection.encoder_head.pair_inputs`, float16),
so training runs the head only.

Pairs: the training-free encoder selector's top-K of each query (the pairs the head re-ranks at run time:
hard negatives by construction). A pair is positive when ``Rz(angle) R_template``, turned onto the crop's
ray as ``bop diagnose`` does, is within ``positive_deg`` of the truth.

Objects: :func:`refpose_cv.training.data.object_set` ("train": pybullet_data's everyday meshes, random_urdfs
ids < 500 and procedural shapes), never a benchmark's or a BOP set's objects.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..atomic import write_npz_atomic
from ..config import TemplateParams
from ..crop import bbox_from_mask, crop_image, make_crop
from ..diagnose import ray_rotation
from ..encoder import AppearanceEncoder
from ..errors import InputError
from ..geometry import rotation_about_z
from ..objmask import box_object_mask
from ..render import Renderer
from ..selection.base import QueryCrop, inplane_angles
from ..selection.encoder_head import pair_inputs, top_pairs
from ..selection.encoder_selector import EncoderSelector, standardize
from ..synth import SynthConfig, load_photos, procedural_objects, render_image
from ..templates import build_template_bank
from .data import _jitter_box

__all__ = ["HeadDataConfig", "make_object_queries", "generate_head_data", "candidate_errors_deg"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HeadDataConfig:
    """How the selection head's training queries are rendered and which pairs are kept."""

    n_objects_procedural: int = 30
    """Procedural training shapes (with the pybullet everyday meshes and ``n_objects_urdf`` random_urdfs)."""
    n_objects_urdf: int = 30
    """random_urdfs meshes (ids < 500) among the training objects."""
    everyday: bool = True
    """Include pybullet_data's everyday meshes."""
    queries_per_object: int = 40
    """Rendered queries per object."""
    top_k: int = 32
    """Training-free top-K pairs kept per query (the pairs the head re-ranks)."""
    n_templates: int = 128
    """[N] templates per object (as the estimator)."""
    n_inplane: int = 36
    """In-plane angles A (as the estimator)."""
    crop_size: int = 256
    """Crop side S (as the estimator)."""
    crop_enlarge: float = 1.4
    """Crop side / box side (as the estimator)."""
    mask_fraction: float = 0.5
    """Fraction of queries that keep their visible mask; the others get the GrabCut estimate from the box."""
    positive_deg: float = 15.0
    """A pair within this rotation error of the truth is positive (the hit criterion of ``bop diagnose``)."""
    box_jitter: float = 0.08
    """Detector jitter: box centre shift and size change, fraction of the box size (uniform, +-)."""
    min_visible_px: int = 400
    """Queries with fewer visible pixels are redrawn."""
    seed: int = 0
    """Objects and renders."""


def candidate_errors_deg(R_gt: np.ndarray, template_R: np.ndarray, angles: np.ndarray, a_idx: np.ndarray,
                         n_idx: np.ndarray, K_crop: np.ndarray, size: int) -> np.ndarray:
    """Rotation errors (K,) degrees of candidates ``ray @ Rz(angle) @ R_n`` against ``R_gt`` (as diagnose counts)."""
    ray = ray_rotation(K_crop, size)
    R = np.stack([ray @ rotation_about_z(angles[a]) @ template_R[n] for a, n in zip(a_idx, n_idx)])
    tr = np.einsum("kij,ij->k", R, np.asarray(R_gt, np.float64))
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def _render_query(renderer, obj, rng, config: HeadDataConfig, synth, photos, distractors) -> Optional[tuple]:
    """One query: (QueryCrop, crop K, cam_from_obj (4, 4) of the truth, has_mask), or None when too little is visible."""
    image = render_image(renderer, [obj], synth, rng, distractors=distractors, photos=photos)
    inst = image.instances[0]
    if int(inst.mask_visib.sum()) < config.min_visible_px:
        return None
    bbox = _jitter_box(bbox_from_mask(inst.mask_visib), rng, config.box_jitter)
    H, W = image.rgb.shape[:2]
    x0, y0 = max(0.0, bbox[0]), max(0.0, bbox[1])
    bbox = np.array([x0, y0, min(bbox[0] + bbox[2], W - 1) - x0, min(bbox[1] + bbox[3], H - 1) - y0])
    if bbox[2] < 4 or bbox[3] < 4:
        return None
    has_mask = bool(rng.random() < config.mask_fraction)
    mask = inst.mask_visib if has_mask else box_object_mask(image.rgb, bbox)
    crop = make_crop(bbox, image.K, size=config.crop_size, enlarge=config.crop_enlarge)
    q_mask = None if mask is None else crop_image(mask, crop, interpolation=cv2.INTER_NEAREST).astype(bool)
    return QueryCrop(crop_image(image.rgb, crop), q_mask), crop.K, inst.cam_from_obj, has_mask


def _query_record(selector: EncoderSelector, bank, q: tuple, angles: np.ndarray, config: HeadDataConfig) -> dict:
    """The top-K pairs of one query: head inputs (K, 27, h, w) float16, labels, errors, training-free scores."""
    query, K_crop, gt, has_mask = q
    qf = selector.query_features(query, angles)
    base = selector.score_query_features(qf, bank.features)
    top = top_pairs(base, config.top_k)
    a, n = np.divmod(top, base.shape[1])
    unit, weight = qf["feat16"]
    x = pair_inputs(unit, weight, bank.features["enc_feat_feat16"], bank.features["enc_mask_feat16"], a, n,
                    side=selector.encoder.feature_size)
    err = candidate_errors_deg(gt[:3, :3], bank.cam_from_obj[:, :3, :3], angles, a, n, K_crop, config.crop_size)
    return {"inputs": x.astype(np.float16), "err": err.astype(np.float32),
            "base_z": standardize(base).ravel()[top], "has_mask": has_mask}


def make_object_queries(obj, seed, config: HeadDataConfig, *, threads: int = 1) -> dict:
    """All queries of one object (one renderer, one template bank, one encoder session).

    Returns
    -------
    dict: ``inputs`` (Q, K, 27, h, w) float16, ``err`` (Q, K) float32 degrees, ``base_z`` (Q, K) float32,
    ``has_mask`` (Q,) bool, ``seconds``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    synth = SynthConfig(objects_per_image=1, distractors=int(rng.integers(0, 3)), size_fraction=(0.2, 0.5))
    photos = load_photos()
    distractors = procedural_objects(4, rng, diameter_range=(40.0, 200.0), texture_size=128, photos=photos)
    angles = inplane_angles(config.n_inplane)
    recs = []
    with EncoderSelector(AppearanceEncoder(intra_op_num_threads=threads)) as selector, Renderer() as renderer:
        bank = build_template_bank(obj.mesh, renderer, selector,
                                   TemplateParams(config.n_templates, config.crop_size, config.crop_enlarge),
                                   use_cache=False)
        for _ in range(config.queries_per_object):
            for _attempt in range(5):
                q = _render_query(renderer, obj, rng, config, synth, photos, distractors)
                if q is not None:
                    recs.append(_query_record(selector, bank, q, angles, config))
                    break
    out = {k: np.stack([r[k] for r in recs]) for k in ("inputs", "err", "base_z", "has_mask")}
    out["seconds"] = time.perf_counter() - t0
    return out


def generate_head_data(path, config: HeadDataConfig, *, objects=None, on_object=None, threads: int = 1,
                       max_seconds: Optional[float] = None, max_objects: Optional[int] = None,
                       make_queries=make_object_queries) -> Path:
    """Render every training object's queries and write them to ``path`` (.npz), resuming object by object.

    Each object's queries go to ``<path>.parts/obj_XXXX.npz`` as they are done, so an interrupted run
    continues where it stopped; the parts are then concatenated into ``path`` with ``query_object`` (Q,).
    ``objects`` defaults to ``object_set("train", ...)`` with the config's counts; ``on_object(done, total,
    seconds)`` reports progress. With ``max_seconds``, no new object is started after that much wall time
    (the objects done so far are written; a later call goes on). ``max_objects`` keeps the first objects only.
    ``make_queries(obj, seed, config, threads=)``: one object's records (default :func:`make_object_queries`;
    the verifier's data, :mod:`refpose_cv.training.verifier_data`, passes its own).
    """
    from .data import object_set

    path = Path(path)
    if objects is None:
        objects = object_set("train", n_procedural=config.n_objects_procedural, n_urdf=config.n_objects_urdf,
                             everyday=config.everyday, seed=config.seed)
    objects = list(objects)[:max_objects]
    parts = path.with_name(path.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    # Parts of another configuration must not be mixed in.
    stamp, cfg_json = parts / "config.json", json.dumps(asdict(config), sort_keys=True)
    if stamp.is_file() and stamp.read_text() != cfg_json:
        raise InputError(f"path: {parts} holds queries of another configuration ({stamp.read_text()}); "
                         "use another folder")
    stamp.write_text(cfg_json)
    seeds = np.random.SeedSequence(config.seed).spawn(len(objects))
    results, t0 = [], time.perf_counter()
    for i, (obj, sq) in enumerate(zip(objects, seeds)):
        part = parts / f"obj_{i:04d}.npz"
        if not part.is_file():
            if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
                log.info("stopping after %d of %d objects (max_seconds)", i, len(objects))
                break
            res = make_queries(obj, sq, config, threads=threads)
            write_npz_atomic(part, res)
        with np.load(part) as z:
            results.append({k: z[k] for k in z.files})
        if on_object:
            on_object(i + 1, len(objects), float(results[-1]["seconds"]))
    data = {k: np.concatenate([r[k] for r in results]) for k in ("inputs", "err", "base_z", "has_mask")}
    data["query_object"] = np.concatenate([np.full(len(r["err"]), i, np.int64) for i, r in enumerate(results)])
    data["object_source"] = np.array([o.source for o in objects[:len(results)]])
    data["config"] = np.array(json.dumps(asdict(config)))
    write_npz_atomic(path, data)
    return path
