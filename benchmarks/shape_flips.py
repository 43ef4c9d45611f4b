"""Flips on objects whose shape has a symmetry their declared ones lack, from an existing `bop diagnose` run.

Issue 9's flip target is "flip rate on textured objects with a symmetric shape <= 5 %". `refpose bop diagnose` now
reports that subset itself (``shape_sym``, ``flip_shape``, the summary's sym_n / sym_flip / sym_flip_shape); this
script computes the same fields offline for a run made before, from its ``diagnosis.json`` (the final poses) and
the data set's ground truth, without estimating again. The declared flip (150-180 degrees off) is recomputed
from the final pose with the data set's current ``models_info.json``.

usage: PYTHONPATH=. python benchmarks/shape_flips.py DATASET RUN_DIR [RUN_DIR ...] [--no-masks] [--json OUT]
  RUN_DIR holds diagnosis.json (a ycb-m5 run: give each seed's sS folder).
Prints, per run: all targets (n, flip) and the subset (n, flip, flip_shape), with the flipped targets listed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset, targets_from_gt
from refpose_cv.diagnose import (
    DiagnoseParams, _instances, _symmetries, shape_flip_fields, symmetric_rotation_errors_deg,
)
from refpose_cv.mesh import load_mesh


def _truths(ds, use_masks: bool) -> dict:
    """(scene_id, im_id, obj_id) -> the GT poses (4, 4) mm of the instances `bop diagnose` estimated, in its order."""
    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    out: dict = {}
    scene, scene_id = None, None
    for t in sorted(targets, key=lambda t: (t.scene_id, t.im_id)):
        if scene_id != t.scene_id:
            scene, scene_id = ds.load_scene(t.scene_id), t.scene_id
        image = scene.images[t.im_id]
        out[(t.scene_id, t.im_id, t.obj_id)] = [g.cam_from_obj for g, _, _ in
                                                 _instances(image, t.obj_id, t.inst_count, use_masks)]
    return out


def rates(dataset_dir, run_dir, use_masks: bool, params: DiagnoseParams = DiagnoseParams(), cache=None) -> dict:
    """The subset's rates of one run: n, flip, sym_n, sym_flip, sym_flip_shape and the subset's flipped targets."""
    ds = read_bop_dataset(dataset_dir, split="test")
    truths = _truths(ds, use_masks)
    cache = {} if cache is None else cache
    records = json.loads((Path(run_dir) / "diagnosis.json").read_text())["targets"]
    seen: dict = {}
    rows = []
    for r in records:
        key = (r["scene_id"], r["im_id"], r["obj_id"])
        k = seen.get(key, 0)
        seen[key] = k + 1
        gt = truths[key][k]
        declared, undeclared = _symmetries(ds, r["obj_id"], lambda o: load_mesh(ds.model_path(o)), params, cache)
        final = None if r["cam_from_obj"] is None else np.asarray(r["cam_from_obj"])
        err = 180.0 if final is None else float(symmetric_rotation_errors_deg(final[:3, :3], gt[:3, :3], declared)[0])
        rows.append(dict(key=key, err=err, flip=err >= params.flip_deg,
                         **shape_flip_fields(final, gt, undeclared, params)))
    sym = [x for x in rows if x["shape_sym"]]
    mean = (lambda xs, f: float(np.mean([x[f] for x in xs])) if xs else 0.0)
    return {"n": len(rows), "flip": mean(rows, "flip"), "sym_n": len(sym), "sym_flip": mean(sym, "flip"),
            "sym_flip_shape": mean(sym, "flip_shape"),
            "sym_objects": sorted({x["key"][2] for x in sym}),
            "sym_flipped": [list(x["key"]) + [round(x["err"], 1)] for x in sym if x["flip"] or x["flip_shape"]]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--no-masks", action="store_true", help="The run gave boxes only (bop diagnose --no-masks).")
    ap.add_argument("--json", help="Write the rows here.")
    args = ap.parse_args()
    cache: dict = {}
    out = {}
    for run in args.runs:
        s = rates(args.dataset, run, not args.no_masks, cache=cache)
        out[run] = s
        print(f"{run}: n {s['n']} flip {s['flip']:.3f} | subset n {s['sym_n']} (objects {s['sym_objects']}) "
              f"flip {s['sym_flip']:.3f} flip_shape {s['sym_flip_shape']:.3f} | flipped {s['sym_flipped']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
