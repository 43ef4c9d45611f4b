"""Share of targets with rotation error < 5 deg and translation error < 5 % of the diameter.

    python benchmarks/pose_accuracy.py DATASET_DIR RESULTS.csv [RESULTS.csv.report.json]

Estimates are matched to the ground-truth target instances as the BOP evaluation matches them
(:func:`refpose_cv.bop.evaluate.per_instance_errors`: the ``inst_count`` most visible instances, estimates in
decreasing score, greedy by symmetry-aware MSSD); a missing estimate is a failure. The rotation and
translation errors are taken to the symmetric ground-truth pose closest in MSSD (for an object without
symmetries, the plain re/te criterion of the core issue).
"""

import json
import sys

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.bop.evaluate import Bop19Config, _load_points, per_instance_errors
from refpose_cv.bop.results import read_bop_results
from refpose_cv.bop.symmetry import get_symmetry_transformations


def main(dataset_dir, results_csv, report=None):
    ds = read_bop_dataset(dataset_dir)
    est = {}
    for e in read_bop_results(results_csv):
        est.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    models = {}
    re_all, te_all, ok = [], [], []
    for t in ds.load_targets():
        image = ds.load_scene(t.scene_id).images[t.im_id]
        info = ds.models_info[t.obj_id]
        if t.obj_id not in models:
            models[t.obj_id] = (_load_points(ds.model_path(t.obj_id, for_eval=True)),
                                get_symmetry_transformations(info, Bop19Config().max_sym_disc_step))
        pts, syms = models[t.obj_id]
        for m in per_instance_errors(image.gt, est.get((t.scene_id, t.im_id, t.obj_id), []), obj_id=t.obj_id,
                                     diameter=info.diameter, pts=pts, syms=syms, inst_count=t.inst_count):
            if m.estimate < 0:
                ok.append(False)
                continue
            re_all.append(m.re_deg)
            te_all.append(m.te_mm / info.diameter)
            ok.append(m.re_deg < 5.0 and m.te_mm < 0.05 * info.diameter)
    out = {"targets": len(ok), "share_re5_te5pct": float(np.mean(ok)), "median_re_deg": float(np.median(re_all)),
           "median_te_over_diameter": float(np.median(te_all)),
           "share_re5": float(np.mean(np.array(re_all) < 5)), "share_te5pct": float(np.mean(np.array(te_all) < 0.05))}
    if report:
        rep = json.loads(open(report).read())
        out["stage_seconds_mean"] = rep.get("stage_seconds_mean")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main(*sys.argv[1:])
