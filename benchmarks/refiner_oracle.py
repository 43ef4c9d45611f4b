"""What limits the hybrid refiner? Its PnP fed with the true query geometry, against the classical refiner.

    python benchmarks/refiner_oracle.py --out OUT [--dataset BENCH --coarse COARSE.csv] [--scenes 6]
        [--geometry models_onnx/geometry_net_warp.onnx ...]

Every refiner starts from the same poses and runs M = 5 steps:

- the held-out rendered scenes of ``tests/test_refine_learned.py`` (``refine_data.heldout_refine_scenes``:
  a blob, an extrusion and a box, started 10 degrees and 3 % of the diameter off), and
- optionally the coarse poses ``COARSE.csv`` of a BOP dataset with GT masks (the ``coarse.csv`` that
  ``benchmarks/refiner_ablation.py`` writes), each matched to the nearest GT instance of its object.

Refiners: ``classical`` (DIS flow + PnP, :func:`refpose_cv.refine.refine_classical`), ``hybrid:FILE`` for each
geometry network given, and **oracles**: the hybrid's own pose step
(:func:`refpose_cv.refine_learned.hybrid_pose`, the same crop around the current pose, the same positional-code
decoding, the same PnP/RANSAC settings (the threshold scaled with the crop side) and the known visible mask) fed with the query's true geometry, rendered at
the GT pose in that crop:

- ``oracle-S``: at crop side S (64 is the network's, 128 the next size up);
- ``oracle-S-1/8``: true at 1/8 of S (the mean of each 8 x 8 cell) and bilinearly upsampled: a perfect geo head
  without convex upsampling;
- ``oracle-S-flowE``: the true map sampled along a smooth random displacement with mean length E crop pixels
  (a flow error of E px, spatially correlated as a network's is; a fresh field at every step; pixels whose
  sample leaves the object are dropped). E = 1.74 px at 64 is the warp network's validation flow EPE, and
  E at 128 twice an error at 64 is the same error relative to the crop.

Reported per set and refiner: mean rotation error (degrees), mean translation error / diameter, the share
within 5 degrees and 5 % of the diameter, and on the BOP set its BOP19 AR (an oracle also repairs starts far
outside a refiner's range, so its AR is a loose bound) and the same errors over the starts within 20 degrees and
10 % of the diameter, the range the refiners are trained for. Writes ``OUT/oracle.json`` and
``OUT/oracle.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from refpose_cv.atomic import write_json_atomic, write_text_atomic
from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import ImageQuery, crop_image
from refpose_cv.flow import FlowEstimator
from refpose_cv.geometry import rotation_angle_deg
from refpose_cv.posenc import decode_posenc, normalize_coords, posenc
from refpose_cv.refine import RefineState, refine_classical
from refpose_cv.refine_learned import (LearnedRefineParams, LearnedRefiner, hybrid_pose, iterate_steps,
                                       refine_learned)
from refpose_cv.refine_views import NET_SIZE, reference_crops
from refpose_cv.render import Renderer

#: (name, crop side, 1/8-resolution truth, smooth flow error in crop pixels)
ORACLES = (("oracle-64", 64, False, 0.0), ("oracle-64-1/8", 64, True, 0.0), ("oracle-64-flow0.25", 64, False, 0.25),
           ("oracle-64-flow0.5", 64, False, 0.5), ("oracle-64-flow1.0", 64, False, 1.0),
           ("oracle-64-flow1.74", 64, False, 1.74), ("oracle-128", 128, False, 0.0),
           ("oracle-128-1/8", 128, True, 0.0), ("oracle-128-flow1.0", 128, False, 1.0),
           ("oracle-128-flow1.74", 128, False, 1.74), ("oracle-128-flow3.48", 128, False, 3.48))

#: A start "near" the truth: within the range the refiners are trained for (rotation <= 18 deg, 10 % of the diameter).
NEAR_DEG, NEAR_REL = 20.0, 0.10


def _cell_mean(u: np.ndarray, m: np.ndarray, r: int = 8) -> np.ndarray:
    """u (S, S, 3) averaged over the masked pixels of each r x r cell, bilinearly upsampled back (mask-normalised)."""
    S = u.shape[0]
    w = m.astype(np.float32)
    num = (u * w[..., None]).reshape(S // r, r, S // r, r, 3).sum((1, 3))
    den = w.reshape(S // r, r, S // r, r).sum((1, 3))
    up_num = cv2.resize(num / (r * r), (S, S), interpolation=cv2.INTER_LINEAR)
    up_den = cv2.resize(den / (r * r), (S, S), interpolation=cv2.INTER_LINEAR)
    return up_num / np.maximum(up_den, 1e-6)[..., None]


def _displaced(u: np.ndarray, m: np.ndarray, epe_px: float, rng) -> tuple:
    """u, m sampled along a smooth random displacement whose mean length over ``m`` is ``epe_px``."""
    S = u.shape[0]
    if not m.any():
        return u, m
    d = cv2.resize(rng.normal(size=(9, 9, 2)).astype(np.float32), (S, S), interpolation=cv2.INTER_CUBIC)
    d *= epe_px / max(float(np.linalg.norm(d, axis=2)[m].mean()), 1e-9)
    ys, xs = np.mgrid[0:S, 0:S].astype(np.float32)
    mx, my = xs + d[..., 0], ys + d[..., 1]
    u2 = cv2.remap(u.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    m2 = cv2.remap(m.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
    return u2, m & m2


def oracle_step(query: ImageQuery, gt: np.ndarray, mesh, renderer, spec: tuple, params, rng):
    """A pose step function for :func:`iterate_steps`: the hybrid's PnP on the true geometry (see the module doc)."""
    _, size, coarse, epe = spec

    def step(pose):
        crop, _ = reference_crops(mesh, pose, query.K, size=size)
        q = renderer.render(mesh, gt, crop.K, (size, size), color=False)
        m = q.mask & crop_image(query.mask, crop, interpolation=cv2.INTER_NEAREST)
        u = np.where(q.mask[..., None], normalize_coords(q.geometry, mesh.bbox_min, mesh.bbox_max), 0.0)
        u = decode_posenc(posenc(u.astype(np.float32)))  # the network's output decoding
        if coarse:
            u = _cell_mean(u, m)
        if epe > 0:
            u, m = _displaced(u, m, epe, rng)
        if int(m.sum()) < 12:
            return None
        return hybrid_pose(u, m, mesh, crop.K, pose, scaled, rng)

    # The RANSAC threshold is in network-crop pixels: the same share of the crop at every size.
    scaled = dataclasses.replace(params, reproj_px=params.reproj_px * size / NET_SIZE)
    return step


