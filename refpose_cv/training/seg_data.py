"""Training data of the box segmenter (``box_mask="learned"``): box crops and the visible mask in them.

A query is rendered as the selection head's hard queries are (:data:`~refpose_cv.training.head_data.HARD_QUERIES`:
a training object over a photo or procedural background, other meshes as clutter and occluders, small
objects, light, a lower effective resolution, JPEG), its visible mask's box is jittered like a detector's, and
the crop is cut as the runtime cuts a box-only query's crop for its mask (:func:`refpose_cv.boxseg.box_crop`:
the box enlarged 1.4, 128 px). Stored per query: the crop (S, S, 3) uint8 BGR, the box's prior (S, S) uint8
(1 inside the box), the visible mask's share of each crop pixel (S, S) uint8 (0..255), and the frozen
encoder's ``feat8``/``feat16`` of the crop (float16; computed ONCE here, so training runs the decoder only).

Objects: :func:`refpose_cv.training.data.object_set` ("train") only, never a BOP set's; its pybullet everyday
meshes include the synthetic bench's bunny and torus (``refpose_cv.training.refine_data.BENCH_EVERYDAY``).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..atomic import write_npz_atomic
from ..boxseg import SegmenterParams, box_crop, box_prior
from ..crop import crop_image
from ..encoder import AppearanceEncoder
from ..errors import InputError
from ..render import Renderer
from ..synth import load_photos
from .head_data import (HARD_QUERIES, HeadDataConfig, _distractor_pool, object_parts, query_synth_config,
                        render_scene_query)

__all__ = ["SegDataConfig", "generate_seg_data", "make_object_seg_queries", "seg_head_config"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SegDataConfig:
    """How the segmenter's training crops are rendered (the scene recipe is :data:`HARD_QUERIES`)."""

    queries_per_object: int = 60
    """Rendered queries per training object."""
    size_fraction: tuple = (0.08, 0.5)
    """Projected object diameter / image height (uniform), at 640 x 480."""
    box_jitter: float = 0.08
    """Detector jitter of the box (fraction of its size, uniform +-)."""
    min_visible_px: int = 150
    """Queries with fewer visible pixels are redrawn."""
    min_visible_fraction: float = 0.3
    """Queries whose visible mask is a smaller share of the silhouette are redrawn."""


def seg_head_config(config: SegDataConfig, seed: int) -> HeadDataConfig:
    """The :class:`HeadDataConfig` of the hard queries with the segmenter's size, jitter and visibility."""
    return replace(HeadDataConfig(**HARD_QUERIES), seed=int(seed), size_fraction=tuple(config.size_fraction),
                   box_jitter=config.box_jitter, min_visible_px=config.min_visible_px,
                   min_visible_fraction=config.min_visible_fraction)


def _render_seg_query(renderer, obj, rng, hc: HeadDataConfig, synth, photos, distractors,
                      params: SegmenterParams) -> Optional[tuple]:
    """(crop (S, S, 3) uint8 BGR, prior (S, S) uint8, target (S, S) uint8 0..255) of one query, or None."""
    scene = render_scene_query(renderer, obj, rng, hc, synth, photos, distractors)
    if scene is None:
        return None
    rgb, _, bbox, inst = scene
    cropped = box_crop(rgb, bbox, params)
    if cropped is None:
        return None
    crop_rgb, crop, rect = cropped
    target = crop_image(inst.mask_visib.astype(np.float32), crop, interpolation=cv2.INTER_LINEAR)
    return crop_rgb, box_prior(rect, params.size), np.round(np.clip(target, 0, 1) * 255).astype(np.uint8)


def make_object_seg_queries(obj, seed, config: SegDataConfig, *, others=(), threads: int = 1,
                            params: SegmenterParams = SegmenterParams()) -> dict:
    """All segmenter queries of one training object (one renderer, one encoder session).

    Parameters
    ----------
    obj : SynthObject, the training object; others : the other training objects (clutter pool).
    seed : numpy SeedSequence or int of the renders.
    config : SegDataConfig; threads : onnxruntime threads; params : the runtime crop (size S, enlarge).

    Returns
    -------
    dict: ``crop`` (Q, S, S, 3) uint8 BGR, ``prior`` (Q, S, S) uint8, ``target`` (Q, S, S) uint8 (255: all
    visible object), ``feat8`` (Q, 32, S/8, S/8) and ``feat16`` (Q, 96, S/16, S/16) float16, ``seconds``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    hc = seg_head_config(config, 0)
    lo, hi = (int(v) for v in hc.distractors)
    photos = load_photos()
    distractors = _distractor_pool(obj, list(others), rng, hc, photos)
    recs = []
    with Renderer() as renderer:
        for _ in range(config.queries_per_object):
            synth = query_synth_config(hc, rng.integers(lo, hi + 1))
            for _attempt in range(5):
                q = _render_seg_query(renderer, obj, rng, hc, synth, photos, distractors, params)
                if q is not None:
                    recs.append(q)
                    break
    out = {"crop": np.stack([r[0] for r in recs]), "prior": np.stack([r[1] for r in recs]),
           "target": np.stack([r[2] for r in recs])}
    with AppearanceEncoder(input_size=params.size, intra_op_num_threads=threads) as enc:
        maps = enc.encode_maps(out["crop"])
    out.update(feat8=maps["feat8"].astype(np.float16), feat16=maps["feat16"].astype(np.float16))
    out["seconds"] = time.perf_counter() - t0
    return out


_KEYS = ("crop", "prior", "target", "feat8", "feat16")


def generate_seg_data(path, config: SegDataConfig, *, objects=None, seed: int = 0, threads: int = 1,
                      max_seconds: Optional[float] = None, on_object=None) -> Path:
    """Render every training object's segmenter queries and write them to ``path`` (.npz), resuming by object.

    Each object's queries go to ``<path>.parts/obj_XXXX.npz`` as they are done (an interrupted run goes on);
    they are then concatenated into ``path`` with ``query_object`` (Q,) int64 and ``seconds`` (float, the
    generation's total). ``objects`` defaults to ``object_set("train", n_procedural=30, n_urdf=30, seed=seed)``
    (all 74 training objects); with ``max_seconds`` no object is started after that much wall time;
    ``on_object(done, total, seconds)`` reports progress. Parts of another configuration in the folder raise
    :class:`InputError`.
    """
    from .data import object_set

    path = Path(path)
    if objects is None:
        objects = object_set("train", n_procedural=30, n_urdf=30, seed=seed)
    objects = list(objects)
    parts = path.with_name(path.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    stamp = parts / "config.json"
    cfg = json.dumps({**asdict(config), "seed": int(seed), "n_objects": len(objects)}, sort_keys=True)
    if stamp.is_file() and stamp.read_text() != cfg:
        raise InputError(f"path: {parts} holds queries of another configuration; use another folder")
    stamp.write_text(cfg)
    seeds = np.random.SeedSequence(int(seed) + 1000).spawn(len(objects))
    results = object_parts(parts, objects, seeds,
                           lambda obj, sq: make_object_seg_queries(obj, sq, config, others=objects, threads=threads),
                           max_seconds=max_seconds, on_object=on_object)
    if not results:
        raise InputError("max_seconds: no object was rendered in the time given")
    data = {k: np.concatenate([r[k] for r in results]) for k in _KEYS}
    data["query_object"] = np.concatenate([np.full(len(r["crop"]), i, np.int64) for i, r in enumerate(results)])
    data["seconds"] = np.array(sum(float(r["seconds"]) for r in results))
    data["config"] = np.array(cfg)
    write_npz_atomic(path, data)
    return path
