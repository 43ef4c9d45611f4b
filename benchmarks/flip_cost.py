"""CPU seconds per object of the estimator with and without the flip check (issue 9, flip score).

Runs the estimator on the first ``--targets`` annotated instances of a BOP split (GT boxes and visible masks,
as ``bop diagnose`` gives them), once per configuration, and reports the mean ``time.process_time`` per
object (CPU seconds: less sensitive than wall-clock to other jobs on a shared machine) and the mean
``refinement`` stage wall-clock seconds (the stage the flip check runs in). Template banks are built
before timing.

Usage::

    python benchmarks/flip_cost.py DATASET --cache DIR [--targets 12] [--no-masks]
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("--cache", required=True)
    p.add_argument("--targets", type=int, default=12)
    p.add_argument("--masks", action=argparse.BooleanOptionalAction, default=True)
    args = p.parse_args()
    ds, items = instances(args.dataset, args.targets, args.masks)
    meshes = {o: str(ds.model_path(o)) for o in sorted({g.obj_id for _, g, _ in items})}
    for measure in ("none", "chroma"):
        with PoseEstimator(meshes, config=EstimatorConfig(flip_measure=measure), cache_dir=args.cache) as est:
            for o in meshes:
                est.template_bank(o)
            cpu, refine = [], []
            for image, g, mask in items:
                rgb = image.load_rgb()
                t0 = time.process_time()
                res = est.estimate(rgb, image.K, bbox=g.bbox_visib, mask=mask, obj_id=g.obj_id)
                cpu.append(time.process_time() - t0)
                refine.append(res.timings.get("refinement", np.nan))
        print(f"flip_measure={measure}: {len(cpu)} objects, CPU {np.mean(cpu):.3f} s/object, "
              f"refinement stage {np.nanmean(refine):.3f} s (wall)")


if __name__ == "__main__":
    main()