def _errors(pose, gt, diameter) -> tuple:
    return rotation_angle_deg(pose[:3, :3], gt[:3, :3]), float(np.linalg.norm(pose[:3, 3] - gt[:3, 3])) / diameter


def _refine_one(name, query, start, gt, mesh, renderer, nets) -> np.ndarray:
    """The refined pose (4, 4) of one refiner from ``start``."""
    params = LearnedRefineParams(mode="hybrid", iterations=5)
    rng = np.random.default_rng(0)
    if name == "classical":
        cfg = EstimatorConfig()
        st = refine_classical(query, RefineState(start), mesh, renderer, nets["flow"],
                              cfg.refine_params(with_mask=query.mask is not None), iterations=5, rng=rng)
        return st.cam_from_obj
    if name.startswith("hybrid:"):
        return refine_learned(query, RefineState(start), mesh, renderer, nets[name], params, rng=0).cam_from_obj
    spec = next(s for s in ORACLES if s[0] == name)
    return iterate_steps(start, oracle_step(query, gt, mesh, renderer, spec, params, rng), params)[0]


def _summary(errs: np.ndarray) -> dict:
    return {"rot_deg": float(errs[:, 0].mean()), "trans_rel": float(errs[:, 1].mean()),
            "median_rot_deg": float(np.median(errs[:, 0])),
            "share_5_5": float(np.mean((errs[:, 0] < 5.0) & (errs[:, 1] < 0.05))), "n": int(len(errs))}


def _bop_cases(dataset: Path, coarse_csv: Path):
    """(query, start, gt, mesh, estimate key) of every coarse estimate, matched to the nearest GT instance."""
    from refpose_cv.bop.dataset import read_bop_dataset
    from refpose_cv.bop.detections import gt_detections
    from refpose_cv.bop.results import read_bop_results
    from refpose_cv.mesh import load_mesh

    ds = read_bop_dataset(dataset)
    meshes = {}
    for e in read_bop_results(coarse_csv, check_times=False):
        image = ds.load_scene(e.scene_id).images[e.im_id]
        gts = [g for g in image.gt if g.obj_id == e.obj_id]
        det = gt_detections(image, e.obj_id, 1)
        if not gts or not det:
            continue
        g = min(gts, key=lambda g: np.linalg.norm(g.t - e.t))
        start, gt = np.eye(4), np.eye(4)
        start[:3, :3], start[:3, 3] = e.R, e.t
        gt[:3, :3], gt[:3, 3] = g.R, g.t
        if e.obj_id not in meshes:
            meshes[e.obj_id] = load_mesh(ds.model_path(e.obj_id), units="mm")
        yield ImageQuery(image.load_rgb(), image.K, det[0].get_mask()), start, gt, meshes[e.obj_id], e


def _bop_ar(dataset: Path, estimates: list) -> float:
    from refpose_cv.bop.dataset import read_bop_dataset, targets_from_gt
    from refpose_cv.bop.evaluate import evaluate_bop19

    ds = read_bop_dataset(dataset)
    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    keys = {(e.scene_id, e.im_id) for e in estimates}
    return float(evaluate_bop19(ds, estimates, targets=[t for t in targets if (t.scene_id, t.im_id) in keys],
                                progress=False).ar)


