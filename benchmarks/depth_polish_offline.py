"""The depth polish (:mod:`refpose_cv.depth_polish`) applied offline to the final poses of a results CSV.

The polish acts on the final pose alone (one render, the query image's edges), so applying it to a run's
results gives the poses a run with ``depth_polish=true`` would return (but for the plausibility check of the
moved pose, which a ±10 % depth change does not reach). Writes the polished CSV and one JSON row per estimate
(its λ, whether applied, the costs); evaluate the CSV with ``refpose bop eval`` and
``benchmarks/translation_errors.py``.

Usage::

    python benchmarks/depth_polish_offline.py DATASET RESULTS.csv OUT.csv [--set FIELD=VALUE ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from cli.options import apply_settings
from refpose_cv import PoseEstimator
from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.bop.results import read_bop_results, write_bop_results
from refpose_cv.config import EstimatorConfig
from refpose_cv.depth_polish import polish_depth
from refpose_cv.geometry import make_pose


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("results")
    ap.add_argument("out")
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE of EstimatorConfig")
    args = ap.parse_args()
    cfg = apply_settings(EstimatorConfig().with_(depth_polish=True), tuple(args.set))
    params = cfg.depth_polish_params()
    ds = read_bop_dataset(args.dataset)
    rows, out, log = read_bop_results(args.results, check_times=False), [], []
    scenes: dict = {}
    with PoseEstimator.from_bop_models(Path(args.dataset) / "models", config=cfg, use_cache=False) as est:
        last, rgb = None, None
        for r in rows:
            if (r.scene_id, r.im_id) != last:
                scene = scenes.setdefault(r.scene_id, ds.load_scene(r.scene_id))
                image = scene.images[r.im_id]
                rgb, last = image.load_rgb(), (r.scene_id, r.im_id)
            res = polish_depth(rgb, image.K, make_pose(r.R, r.t), est.mesh(r.obj_id), est._renderer, params)
            out.append(dataclasses.replace(r, R=res.cam_from_obj[:3, :3].copy(), t=res.cam_from_obj[:3, 3].copy()))
            log.append(dict(scene_id=r.scene_id, im_id=r.im_id, obj_id=r.obj_id, **res.as_trace()))
    write_bop_results(args.out, out, check_times=False)
    Path(args.out).with_suffix(".json").write_text(json.dumps(log, indent=1))
    applied = [x for x in log if x["applied"]]
    print(f"{len(applied)} of {len(log)} moved; median scale of those "
          f"{np.median([x['scale'] for x in applied]) if applied else float('nan'):.4f}")


if __name__ == "__main__":
    main()
