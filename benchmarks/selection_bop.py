"""Selection alone on a BOP set: hit@1/4/16 and selection seconds of several selector settings, fast.

The query crops are made once per target exactly as the estimator makes them (GT ``bbox_visib``, the GT
visible mask or, with ``--no-masks``, the estimate of the first variant's ``box_mask``: GrabCut for "grabcut",
the box segmenter for "learned" / "learned_grabcut" (the default), none for "none"), then every variant
scores them. hit@k is counted as ``refpose bop diagnose`` counts it (the k best ranked candidates, within
15 degrees up to the declared symmetries, compared after turning the crop's ray onto the optical axis), so
the numbers match that command's columns without running warping and refinement.

Usage::

    python benchmarks/selection_bop.py DATASET --cache /tmp/c [--no-masks] \\
        --variant classical:selector=classical --variant enc:selector=encoder,encoder_outside_weight=0.2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset, targets_from_gt
from refpose_cv.bop.symmetry import get_symmetry_transformations
from refpose_cv.coarse import rank_candidates
from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import crop_image, make_crop
from refpose_cv.diagnose import _instances, ray_rotation, symmetric_rotation_errors_deg
from refpose_cv.estimator import PoseEstimator
from refpose_cv.selection import QueryCrop, inplane_angles, selector_from_config

HIT_DEG = 15.0


def parse_variant(text: str) -> tuple:
    """``NAME:field=value,field=value`` -> (NAME, EstimatorConfig)."""
    name, _, rest = text.partition(":")
    base = EstimatorConfig()
    changes = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        kind = type(getattr(base, key))
        changes[key] = (value.lower() in ("1", "true", "yes")) if kind is bool else kind(value)
    return name, base.with_(**changes)


def box_masker(config: EstimatorConfig):
    """(``mask_from_box(image, bbox)`` -> (H, W) bool or None, ``close()``) of ``config.box_mask``, as the
    estimator estimates a box-only query's mask (``PoseEstimator._box_mask``)."""
    from refpose_cv.boxseg import BoxSegmenter, estimate_box_mask

    segmenter = BoxSegmenter(config.box_segmenter_path()) if config.box_mask.startswith("learned") else None
    close = segmenter.close if segmenter is not None else (lambda: None)
    return (lambda image, bbox: estimate_box_mask(config.box_mask, image, bbox, segmenter)), close


def make_queries(dataset_dir, use_masks: bool, config: EstimatorConfig, max_images=None) -> list:
    """(obj_id, QueryCrop, crop K, R_gt, sym_R) of every target, cropped as the estimator crops them."""
    mask_from_box, close = box_masker(config)
    try:
        return _make_queries(dataset_dir, use_masks, config, max_images, mask_from_box)
    finally:
        close()


def _make_queries(dataset_dir, use_masks: bool, config: EstimatorConfig, max_images, mask_from_box) -> list:
    import cv2

    ds = read_bop_dataset(dataset_dir, split="test")
    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    out, syms = [], {}
    for scene_id, im_id in sorted(by_image)[:max_images]:
        image = ds.load_scene(scene_id).images[im_id]
        rgb = image.load_rgb()
        for t in by_image[(scene_id, im_id)]:
            if t.obj_id not in syms:
                syms[t.obj_id] = get_symmetry_transformations(ds.models_info[t.obj_id], 0.01)[0]
            for g, bbox, mask in _instances(image, t.obj_id, t.inst_count, use_masks):
                if mask is None:
                    mask = mask_from_box(rgb, np.asarray(bbox, np.float64))
                if bbox is None:
                    ys, xs = np.nonzero(mask)
                    bbox = [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
                crop = make_crop(bbox, image.K, size=config.crop_size, enlarge=config.crop_enlarge)
                q_mask = None if mask is None else crop_image(mask, crop, interpolation=cv2.INTER_NEAREST)
                out.append((t.obj_id, QueryCrop(crop_image(rgb, crop), q_mask), crop.K,
                            g.cam_from_obj[:3, :3], syms[t.obj_id]))
    return out


def evaluate(dataset_dir, queries: list, config: EstimatorConfig, cache_dir, hits=(1, 4, 16)) -> dict:
    """hit@k for each k of ``hits`` (default 1/4/16; at most ``config.candidate_limit``) and mean selection
    seconds (wall and process CPU) of one configuration's selector."""
    depth = max(hits)
    angles = inplane_angles(config.n_inplane)
    first, seconds, cpu = [], [], []
    sel = selector_from_config(config)
    with PoseEstimator.from_bop_models(Path(dataset_dir) / "models", config=config, cache_dir=cache_dir) as est:
        for obj_id, q, K_crop, R_gt, sym_R in queries:
            bank = est.template_bank(obj_id)
            t0, c0 = time.perf_counter(), time.process_time()
            ranked = rank_candidates(sel.score(q, bank.features, angles), angles, bank, limit=config.candidate_limit)
            seconds.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            ray = ray_rotation(K_crop, config.crop_size)
            Rk = np.einsum("ij,njk->nik", ray, np.stack([c.R for c in ranked[:depth]]))
            hit = np.nonzero(symmetric_rotation_errors_deg(Rk, R_gt, sym_R) < HIT_DEG)[0]
            first.append(int(hit[0]) if len(hit) else -1)
    getattr(sel, "close", lambda: None)()
    first = np.array(first)
    res = {f"hit@{k}": float(np.mean((first >= 0) & (first < k))) for k in hits}
    res.update(n=len(first), sel_s=float(np.mean(seconds)), sel_cpu_s=float(np.mean(cpu)), first_hit=first.tolist())
    return res


def dataset_parser(description: str) -> argparse.ArgumentParser:
    """The arguments every selection script shares: the BOP set, the template cache and ``--no-masks``."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("dataset")
    p.add_argument("--cache", required=True)
    p.add_argument("--no-masks", action="store_true")
    return p


def main() -> None:
    p = dataset_parser(__doc__.splitlines()[0])
    p.add_argument("--max-images", type=int, default=None)
    p.add_argument("--variant", action="append", required=True)
    p.add_argument("--out", default=None, help="JSON file of the results")
    p.add_argument("--hits", default="1,4,16", help="comma-separated k of the hit@k columns (default 1,4,16)")
    a = p.parse_args()
    hits = tuple(int(k) for k in a.hits.split(","))
    variants = [parse_variant(v) for v in a.variant]
    queries = make_queries(a.dataset, not a.no_masks, variants[0][1], a.max_images)
    results = {}
    print(f"{Path(a.dataset).name} {'boxes' if a.no_masks else 'masks'}: {len(queries)} targets")
    print("| variant | " + " | ".join(f"hit@{k}" for k in hits) + " | selection s/obj (wall) | (CPU s, all threads) |")
    print("|---|" + "---:|" * (len(hits) + 2))
    for name, config in variants:
        r = evaluate(a.dataset, queries, config, a.cache, hits)
        results[name] = r
        cells = " | ".join(f"{r[f'hit@{k}']:.2f}" for k in hits)
        print(f"| {name} | {cells} | {r['sel_s']:.3f} | {r['sel_cpu_s']:.3f} |", flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(results))


if __name__ == "__main__":
    main()