def run_set(cases, names, renderer, nets, *, with_ar=None) -> dict:
    """Per refiner: the error summary over ``cases`` (and the BOP AR when ``with_ar`` is the dataset)."""
    from refpose_cv.bop.results import PoseEstimate

    errs = {n: [] for n in ["start", *names]}
    est = {n: [] for n in names}
    for query, start, gt, mesh, key in cases:
        errs["start"].append(_errors(start, gt, mesh.diameter))
        for n in names:
            pose = _refine_one(n, query, start, gt, mesh, renderer, nets)
            errs[n].append(_errors(pose, gt, mesh.diameter))
            if key is not None:
                est[n].append(PoseEstimate.from_pose(key.scene_id, key.im_id, key.obj_id, 1.0, pose))
    out = {n: _summary(np.array(e)) for n, e in errs.items()}
    near = np.array([r <= NEAR_DEG and t <= NEAR_REL for r, t in errs["start"]])
    for n, e in errs.items():
        out[n]["per_case"] = np.round(np.array(e), 4).tolist()
        if near.any() and not near.all():
            out[n]["near"] = _summary(np.array(e)[near])
    if with_ar is not None:
        for n in names:
            out[n]["AR"] = _bop_ar(with_ar, est[n])
    return out


def _markdown(results: dict, command: str) -> str:
    lines = [f"`{command}`", ""]
    for set_name, rows in results.items():
        ar = any("AR" in r for r in rows.values())
        lines += [f"### {set_name}", "", "| refiner | mean rot ° | median rot ° | mean trans / diam | 5°/5 % |"
                  + (" AR |" if ar else ""), "|---|---|---|---|---|" + ("---|" if ar else "")]
        for n, r in rows.items():
            lines.append(f"| {n} | {r['rot_deg']:.2f} | {r['median_rot_deg']:.2f} | {r['trans_rel']:.3f} | "
                         f"{r['share_5_5']:.2f} |" + (f" {r['AR']:.3f} |" if ar and "AR" in r else (" — |" if ar else "")))
        near = {n: r["near"] for n, r in rows.items() if "near" in r}
        if near:
            lines += ["", f"Starts within {NEAR_DEG:.0f}° and {NEAR_REL:.0%} of the diameter "
                      f"({near['start']['n']} of {rows['start']['n']}):", "",
                      "| refiner | mean rot ° | median rot ° | mean trans / diam | 5°/5 % |", "|---|---|---|---|---|"]
            lines += [f"| {n} | {r['rot_deg']:.2f} | {r['median_rot_deg']:.2f} | {r['trans_rel']:.3f} | "
                      f"{r['share_5_5']:.2f} |" for n, r in near.items()]
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--dataset", type=Path, default=None, help="BOP dataset with GT masks (with --coarse).")
    ap.add_argument("--coarse", type=Path, default=None, help="Coarse poses (BOP CSV) of --dataset.")
    ap.add_argument("--scenes", type=int, default=6, help="Held-out rendered scenes (0: none).")
    ap.add_argument("--geometry", type=Path, action="append", default=[], help="Geometry ONNX run as hybrid:NAME.")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime threads.")
    ap.add_argument("--refiners", default=None, help="Comma-separated subset of the refiners (default: all).")
    args = ap.parse_args(argv)
    from refpose_cv.training.refine_data import heldout_refine_scenes

    t0 = time.perf_counter()
    names = ["classical", *[f"hybrid:{p.name}" for p in args.geometry], *[s[0] for s in ORACLES]]
    if args.refiners:
        names = [n for n in names if n in args.refiners.split(",") or n.startswith("hybrid:")]
    results = {}
    with Renderer() as renderer:
        nets = {"flow": FlowEstimator(), **{f"hybrid:{p.name}": LearnedRefiner(geometry_path=p, threads=args.threads)
                                            for p in args.geometry}}
        if args.scenes:
            cases = ((ImageQuery(img.rgb, img.K, inst.mask_visib), start, inst.cam_from_obj, mesh, None)
                     for mesh, img, inst, start in heldout_refine_scenes(renderer, args.scenes))
            results["held-out scenes"] = run_set(cases, names, renderer, nets)
            print(_markdown(results, ""), file=sys.stderr, flush=True)
        if args.dataset is not None:
            results[args.dataset.name] = run_set(_bop_cases(args.dataset, args.coarse), names, renderer, nets,
                                                 with_ar=args.dataset)
    command = "python benchmarks/refiner_oracle.py " + " ".join(sys.argv[1:] if argv is None else argv)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "oracle.json", {"command": command, "seconds": time.perf_counter() - t0,
                                                 "results": results})
    write_text_atomic(args.out / "oracle.md", _markdown(results, command))
    print(_markdown(results, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
