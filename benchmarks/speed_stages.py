"""CPU seconds per stage of the default (and of variants), interleaved on the same targets in one process.

Every configuration estimates each target in turn (warm template banks and keypoints, as
``benchmarks/speed_workers.py``), so the machine's load hits them alike. The estimator's stage timings
(``PoseResult.timings``: selection, warping + PnP, keypoints, box mask, refinement, total) are taken with the
process's CPU clock (``time.process_time``, all threads) instead of the wall clock: the stage boundaries are the
estimator's own, the seconds are CPU seconds, which a shared machine inflates far less than wall seconds. Also
printed: AR is not computed here; how many poses equal the first configuration's bit for bit.

Usage (the code measured is the one on ``PYTHONPATH``; run it once per worktree to compare two branches)::

    python benchmarks/speed_stages.py DATASET --cache DIR [--images 4] [--no-masks] [--poses OUT.npz]
        [--config ""] [--config refine_ransac_iterations=50] ...
"""

from __future__ import annotations

import os
import time
import types

import numpy as np

from refpose_cv.render import Renderer

from speed_workers import _arguments, _same, _targets, _warm_estimators

STAGES = ("box_mask", "selection", "warping_pnp", "keypoints", "refinement", "total")


def _cpu_clock(module) -> None:
    """Make ``module``'s stage timings CPU seconds: its ``time.perf_counter`` becomes ``time.process_time``."""
    module.time = types.SimpleNamespace(**{**{k: getattr(time, k) for k in dir(time) if not k.startswith("_")},
                                           "perf_counter": time.process_time})


def main() -> None:
    ap = _arguments(__doc__)
    ap.add_argument("--poses", help="save every configuration's poses (npz) to compare runs of two branches")
    args = ap.parse_args()
    import refpose_cv.estimator as estimator_module

    _cpu_clock(estimator_module)
    specs = args.config or [""]
    targets = _targets(args.dataset, args.images, not args.no_masks)
    with Renderer() as renderer:
        ests = _warm_estimators(args.dataset, args.cache, specs, targets, renderer)
        sums = np.zeros((len(specs), len(STAGES)))
        poses, load = [[] for _ in specs], []
        for rgb, K, bbox, mask, obj in targets:
            for j, est in enumerate(ests):
                res = est.estimate(rgb, K, bbox=bbox, mask=mask, obj_id=obj)
                sums[j] += [res.timings.get(s, 0.0) for s in STAGES]
                poses[j].append(res.cam_from_obj if res.success else None)
            load.append(os.getloadavg()[0])
        for est in ests:
            est.close()
    n = len(targets)
    if args.poses:
        np.savez(args.poses, **{f"c{j}": np.stack([np.full((4, 4), np.nan) if p is None else p for p in ps])
                                for j, ps in enumerate(poses)})
    print(f"{n} targets, {'masks' if not args.no_masks else 'boxes'}, 1-min load {min(load):.1f}-{max(load):.1f}, "
          "CPU s/object per stage")
    print("| config | " + " | ".join(STAGES) + " | poses = first |\n|---|" + "---:|" * (len(STAGES) + 1))
    for j, spec in enumerate(specs):
        print(f"| {spec or 'default'} | " + " | ".join(f"{v / n:.3f}" for v in sums[j])
              + f" | {_same(poses[0], poses[j])}/{n} |")


if __name__ == "__main__":
    main()
