"""Detection recall of the whole-image LINE-2D search (``PoseEstimator.detect``) on a BOP dataset.

    python benchmarks/detection_recall.py DATASET [--max-images N] [--cache DIR] [--out RESULTS.csv]

For every target of ``test_targets_bop19.json`` (one instance per target: the most visible), the object
is searched without a box; reported is the share of targets whose box has IoU >= 0.5 with the GT
``bbox_visib``: the box kept by render-and-compare ("recall"), the most similar LINE-2D box
("top1_recall"), any of the boxes tried ("tried_recall"), and the box of the estimated pose's
projection ("pose_box_recall"). ``--out`` writes the estimates as a BOP19 CSV, the same rows as
``refpose bop estimate --detections none``, for ``refpose bop eval``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.bop.results import PoseEstimate, write_bop_results
from refpose_cv.detect import DetectConfig, box_iou
from refpose_cv.estimator import PoseEstimator
from refpose_cv.refine import projected_bbox


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    ds = read_bop_dataset(args.dataset)
    targets = ds.load_targets()
    ims = sorted({(t.scene_id, t.im_id) for t in targets})[: args.max_images]
    n_tried = DetectConfig().candidates
    rec, estimates = [], []
    with PoseEstimator.from_bop_models(ds.models_dir, cache_dir=args.cache) as est:
        for scene_id, im_id in ims:
            image = ds.load_scene(scene_id).images[im_id]
            rgb = image.load_rgb()
            t_image, found = time.perf_counter(), []
            for t in [t for t in targets if (t.scene_id, t.im_id) == (scene_id, im_id)]:
                g = max((g for g in image.gt if g.obj_id == t.obj_id), key=lambda g: g.visib_fract or 1.0)
                d = est.detect(rgb, image.K, obj_id=t.obj_id)
                gt_box = g.bbox_visib
                r = dict(scene_id=scene_id, im_id=im_id, obj_id=t.obj_id, seconds=d.result.timings.get("total"),
                         iou=box_iou(d.chosen.bbox, gt_box) if d.chosen else 0.0,
                         top1_iou=box_iou(d.candidates[0].bbox, gt_box) if d.candidates else 0.0,
                         tried_iou=max([box_iou(c.bbox, gt_box) for c in d.candidates[:n_tried]], default=0.0),
                         pose_box_iou=box_iou(projected_bbox(est.mesh(t.obj_id), d.result.cam_from_obj, image.K),
                                              gt_box) if d.result.success else 0.0)
                rec.append(r)
                if d.result.success:
                    found.append((t.obj_id, d.result.score, d.result.cam_from_obj))
                print(json.dumps(r), file=sys.stderr)
            seconds = time.perf_counter() - t_image
            estimates += [PoseEstimate.from_pose(scene_id, im_id, o, s, T, seconds) for o, s, T in found]
    if args.out:
        write_bop_results(args.out, estimates)
    out = {"targets": len(rec)}
    for key in ("iou", "top1_iou", "tried_iou", "pose_box_iou"):
        out[key.replace("iou", "recall")] = float(np.mean([r[key] >= 0.5 for r in rec]))
    out["seconds_per_target"] = float(np.mean([r["seconds"] for r in rec]))
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
