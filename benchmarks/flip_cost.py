"""CPU seconds per object of the estimator with and without the flip check (issue 9, flip score).

Runs the estimator on the first ``--targets`` annotated instances of a BOP split (GT boxes and visible masks,
as ``bop diagnose`` gives them), once per configuration, and reports the mean ``time.process_time`` per
object (CPU seconds: less sensitive than wall-clock to other jobs on a shared machine) and the mean
``refinement`` stage wall-clock seconds (the stage the flip check runs in). Template banks are built
before timing.

Usage::

    python benchmarks/flip_cost.py DATASET --cache DIR [--targets 12] [--no-masks] [--variant "F=V,F=V" ...]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.bop.dataset import read_bop_dataset


def instances(ds_dir: str, n: int, use_masks: bool) -> tuple:
    ds = read_bop_dataset(ds_dir)
    out = []
    for scene in ds.iter_scenes():
        for image in scene.images.values():
            for g in image.gt:
                if len(out) == n:
                    return ds, out
                mask = image.load_mask_visib(g.gt_id) if use_masks and image.mask_visib_dir is not None else None
                if (mask is not None and mask.sum() < 400) or g.bbox_visib is None or g.bbox_visib[2] <= 0:
                    continue
                out.append((image, g, mask))
    return ds, out


def _config(variant: str) -> EstimatorConfig:
    """An EstimatorConfig from "F=V,F=V" (values parsed as JSON where they can be, else strings); "" the default."""
    import json

    kw = {}
    for item in filter(None, variant.split(",")):
        k, v = item.split("=", 1)
        try:
            kw[k] = json.loads(v)
        except ValueError:
            kw[k] = v
    return EstimatorConfig(**kw)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("--cache", required=True)
    p.add_argument("--targets", type=int, default=12)
    p.add_argument("--masks", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--variant", action="append", default=None,
                   help='configurations "F=V,F=V" to time ("" the default), each target by all in turn; '
                        'default: flip_measure=none and flip_measure=chroma')
    args = p.parse_args()
    variants = args.variant or ["flip_measure=none", "flip_measure=chroma"]
    ds, items = instances(args.dataset, args.targets, args.masks)
    meshes = {o: str(ds.model_path(o)) for o in sorted({g.obj_id for _, g, _ in items})}
    ests = [PoseEstimator(meshes, config=_config(v), cache_dir=args.cache) for v in variants]
    cpu = np.zeros((len(variants), len(items)))
    refine = np.zeros_like(cpu)
    try:
        for est in ests:
            for o in meshes:
                est.template_bank(o)
        for j, (image, g, mask) in enumerate(items):  # interleaved: every variant sees the same load
            rgb = image.load_rgb()
            for i, est in enumerate(ests):
                t0 = time.process_time()
                res = est.estimate(rgb, image.K, bbox=g.bbox_visib, mask=mask, obj_id=g.obj_id)
                cpu[i, j] = time.process_time() - t0
                refine[i, j] = res.timings.get("refinement", np.nan)
    finally:
        for est in ests:
            est.close()
    for v, c, r in zip(variants, cpu, refine):
        print(f"{v or 'default'}: {len(c)} objects, CPU {c.mean():.3f} s/object, "
              f"refinement stage {np.nanmean(r):.3f} s (wall)")


if __name__ == "__main__":
    main()
