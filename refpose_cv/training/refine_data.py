"""Training pairs of the learned refiner (geometry and relative-pose networks); numpy, no torch.

A pair is made the way the refiner meets its input: the query is a synthetic scene (``render_image``:
photo or procedural background, random light, occluders, colour / gamma / blur / noise) with the object
at its ground-truth pose; the reference is the object rendered at a perturbed pose (rotation up to
``max_rot_deg`` about a random axis, translation up to ``max_trans_rel`` of the diameter in a random
direction: the range the coarse stage delivers). Both are cropped around the reference's projection
exactly as :mod:`refpose_cv.refine_views` crops at run time.

Objects: the template classifier's training objects (:func:`refpose_cv.training.data.object_set`,
split "train": pybullet_data everyday meshes, random_urdfs ids < 500, procedural stream 0), none of the
benchmark's.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..atomic import write_npz_atomic
from ..posenc import normalize_coords
from ..refine_views import NET_ENLARGE, NET_SIZE, query_image, reference_crops, render_reference
from ..render import Renderer
from ..synth import SynthConfig, load_photos, procedural_objects, render_image
from ..crop import crop_image
from .data import object_set

__all__ = ["BENCH_EVERYDAY", "RefinePairConfig", "perturb_pose", "make_pairs", "prepare_refine_pairs", "smoke_pair_config",
           "heldout_refine_scenes"]

#: Everyday meshes the benchmark draws (``refpose bench``, seed 50): never trained on.
BENCH_EVERYDAY = ("bunny.obj", "torus/torus_textured.obj")


@dataclass(frozen=True)
class RefinePairConfig:
    """How refiner training pairs are made."""

    n_procedural: int = 10
    """Procedural training shapes."""
    n_urdf: int = 12
    """random_urdfs training shapes (ids < 500)."""
    everyday: bool = True
    """Add pybullet_data's everyday meshes."""
    pairs_per_object: int = 40
    """Pairs per object."""
    max_rot_deg: float = 18.0
    """Largest rotation of the reference from the ground truth, degrees (uniform in [0, max])."""
    max_trans_rel: float = 0.10
    """Largest translation of the reference, fraction of the object's diameter (uniform in the ball)."""
    size: int = NET_SIZE
    """Network crop side, pixels."""
    enlarge: float = NET_ENLARGE
    """Crop side / projected box side."""
    min_visible_px: int = 60
    """Pairs whose query shows fewer visible object pixels in the crop are redrawn."""
    seed: int = 0
    """Seeds the objects and the renders."""
    exclude: tuple = BENCH_EVERYDAY
    """Everyday meshes left out (path endings): those ``refpose bench`` evaluates on."""


def smoke_pair_config(seed: int = 0) -> RefinePairConfig:
    """Two procedural objects, four pairs each: seconds."""
    return RefinePairConfig(n_procedural=2, n_urdf=0, everyday=False, pairs_per_object=4, seed=seed)


