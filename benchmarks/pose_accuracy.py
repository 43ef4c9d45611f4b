"""Share of targets with rotation error < 5 deg and translation error < 5 % of the diameter.

    python benchmarks/pose_accuracy.py DATASET_DIR RESULTS.csv [RESULTS.csv.report.json]

Each ground-truth target instance is paired with the estimate of the same object in the same
image whose translation is closest (one estimate per instance); a missing estimate is a failure.
Symmetries are not applied (this is the plain re/te criterion of the core issue; BOP's AR in
`refpose bop eval` handles symmetries).
"""

import json
import sys

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.bop.results import read_bop_results
from refpose_cv.geometry import rotation_angle_deg


def main(dataset_dir, results_csv, report=None):
    ds = read_bop_dataset(dataset_dir)
    est = {}
    for e in read_bop_results(results_csv):
        est.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    re_all, te_all, ok = [], [], []
    for t in ds.load_targets():
        image = ds.load_scene(t.scene_id).images[t.im_id]
        inst = sorted([g for g in image.gt if g.obj_id == t.obj_id], key=lambda g: -(g.visib_fract or 1))[: t.inst_count]
        cands = list(est.get((t.scene_id, t.im_id, t.obj_id), []))
        diam = ds.models_info[t.obj_id].diameter
        for g in inst:
            if not cands:
                ok.append(False)
                continue
            e = min(cands, key=lambda c: np.linalg.norm(c.t - g.t))
            cands.remove(e)
            re = rotation_angle_deg(g.R, e.R)
            te = float(np.linalg.norm(g.t - e.t))
            re_all.append(re)
            te_all.append(te / diam)
            ok.append(re < 5.0 and te < 0.05 * diam)
    out = {"targets": len(ok), "share_re5_te5pct": float(np.mean(ok)), "median_re_deg": float(np.median(re_all)),
           "median_te_over_diameter": float(np.median(te_all)),
           "share_re5": float(np.mean(np.array(re_all) < 5)), "share_te5pct": float(np.mean(np.array(te_all) < 0.05))}
    if report:
        rep = json.loads(open(report).read())
        out["stage_seconds_mean"] = rep.get("stage_seconds_mean")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main(*sys.argv[1:])
