"""Training data of the box segmenter (``box_mask="learned"``): box crops and the visible mask in them.

A query is rendered as the selection head's hard queries are (:data:`~refpose_cv.training.head_data.HARD_QUERIES`:
a training object over a photo or procedural background, other meshes as clutter and occluders, small
objects, light, a lower effective resolution, JPEG), its visible mask's box is jittered like a detector's, and
the crop is cut as the runtime cuts a box-only query's crop for its mask (:func:`refpose_cv.boxseg.box_crop`:
the box enlarged 1.4, 128 px). Stored per query: the crop (S, S, 3) uint8 BGR, the box's prior (S, S) uint8
(1 inside the box), the visible mask's share of each crop pixel (S, S) uint8 (0..255), and the frozen
encoder's ``feat8``/``feat16`` of the crop (float16; computed ONCE here, so training runs the decoder only).

:data:`V2_DATA` (the box segmenter v2's hard crops, ``refpose train segmenter --hard``) adds the region errors
of the first segmenter's masks: distractors in the object's own texture or colours and a twin of the object
(:mod:`refpose_cv.training.look_alike`), more and larger occluders, and loosened boxes.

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
from ..crop import bbox_from_mask, crop_image
from ..encoder import AppearanceEncoder
from ..errors import InputError
from ..render import Renderer
from ..synth import load_photos
from .data import _jitter_box
from .head_data import (HARD_QUERIES, HeadDataConfig, _distractor_pool, object_parts, query_synth_config,
                        render_scene_query)
from .look_alike import look_alike_pool

__all__ = ["SegDataConfig", "V2_DATA", "generate_seg_data", "make_object_seg_queries", "seg_head_config"]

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
    distractors: tuple = (1, 5)
    """Distractors per query (uniform integer range, inclusive; :data:`HARD_QUERIES`'s by default)."""
    distractor_size_fraction: tuple = (0.08, 0.25)
    """Projected diameter of distractors / image height (uniform; :class:`~refpose_cv.synth.SynthConfig`'s)."""
    occluder_prob: float = 0.85
    """Probability that a distractor is placed in front of the object."""
    look_alikes: int = 0
    """Distractors added to each object's pool in the object's own texture or colours
    (:func:`~refpose_cv.training.look_alike.look_alike_pool`; v2's hard clutter)."""
    twin: bool = False
    """Also the object itself in its distractor pool (a second instance as clutter)."""
    crops_per_render: int = 1
    """Crops cut from each rendered query, each with its own box drawn from the visible mask (the first with
    the scene's box)."""
    loose_box_prob: float = 0.0
    """Probability that a crop's box is loosened: each side moved out by ``loose_box_grow`` of the box's size."""
    loose_box_grow: tuple = (0.0, 0.3)
    """Range (uniform, per side) of a loosened box's growth, fraction of its width / height."""

    def __post_init__(self):
        if self.crops_per_render < 1 or self.look_alikes < 0 or not 0.0 <= self.loose_box_prob <= 1.0:
            raise InputError(f"SegDataConfig: expected crops_per_render >= 1, look_alikes >= 0, "
                             f"0 <= loose_box_prob <= 1, got {self}")


V2_DATA = dict(queries_per_object=96, distractors=(2, 7), distractor_size_fraction=(0.1, 0.45), occluder_prob=0.9,
               look_alikes=4, twin=True, crops_per_render=2, loose_box_prob=0.5, min_visible_fraction=0.2,
               box_jitter=0.1)
"""The :class:`SegDataConfig` changes of the box segmenter v2's data (``refpose train segmenter --hard``):
object-coloured clutter and a twin, more and larger occluders, loose boxes, two crops per render."""


def seg_head_config(config: SegDataConfig, seed: int) -> HeadDataConfig:
    """The :class:`HeadDataConfig` of the hard queries with the segmenter's size, jitter and visibility."""
    return replace(HeadDataConfig(**HARD_QUERIES), seed=int(seed), size_fraction=tuple(config.size_fraction),
                   box_jitter=config.box_jitter, min_visible_px=config.min_visible_px,
                   min_visible_fraction=config.min_visible_fraction, distractors=tuple(config.distractors),
                   occluder_prob=config.occluder_prob)


def _query_box(inst, rng, hc: HeadDataConfig, config: SegDataConfig, hw: tuple) -> np.ndarray:
    """Another detection box [x, y, w, h] px of the instance: its visible mask's box jittered, then loosened with
    ``config.loose_box_prob``, clipped to the (H, W) image."""
    x, y, w, h = _jitter_box(bbox_from_mask(inst.mask_visib), rng, hc.box_jitter)
    if config.loose_box_prob > 0 and rng.random() < config.loose_box_prob:
        g = rng.uniform(*config.loose_box_grow, size=4)
        x, y, w, h = x - g[0] * w, y - g[1] * h, w * (1 + g[0] + g[2]), h * (1 + g[1] + g[3])
    x0, y0 = max(0.0, x), max(0.0, y)
    return np.array([x0, y0, min(x + w, hw[1] - 1) - x0, min(y + h, hw[0] - 1) - y0])


def _seg_crop(rgb, bbox, inst, params: SegmenterParams) -> Optional[tuple]:
    """(crop (S, S, 3) uint8 BGR, prior (S, S) uint8, target (S, S) uint8 0..255) of one box, or None."""
    if bbox[2] < 4 or bbox[3] < 4:
        return None
    cropped = box_crop(rgb, bbox, params)
    if cropped is None:
        return None
    crop_rgb, crop, rect = cropped
    target = crop_image(inst.mask_visib.astype(np.float32), crop, interpolation=cv2.INTER_LINEAR)
    return crop_rgb, box_prior(rect, params.size), np.round(np.clip(target, 0, 1) * 255).astype(np.uint8)


def _render_seg_query(renderer, obj, rng, hc: HeadDataConfig, synth, photos, distractors,
                      params: SegmenterParams, config: SegDataConfig) -> list:
    """The crops (:func:`_seg_crop` tuples) of one rendered query (``config.crops_per_render`` boxes; the first
    the scene's box, loosened only when there are more), an empty list when too little is visible."""
    scene = render_scene_query(renderer, obj, rng, hc, synth, photos, distractors)
    if scene is None:
        return []
    rgb, _, bbox, inst = scene
    boxes = [bbox] + [_query_box(inst, rng, hc, config, rgb.shape[:2]) for _ in range(config.crops_per_render - 1)]
    return [c for c in (_seg_crop(rgb, b, inst, params) for b in boxes) if c is not None]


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
    if config.look_alikes or config.twin:
        distractors = look_alike_pool(obj, distractors, config.look_alikes, rng, twin=config.twin)
    recs = []
    with Renderer() as renderer:
        for _ in range(config.queries_per_object):
            synth = replace(query_synth_config(hc, rng.integers(lo, hi + 1)),
                            distractor_size_fraction=tuple(config.distractor_size_fraction))
            for _attempt in range(5):
                q = _render_seg_query(renderer, obj, rng, hc, synth, photos, distractors, params, config)
                if q:
                    recs.extend(q)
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
