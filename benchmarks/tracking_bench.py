"""Tracking benchmark on a rendered sequence (``refpose synth OUT --sequence --images 300 --procedural 3``).

    python benchmarks/tracking_bench.py DATASET [--objs 1 2 3] [--max-frames N] [--set FIELD=VALUE ...]
                                        [--out RESULTS.json] [--cache DIR]

Every object of scene 0 is tracked from the first image's GT box (``refpose_cv.bop.tracking.track_bop_scene``,
the code behind ``refpose track --bop``), with and without re-detection. Reported per object and mode:
per-frame rotation error (deg) and translation error (% of the diameter) against the GT, without
symmetries (plain re/te; BOP's AR below handles symmetries); the share of frames within 5 deg / 5 %; the
errors at the last frame (drift); losses (frames whose status is lost) and recoveries (redetected);
frames per second after the first frame (tracking time only, image reading excluded). Then each mode's
BOP19 CSV (all objects) is scored by the same evaluation as ``refpose bop eval``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.bop.evaluate import evaluate_bop19
from refpose_cv.bop.results import PoseEstimate, write_bop_results
from refpose_cv.bop.tracking import track_bop_scene
from refpose_cv.geometry import rotation_angle_deg
from refpose_cv.tracking import PoseTracker, TrackerConfig


def _errors(track, diameter: float) -> tuple:
    re, te = [], []
    for f, g in zip(track.frames, track.gt):
        if f.cam_from_obj is None or g is None:
            re.append(np.nan)
            te.append(np.nan)
            continue
        re.append(rotation_angle_deg(f.cam_from_obj[:3, :3], g[:3, :3]))
        te.append(100.0 * np.linalg.norm(f.cam_from_obj[:3, 3] - g[:3, 3]) / diameter)
    return np.array(re), np.array(te)


def _summary(track, diameter: float) -> dict:
    re, te = _errors(track, diameter)
    status = [f.status for f in track.frames]
    later = [f.seconds for f in track.frames[1:]]
    return {
        "frames": len(status),
        "fps_after_first": len(later) / sum(later) if later else None,
        "first_frame_s": track.frames[0].seconds,
        "median_re_deg": float(np.nanmedian(re)), "median_te_pct": float(np.nanmedian(te)),
        "share_re5_te5pct": float(np.mean((re < 5) & (te < 5))),
        "last_re_deg": float(re[-1]), "last_te_pct": float(te[-1]),
        "max_re_deg": float(np.nanmax(re)), "max_te_pct": float(np.nanmax(te)),
        "lost": status.count("lost"), "redetected": status.count("redetected"),
        "re_per_frame": np.round(re, 2).tolist(), "te_pct_per_frame": np.round(te, 2).tolist(),
        "status_per_frame": status,
    }


def _parse_set(items) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--objs", type=int, nargs="*", default=None)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--set", nargs="*", default=[], help="TrackerConfig fields, e.g. refine_iterations=3")
    ap.add_argument("--modes", nargs="*", default=["redetect", "no-redetect"])
    ap.add_argument("--out", default=None)
    ap.add_argument("--cache", default=None)
    args = ap.parse_args(argv)
    ds = read_bop_dataset(args.dataset)
    objs = args.objs or list(ds.obj_ids)
    base = TrackerConfig().with_(**_parse_set(args.set))
    report = {"dataset": args.dataset, "config": base.__dict__, "modes": {}}
    for mode in args.modes:
        cfg = base.with_(redetect=mode == "redetect")
        estimates, per_obj = [], {}
        for obj in objs:
            t0 = time.perf_counter()
            track = track_bop_scene(args.dataset, 0, obj, lambda p: PoseTracker(p, config=cfg, cache_dir=args.cache),
                                    max_images=args.max_frames)
            s = _summary(track, ds.models_info[obj].diameter)
            s["wall_s"] = time.perf_counter() - t0
            per_obj[obj] = s
            estimates += track.estimates
            print(f"{mode} obj {obj}: {s['fps_after_first']:.1f} fps, median re {s['median_re_deg']:.2f} deg "
                  f"te {s['median_te_pct']:.2f} %, last re {s['last_re_deg']:.2f} te {s['last_te_pct']:.2f} %, "
                  f"within 5/5 {s['share_re5_te5pct']:.2f}, lost {s['lost']}, redetected {s['redetected']}",
                  file=sys.stderr)
        # One CSV for all objects: BOP19 wants the whole image's time (here: the objects' times summed) on each row.
        per_image: dict = {}
        for e in estimates:
            per_image[(e.scene_id, e.im_id)] = per_image.get((e.scene_id, e.im_id), 0.0) + e.time
        estimates = [PoseEstimate.from_pose(e.scene_id, e.im_id, e.obj_id, e.score, e.cam_from_obj,
                                            per_image[(e.scene_id, e.im_id)]) for e in estimates]
        if args.out:
            write_bop_results(Path(args.out).with_suffix(f".{mode}.csv"), estimates)
        images = {(e.scene_id, e.im_id) for e in estimates}
        targets = [t for t in ds.load_targets() if (t.scene_id, t.im_id) in images and t.obj_id in objs]
        scores = evaluate_bop19(ds, estimates, targets=targets, progress=False)
        report["modes"][mode] = {"AR": scores.ar, "AR_VSD": scores.ar_vsd, "AR_MSSD": scores.ar_mssd,
                                 "AR_MSPD": scores.ar_mspd, "objects": per_obj}
        print(f"{mode}: AR {scores.ar:.4f} (VSD {scores.ar_vsd}, MSSD {scores.ar_mssd:.4f}, MSPD {scores.ar_mspd:.4f})",
              file=sys.stderr)
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
