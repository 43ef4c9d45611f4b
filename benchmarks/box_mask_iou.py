"""The object's mask estimated from its box, against the ground-truth visible mask: IoU and CPU per mask.

For every target of a BOP set (as ``bop diagnose`` picks its instances: the GT ``bbox_visib`` and the GT
``mask_visib``), each method estimates the mask from the box alone and is scored by its IoU with the GT
visible mask in the image:

- ``box``: the box filled (the trivial estimate);
- ``grabcut``: :func:`refpose_cv.objmask.box_object_mask` (``box_mask="grabcut"``);
- ``learned``: :func:`refpose_cv.boxseg.learned_box_mask` (``box_mask="learned"``);
- ``learned_grabcut``: the same seeding GrabCut (``box_mask="learned_grabcut"``).

A method that finds no plausible region (None) scores the box filled, as the estimator then uses the box.
CPU milliseconds are ``time.process_time`` per mask (the machine is shared: say the load next to them).

Usage::

    python benchmarks/box_mask_iou.py DATASET [--max-images N] [--methods box,grabcut,learned] [--json OUT]
                                      [--model box_segmenter_v2.onnx]

``--model``: the learned methods' segmenter file, as ``EstimatorConfig.box_segmenter_model`` takes it (a shipped
file name or a path; default the shipped ``box_segmenter.onnx``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset, targets_from_gt
from refpose_cv.boxseg import BoxSegmenter, SegmenterParams, learned_box_mask
from refpose_cv.config import EstimatorConfig
from refpose_cv.diagnose import _instances
from refpose_cv.objmask import box_object_mask

METHODS = ("box", "grabcut", "learned", "learned_grabcut")


def box_filled(shape: tuple, bbox) -> np.ndarray:
    """(H, W) bool: the box [x, y, w, h] px filled."""
    out = np.zeros(shape, bool)
    x, y, w, h = (int(round(v)) for v in bbox)
    out[max(y, 0):y + h, max(x, 0):x + w] = True
    return out


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two (H, W) bool masks."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def targets_of(dataset_dir, max_images=None) -> list:
    """(rgb (H, W, 3) uint8 BGR, bbox [x, y, w, h], GT visible mask (H, W) bool) of every target."""
    ds = read_bop_dataset(dataset_dir, split="test")
    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    out = []
    for scene_id, im_id in sorted(by_image)[:max_images]:
        image = ds.load_scene(scene_id).images[im_id]
        rgb = image.load_rgb()
        for t in by_image[(scene_id, im_id)]:
            for _g, bbox, mask in _instances(image, t.obj_id, t.inst_count, True):
                if bbox is not None and mask is not None:
                    out.append((rgb, np.asarray(bbox, float), mask))
    return out


def run(dataset_dir, methods, max_images=None, model: str = "box_segmenter.onnx") -> dict:
    """{method: {"iou": [...], "ms": [...], "none": count}} over the set's targets; ``model``: the segmenter file
    (``EstimatorConfig.box_segmenter_model``)."""
    items = targets_of(dataset_dir, max_images)
    path = EstimatorConfig(box_segmenter_model=model).box_segmenter_path()
    seg = BoxSegmenter(path) if any(m.startswith("learned") for m in methods) else None
    estimators = {"grabcut": lambda rgb, b: box_object_mask(rgb, b),
                  "learned": lambda rgb, b: learned_box_mask(rgb, b, seg),
                  "learned_grabcut": lambda rgb, b: learned_box_mask(rgb, b, seg,
                                                                     params=SegmenterParams(grabcut=True)),
                  "box": lambda rgb, b: box_filled(rgb.shape[:2], b)}
    out = {m: {"iou": [], "ms": [], "none": 0} for m in methods}
    for rgb, bbox, truth in items:
        for m in methods:
            t0 = time.process_time()
            mask = estimators[m](rgb, bbox)
            out[m]["ms"].append(1000.0 * (time.process_time() - t0))
            if mask is None:
                out[m]["none"] += 1
                mask = box_filled(rgb.shape[:2], bbox)
            out[m]["iou"].append(iou(mask, truth))
    if seg is not None:
        seg.close()
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated among {METHODS}")
    ap.add_argument("--json", default=None, help="also write the per-target numbers here")
    ap.add_argument("--model", default="box_segmenter.onnx",
                    help="the learned methods' segmenter: a shipped file name or a path (box_segmenter_model)")
    args = ap.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        ap.error(f"--methods: expected names among {METHODS}, got {bad}")
    res = run(args.dataset, methods, args.max_images, args.model)
    n = len(res[methods[0]]["iou"])
    print(f"{args.dataset}: {n} targets, segmenter {args.model}")
    print(f"{'method':16s} {'mean IoU':>9s} {'median':>7s} {'CPU ms':>7s} {'none':>5s}")
    for m in methods:
        r = res[m]
        print(f"{m:16s} {np.mean(r['iou']):9.3f} {np.median(r['iou']):7.3f} {np.mean(r['ms']):7.1f} {r['none']:5d}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh)


if __name__ == "__main__":
    main()