def perturb_pose(cam_from_obj: np.ndarray, diameter: float, rng, *, max_rot_deg: float,
                 max_trans_rel: float) -> np.ndarray:
    """A pose near ``cam_from_obj`` (4, 4) mm: camera-frame rotation about a random axis, translation in a ball."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0.0, max_rot_deg))
    R_d, _ = cv2.Rodrigues(axis * angle)
    d = rng.normal(size=3)
    d *= rng.uniform(0.0, 1.0) ** (1.0 / 3.0) * max_trans_rel * diameter / np.linalg.norm(d)
    out = cam_from_obj.copy()
    out[:3, :3] = R_d @ cam_from_obj[:3, :3]
    out[:3, 3] = cam_from_obj[:3, 3] + d
    return out


def _one_pair(renderer, obj, rng, cfg, synth, photos, distractors) -> Optional[dict]:
    image = render_image(renderer, [obj], synth, rng, distractors=distractors, photos=photos)
    inst = image.instances[0]
    ref_pose = perturb_pose(inst.cam_from_obj, obj.mesh.diameter, rng, max_rot_deg=cfg.max_rot_deg,
                            max_trans_rel=cfg.max_trans_rel)
    if ref_pose[2, 3] <= 0.2 * obj.mesh.diameter:
        return None
    crop, crop2 = reference_crops(obj.mesh, ref_pose, image.K, size=cfg.size, enlarge=cfg.enlarge)
    q = renderer.render(obj.mesh, inst.cam_from_obj, crop.K, (cfg.size, cfg.size), color=False)
    visible = crop_image(inst.mask_visib, crop, interpolation=cv2.INTER_NEAREST) & q.mask
    if int(visible.sum()) < cfg.min_visible_px:
        return None
    ref = render_reference(renderer, obj.mesh, ref_pose, crop)
    lo, hi = obj.mesh.bbox_min, obj.mesh.bbox_max
    return {"q_rgb": query_image(image.rgb, crop2), "r_rgb": ref.rgb,
            "q_u": np.where(q.mask[..., None], normalize_coords(q.geometry, lo, hi), 0).astype(np.float16),
            "q_visible": visible, "q_mask": q.mask.astype(bool),
            "r_u": np.where(ref.mask[..., None], normalize_coords(ref.geometry, lo, hi), 0).astype(np.float16),
            "r_mask": ref.mask, "gt_pose": inst.cam_from_obj.astype(np.float64), "ref_pose": ref_pose,
            "K": crop.K, "bbox_min": lo.astype(np.float32), "bbox_max": hi.astype(np.float32),
            "diameter": np.float32(obj.mesh.diameter)}


def _object_pairs(args) -> dict:
    obj, seed, cfg = args
    rng = np.random.default_rng(seed)
    photos = load_photos()
    synth = SynthConfig(objects_per_image=1, distractors=int(rng.integers(0, 3)), size_fraction=(0.2, 0.5))
    distractors = procedural_objects(4, rng, diameter_range=(40.0, 200.0), texture_size=128, photos=photos)
    rows = []
    with Renderer() as renderer:
        for _ in range(cfg.pairs_per_object * 2):
            if len(rows) >= cfg.pairs_per_object:
                break
            r = _one_pair(renderer, obj, rng, cfg, synth, photos, distractors)
            if r is not None:
                rows.append(r)
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]} if rows else {}


def make_pairs(cfg: RefinePairConfig, *, workers: int = 1, on_object=None) -> dict:
    """All pairs of the training objects, concatenated; ``object`` (P,) is each pair's index in ``object_source``."""
    objects = object_set("train", n_procedural=cfg.n_procedural, n_urdf=cfg.n_urdf, everyday=cfg.everyday,
                         seed=cfg.seed)
    seeds = np.random.SeedSequence([cfg.seed, 10]).spawn(len(objects))
    # Seeds are drawn for the whole set first, so that excluding an object leaves the others' pairs unchanged.
    chosen = [i for i, o in enumerate(objects) if not any(str(o.source).endswith(e) for e in cfg.exclude)]
    tasks = [(objects[i], seeds[i], cfg) for i in chosen]
    results = []
    if workers <= 1:
        it = map(_object_pairs, tasks)
        ex = None
    else:
        import multiprocessing as mp

        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        it = ex.map(_object_pairs, tasks)
    try:
        for i, r in enumerate(it):
            results.append(r)
            if on_object:
                on_object(i + 1, len(tasks))
    finally:
        if ex is not None:
            ex.shutdown()
    keep = [(chosen[i], r) for i, r in enumerate(results) if r]
    data = {k: np.concatenate([r[k] for _, r in keep]) for k in keep[0][1]}
    data["object"] = np.concatenate([np.full(len(r["K"]), i, np.int64) for i, r in keep])
    data["object_source"] = np.array([o.source for o in objects])
    return data


def prepare_refine_pairs(out_dir, cfg: RefinePairConfig, *, workers: int = 1, on_object=None) -> Path:
    """``out_dir/refine_pairs.npz`` for ``cfg`` (reused when it was made by the same config); returns its path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "refine_pairs.npz"
    key = json.dumps(asdict(cfg), sort_keys=True)
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if "data_key" in z.files and str(z["data_key"]) == key:
                return path
    t0 = time.perf_counter()
    data = make_pairs(cfg, workers=workers, on_object=on_object)
    data["data_key"] = np.array(key)
    data["seconds"] = np.array(time.perf_counter() - t0)
    write_npz_atomic(path, data)
    return path


def heldout_refine_scenes(renderer, n: int, *, rot_deg: float = 10.0, trans_rel: float = 0.03):
    """n rendered scenes of held-out objects, each with a start pose a known distance from the truth.

    The objects are procedural stream 1 (never trained on): a blob, an extrusion and a textured box,
    shapes without rotational symmetry. Scene i is seeded 300 + i; its start is the GT pose rotated exactly
    ``rot_deg`` degrees about a random axis and shifted ``trans_rel`` of the diameter. Yields
    (mesh, SynthImage, its instance (``cam_from_obj`` (4, 4) mm, ``mask_visib``), start (4, 4) mm).
    Used by ``tests/test_refine_learned.py`` and ``benchmarks/refiner_oracle.py``.
    """
    objs = [o for o in object_set("heldout", n_procedural=6, n_urdf=0, seed=0)
            if o.source in ("procedural:blob", "procedural:extrusion", "procedural:box")]
    for i in range(n):
        rng = np.random.default_rng(300 + i)
        obj = objs[i % len(objs)]
        img = render_image(renderer, [obj], SynthConfig(objects_per_image=1, size_fraction=(0.3, 0.4)), rng)
        inst = img.instances[0]
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        start = inst.cam_from_obj.copy()
        start[:3, :3] = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(rot_deg))[0] @ start[:3, :3]
        start[:3, 3] += shift / np.linalg.norm(shift) * trans_rel * obj.mesh.diameter
        yield obj.mesh, img, inst, start
