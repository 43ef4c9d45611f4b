"""Refiners compared from the same coarse poses: classical, learned, hybrid, and the geometry-network ablations.

    python benchmarks/refiner_ablation.py --out OUT --dataset DIR [--dataset DIR ...] [--max-images N]

For each dataset: the coarse stage runs once (``refine_iterations=0``: the winning hypothesis' P0, GT
detections: boxes, and visible masks where the dataset has them). Every refiner then starts from exactly
those poses with M = 5 (:meth:`refpose_cv.PoseEstimator.refine`). Reported per refiner: BOP19 AR (VSD where
depth exists), the share of targets within 5 degrees and 5 % of the diameter (no symmetries, as
``benchmarks/pose_accuracy.py``), and the mean refinement time per object. Writes ``OUT/refiners.md`` and
``OUT/refiners.json``, and one BOP CSV per dataset and refiner.

The ablation networks are ``models_onnx/geometry_net_{no_pe,bilinear,no_cg}.onnx``, and
``geometry_net_warp.onnx`` is the longer-trained flow-warp variant (see its model card); each runs in the
learned and the hybrid mode with the shipped relative-pose network.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from refpose_cv import PoseEstimator
from refpose_cv.atomic import write_json_atomic, write_text_atomic
from refpose_cv.bop.dataset import read_bop_dataset, targets_from_gt
from refpose_cv.bop.detections import gt_detections
from refpose_cv.bop.evaluate import evaluate_bop19
from refpose_cv.bop.results import PoseEstimate, read_bop_results, write_bop_results
from refpose_cv.bop.run import BopRunOptions, run_bop_estimation
from refpose_cv.config import EstimatorConfig
from refpose_cv.errors import RefPoseError
from refpose_cv.geometry import rotation_angle_deg
from refpose_cv.refine_learned import LearnedRefiner

ABLATIONS = ("no_pe", "bilinear", "no_cg", "warp")


def refiner_variants(models_dir: Path) -> list:
    """(name, refiner mode, geometry ONNX path or None) of every compared refiner whose files exist."""
    out = [("classical", "classical", None), ("learned", "learned", None), ("hybrid", "hybrid", None)]
    for a in ABLATIONS:
        p = models_dir / f"geometry_net_{a}.onnx"
        if p.is_file():
            out += [(f"learned-{a}", "learned", p), (f"hybrid-{a}", "hybrid", p)]
    return out


def _targets(ds, max_images):
    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    keys = sorted({(t.scene_id, t.im_id) for t in targets})[:max_images]
    return [t for t in targets if (t.scene_id, t.im_id) in set(keys)]


def share_5deg_5pct(ds, estimates, targets) -> float:
    """Share of target GT instances whose closest estimate is within 5 degrees and 5 % of the diameter."""
    est = {}
    for e in estimates:
        est.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    ok = []
    for t in targets:
        image = ds.load_scene(t.scene_id).images[t.im_id]
        gts = sorted([g for g in image.gt if g.obj_id == t.obj_id], key=lambda g: -(g.visib_fract or 1))[: t.inst_count]
        cands = list(est.get((t.scene_id, t.im_id, t.obj_id), []))
        for g in gts:
            if not cands:
                ok.append(False)
                continue
            e = min(cands, key=lambda c: np.linalg.norm(c.t - g.t))
            cands.remove(e)
            d = ds.models_info[t.obj_id].diameter
            ok.append(rotation_angle_deg(g.R, e.R) < 5.0 and np.linalg.norm(g.t - e.t) < 0.05 * d)
    return float(np.mean(ok)) if ok else float("nan")


def _refine_all(ds, coarse, make_estimator) -> tuple:
    """Refine every coarse estimate; (estimates, mean refinement seconds per object, stage means)."""
    out, secs, stages = [], [], {}
    scenes = {}
    with make_estimator() as est:
        for e in coarse:
            if e.scene_id not in scenes:
                scenes.clear()
                scenes[e.scene_id] = ds.load_scene(e.scene_id)
            image = scenes[e.scene_id].images[e.im_id]
            det = gt_detections(image, e.obj_id, 1)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = e.R, e.t
            try:
                res = est.refine(image.load_rgb(), image.K, T, bbox=det[0].bbox if det else None,
                                 mask=det[0].get_mask() if det else None, obj_id=e.obj_id)
            except RefPoseError:
                continue
            if res.success:
                secs.append(res.timings["refinement"])
                for k, v in res.timings.items():
                    stages.setdefault(k, []).append(v)
                out.append(PoseEstimate.from_pose(e.scene_id, e.im_id, e.obj_id, res.score, res.cam_from_obj))
    return out, float(np.mean(secs)) if secs else float("nan"), {k: float(np.mean(v)) for k, v in stages.items()}


def run_dataset(root: Path, out: Path, *, max_images, cache_dir, models_dir: Path, only=None) -> dict:
    """All refiners on one dataset; returns {refiner: {AR, share_5_5, refine_s, stages}}."""
    ds = read_bop_dataset(root)
    targets = _targets(ds, max_images)
    out.mkdir(parents=True, exist_ok=True)
    coarse_csv = out / "coarse.csv"
    if not coarse_csv.is_file():
        cfg = EstimatorConfig(refine_iterations=0)
        run_bop_estimation(root, coarse_csv, options=BopRunOptions(max_images=max_images, progress=False),
                           estimator_factory=lambda m: PoseEstimator.from_bop_models(m, config=cfg, cache_dir=cache_dir))
    coarse = read_bop_results(coarse_csv, check_times=False)
    rows = {"coarse": _scores(ds, coarse, targets, float("nan"), {})}
    for name, mode, geo in refiner_variants(models_dir):
        if only and name not in only:
            continue
        cfg = EstimatorConfig(refiner=mode)

        def make(cfg=cfg, geo=geo, mode=mode):
            nets = None if mode == "classical" else LearnedRefiner(geometry_path=geo)
            return PoseEstimator.from_bop_models(ds.models_dir, config=cfg, cache_dir=cache_dir, learned_refiner=nets)

        est, secs, stages = _refine_all(ds, coarse, make)
        write_bop_results(out / f"{name}.csv", est, check_times=False)
        rows[name] = _scores(ds, est, targets, secs, stages)
        print(f"{root.name} {name}: {json.dumps({k: v for k, v in rows[name].items() if k != 'stages'})}",
              file=sys.stderr, flush=True)
    return rows


def _scores(ds, estimates, targets, secs, stages) -> dict:
    s = evaluate_bop19(ds, estimates, targets=targets, progress=False)
    return {"AR": s.ar, "AR_MSSD": s.ar_mssd, "AR_MSPD": s.ar_mspd, "AR_VSD": s.ar_vsd,
            "share_5_5": share_5deg_5pct(ds, estimates, targets), "n_estimates": len(estimates),
            "n_targets": s.n_targets, "refine_s_per_object": secs, "stages": stages}


def _markdown(results: dict, command: str) -> str:
    lines = [f"`{command}`", ""]
    for ds_name, rows in results.items():
        lines += [f"### {ds_name}", "", "| refiner | AR | AR_MSSD | AR_MSPD | AR_VSD | within 5°/5 % | refine s/object |",
                  "|---|---|---|---|---|---|---|"]
        for name, r in rows.items():
            vsd = "-" if r["AR_VSD"] is None else f"{r['AR_VSD']:.3f}"
            lines.append(f"| {name} | {r['AR']:.3f} | {r['AR_MSSD']:.3f} | {r['AR_MSPD']:.3f} | {vsd} | "
                         f"{r['share_5_5']:.3f} | {r['refine_s_per_object']:.3f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", action="append", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--cache", type=Path, default=None, help="Template cache folder.")
    ap.add_argument("--refiners", default=None, help="Comma-separated subset of the refiners (default: all).")
    ap.add_argument("--models-dir", type=Path, default=None,
                    help="Folder of the geometry_net*.onnx files (default: models_onnx/; a candidate network can be "
                         "benchmarked before it is shipped).")
    args = ap.parse_args(argv)
    from models_onnx import model_path

    models_dir = args.models_dir or model_path("geometry_net.onnx").parent
    t0 = time.perf_counter()
    results = {}
    for root in args.dataset:
        results[root.name] = run_dataset(root, args.out / root.name, max_images=args.max_images,
                                         cache_dir=args.cache, models_dir=models_dir,
                                         only=set(args.refiners.split(",")) if args.refiners else None)
    command = "python benchmarks/refiner_ablation.py " + " ".join(sys.argv[1:] if argv is None else argv)
    stem = "refiners" if not args.refiners else "refiners-" + args.refiners.replace(",", "+")
    write_json_atomic(args.out / f"{stem}.json", {"command": command, "seconds": time.perf_counter() - t0,
                                                    "results": results})
    write_text_atomic(args.out / f"{stem}.md", _markdown(results, command))
    print(_markdown(results, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
