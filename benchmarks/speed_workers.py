"""Serial vs threaded estimation (``EstimatorConfig.workers``), interleaved on the same targets in one process.

Every configuration estimates each target in turn (warm template banks and keypoints), so the machine's load
hits them alike; for each one the mean wall-clock and CPU seconds per estimate (template building excluded),
the CPU seconds of the calling thread alone (``time.thread_time``: what stays serial; OpenCV's and
onnxruntime's own threads and the pool's are not in it), the range of the 1-minute load average during the run,
and how many poses equal the first configuration's, and the previous one's, bit for bit. Process CPU time
cannot show a gain from threads (it sums all cores); the wall time can, on a machine with a free core, and the
calling thread's CPU time bounds from below what the wall time can fall to.

Usage::

    python benchmarks/speed_workers.py DATASET --cache DIR [--images 4] [--no-masks]
        [--config ""] [--config workers=2] [--config hypothesis_rng=own] [--config hypothesis_rng=own,workers=2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.diagnose import _instances
from refpose_cv.render import Renderer


def _config(spec: str) -> EstimatorConfig:
    """An EstimatorConfig from ``field=value,field=value`` (empty: the defaults); a flag's value is true or false,
    in any case (anything else is refused: "depth_polish=true" once read as False)."""
    cfg = EstimatorConfig()
    for item in filter(None, spec.split(",")):
        name, value = item.split("=", 1)
        kind = type(getattr(cfg, name))
        if kind is bool and value.lower() not in ("true", "false"):
            raise SystemExit(f"--config {item}: expected true or false")
        cfg = cfg.with_(**{name: value.lower() == "true" if kind is bool else kind(value)})
    return cfg


def _targets(dataset: str, images: int, use_masks: bool) -> list:
    """(image BGR, K, bbox, mask or None, obj_id) of the targets of the first ``images`` images, as bop diagnose."""
    ds = read_bop_dataset(dataset)
    by_image: dict = {}
    for t in ds.load_targets():
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    out = []
    for scene_id, im_id in sorted(by_image)[:images]:
        image = ds.load_scene(scene_id).images[im_id]
        rgb = image.load_rgb()
        for t in by_image[(scene_id, im_id)]:
            out += [(rgb, image.K, bbox, mask, t.obj_id) for _, bbox, mask in _instances(image, t.obj_id, t.inst_count,
                                                                                           use_masks)]
    return out


def _warm_estimators(dataset: str, cache: str, specs: list, targets: list, renderer) -> list:
    """One estimator per configuration spec, with every target object's bank and keypoints built and one estimate
    run, so the timed loop sees no first-use or first-call costs."""
    ests = [PoseEstimator.from_bop_models(os.path.join(dataset, "models"), config=_config(s), cache_dir=cache,
                                          renderer=renderer) for s in specs]
    for est in ests:
        rgb, K, bbox, mask, obj = targets[0]
        for t in targets:
            est.template_bank(t[4])
        est.estimate(rgb, K, bbox=bbox, mask=mask, obj_id=obj)
    return ests


def _arguments(doc: str) -> argparse.ArgumentParser:
    """The command line both speed scripts take: a BOP dataset, a cache, the images, masks, the configurations."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--cache", required=True)
    ap.add_argument("--images", type=int, default=4)
    ap.add_argument("--no-masks", action="store_true")
    ap.add_argument("--config", action="append", help="field=value[,field=value] (repeatable; first is the reference)")
    return ap


def _same(a: list, b: list) -> int:
    return sum((p is None and q is None) or (p is not None and q is not None and np.array_equal(p, q))
               for p, q in zip(a, b))


def main() -> None:
    args = _arguments(__doc__).parse_args()
    specs = args.config or ["", "workers=2"]
    targets = _targets(args.dataset, args.images, not args.no_masks)
    with Renderer() as renderer:
        ests = _warm_estimators(args.dataset, args.cache, specs, targets, renderer)
        wall, cpu, main_cpu = np.zeros(len(specs)), np.zeros(len(specs)), np.zeros(len(specs))
        poses, load = [[] for _ in specs], []
        for rgb, K, bbox, mask, obj in targets:
            for j, est in enumerate(ests):
                c0, m0, w0 = time.process_time(), time.thread_time(), time.perf_counter()
                res = est.estimate(rgb, K, bbox=bbox, mask=mask, obj_id=obj)
                wall[j] += time.perf_counter() - w0
                cpu[j] += time.process_time() - c0
                main_cpu[j] += time.thread_time() - m0
                poses[j].append(res.cam_from_obj if res.success else None)
            load.append(os.getloadavg()[0])
        for est in ests:
            est.close()
    n = len(targets)
    print(f"{n} targets, {'masks' if not args.no_masks else 'boxes'}, 1-min load {min(load):.1f}-{max(load):.1f}")
    print("| config | wall s/est | CPU s/est | main-thread CPU s/est | poses = first | poses = previous |\n"
          "|---|---:|---:|---:|---:|---:|")
    for j, spec in enumerate(specs):
        print(f"| {spec or 'default'} | {wall[j] / n:.3f} | {cpu[j] / n:.3f} | {main_cpu[j] / n:.3f} "
              f"| {_same(poses[0], poses[j])}/{n} "
              f"| {_same(poses[max(j - 1, 0)], poses[j])}/{n} |")


if __name__ == "__main__":
    main()
