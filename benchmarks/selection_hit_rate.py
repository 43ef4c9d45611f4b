"""Template selection on held-out objects: classical vs the ONNX classifier.

Objects not used in training (random_urdfs ids >= 500 and procedural shapes from the held-out seed
stream, see :func:`refpose_cv.training.data.object_set`). For each object: its template bank (N =
128), then queries rendered as ``refpose synth`` renders them (occluders, clutter, sensor effects),
cropped as the estimator crops them (``make_crop(visible box with detector jitter, K, 256, 1.4)``).

Hit rates (a candidate hits when its rotation ``Rz(angle) @ R_template`` is within 15 degrees of the
ground-truth rotation, up to the object's symmetries):

- top-1: the best-scored (angle, template) candidate;
- top-k (k = 4): any of the k candidates of the first hypothesis group (the seed and the next best
  within 40 degrees, from distinct templates; :func:`refpose_cv.coarse.group_hypotheses`), i.e. the
  k templates the estimator warps and votes first;
- oracle: any of the A x N candidates (the ceiling of both), and the ONNX pruning ceiling (any of the
  classical top-P).

With ``--bop N`` it also writes a small BOP dataset of the held-out objects and runs the full
estimator with each selector, reporting AR, AR_VSD / AR_MSSD / AR_MSPD and seconds per object.

Usage::

    python benchmarks/selection_hit_rate.py --objects 12 --queries 10 --bop 12 --out /tmp/sel_bench
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from refpose_cv.bop.symmetry import rotations_about_axis
from refpose_cv.coarse import group_hypotheses, rank_candidates
from refpose_cv.render import Renderer
from refpose_cv.selection import QueryCrop, inplane_angles, make_selector
from refpose_cv.synth import SynthConfig, load_photos, procedural_objects
from refpose_cv.templates import build_template_bank
from refpose_cv.training.data import PairConfig, object_set, rotation_errors_deg, sample_query

HIT_DEG = 15.0
K_TOP = 4


def symmetry_rotations(obj) -> np.ndarray:
    """(S, 3, 3) object-frame rotations that leave the object's look unchanged (identity included)."""
    rots = [np.eye(3)] + [np.asarray(T)[:3, :3] for T in obj.symmetries_discrete]
    for sym in obj.symmetries_continuous:
        rots += list(rotations_about_axis(np.radians(np.arange(10, 360, 10)), sym.axis))
    return np.stack(rots)


def candidate_errors(R_gt, bank, angles, syms) -> np.ndarray:
    """(A, N) rotation error in degrees, the minimum over the symmetries."""
    return np.min([rotation_errors_deg(R_gt @ S, bank.cam_from_obj[:, :3, :3], angles) for S in syms], axis=0)


def hits(scores, err, angles, bank) -> tuple:
    ranked = rank_candidates(scores, angles, bank, limit=200)
    group = group_hypotheses(ranked, hypotheses=1, k=K_TOP, separation_deg=25.0, neighbour_deg=40.0)[0]
    a = {round(float(x), 9): i for i, x in enumerate(angles)}
    e = [err[a[round(c.angle, 9)], c.template] for c in group]
    return e[0] < HIT_DEG, min(e) < HIT_DEG


def selection_benchmark(objects, *, queries: int, seed: int, top_p: int, weights=(0.0,)) -> dict:
    """Hit rates and scoring times of both selectors over ``queries`` queries per object."""
    rng = np.random.default_rng(seed)
    config = PairConfig()
    synth = SynthConfig(objects_per_image=1, distractors=1, size_fraction=(0.2, 0.5))
    photos = load_photos()
    distractors = procedural_objects(4, rng, diameter_range=(40.0, 200.0), texture_size=128, photos=photos)
    angles = inplane_angles(config.n_inplane)
    onnx = make_selector("onnx", top_p=top_p)
    blends = [make_selector("onnx", top_p=top_p, classical_weight=w) for w in weights if w]
    classical = onnx.classical
    rows = []
    with Renderer() as renderer:
        for obj in objects:
            bank = build_template_bank(obj.mesh, renderer, onnx, use_cache=False)
            syms = symmetry_rotations(obj)
            for _ in range(queries):
                q = None
                while q is None:
                    q = sample_query(renderer, obj, rng, config=config, synth=synth, photos=photos,
                                     distractors=distractors)
                err = candidate_errors(q.cam_from_obj[:3, :3], bank, angles, syms)
                for with_mask in (True, False):
                    crop = QueryCrop(q.rgb, q.visible if with_mask else None)
                    t0 = time.perf_counter()
                    s_cls = classical.score(crop, bank.features, angles)
                    t1 = time.perf_counter()
                    s_onnx = onnx.score(crop, bank.features, angles)
                    t2 = time.perf_counter()
                    top = np.argsort(-s_cls.ravel())[:top_p]
                    extra = {f"onnx_w{b.classical_weight:g}": hits(b.score(crop, bank.features, angles), err, angles, bank)
                             for b in blends}
                    rows.append({"object": obj.source, "mask": with_mask,
                                 "classical": hits(s_cls, err, angles, bank), "onnx": hits(s_onnx, err, angles, bank),
                                 "oracle": bool(err.min() < HIT_DEG), "pruned_oracle": bool(err.ravel()[top].min() < HIT_DEG),
                                 "t_classical": t1 - t0, "t_onnx": t2 - t1, **extra})
    onnx.close()
    out = {}
    for with_mask in (True, False):
        sub = [r for r in rows if r["mask"] == with_mask]
        key = "with_mask" if with_mask else "box_only"
        out[key] = {
            "queries": len(sub),
            "classical_top1": float(np.mean([r["classical"][0] for r in sub])),
            "classical_topk": float(np.mean([r["classical"][1] for r in sub])),
            "onnx_top1": float(np.mean([r["onnx"][0] for r in sub])),
            "onnx_topk": float(np.mean([r["onnx"][1] for r in sub])),
            "oracle": float(np.mean([r["oracle"] for r in sub])),
            "classical_top_p_oracle": float(np.mean([r["pruned_oracle"] for r in sub])),
            "seconds_classical": float(np.mean([r["t_classical"] for r in sub])),
            "seconds_onnx": float(np.mean([r["t_onnx"] for r in sub])),
        }
        for name in sub[0]:
            if name.startswith("onnx_w"):
                out[key][name + "_top1"] = float(np.mean([r[name][0] for r in sub]))
                out[key][name + "_topk"] = float(np.mean([r[name][1] for r in sub]))
    return out


def bop_benchmark(objects, out_dir: Path, *, images: int, seed: int) -> dict:
    """AR, the three recalls and seconds per object of the full estimator with each selector."""
    from refpose_cv.bop.dataset import read_bop_dataset
    from refpose_cv.bop.evaluate import evaluate_bop19
    from refpose_cv.bop.run import BopRunOptions, run_bop_estimation
    from refpose_cv.config import EstimatorConfig
    from refpose_cv.estimator import PoseEstimator
    from refpose_cv.synth import generate_dataset

    ds_dir = out_dir / "bop_heldout"
    if not (ds_dir / "camera.json").is_file():
        generate_dataset(ds_dir, objects, SynthConfig(images_per_scene=images, objects_per_image=2, distractors=1),
                         seed, overwrite=True)
    res = {}
    for name in ("classical", "onnx"):
        config = EstimatorConfig().with_(selector=name)
        factory = lambda models_dir: PoseEstimator.from_bop_models(ds_dir / "models", config=config,  # noqa: E731
                                                        cache_dir=out_dir / "cache")
        report = run_bop_estimation(ds_dir, out_dir / f"{name}.csv", estimator_factory=factory,
                                    options=BopRunOptions(progress=False))
        scores = evaluate_bop19(read_bop_dataset(ds_dir), report.estimates, progress=False)
        stages = report.stage_means()
        res[name] = {"ar": scores.ar, "ar_vsd": scores.ar_vsd, "ar_mssd": scores.ar_mssd, "ar_mspd": scores.ar_mspd,
                     "n_targets": scores.n_targets, "seconds_per_object": stages.get("total"),
                     "seconds_selection": stages.get("selection"), "failures": len(report.failures)}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=12, help="held-out objects (half procedural, half random_urdfs)")
    ap.add_argument("--queries", type=int, default=10, help="queries per object")
    ap.add_argument("--top-p", type=int, default=96, help="classical pairs the network rescores")
    ap.add_argument("--bop", type=int, default=0, help="images of a held-out BOP dataset for AR (0: skip)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--blend", type=float, nargs="*", default=[],
                    help="also score with these classical_weight values (network logit + w * classical z-score)")
    ap.add_argument("--out", type=Path, default=Path("selection_bench"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    objects = object_set("heldout", n_procedural=args.objects - args.objects // 2, n_urdf=args.objects // 2,
                         seed=args.seed)
    result = {"hit_deg": HIT_DEG, "k": K_TOP, "objects": [o.source for o in objects],
              "selection": selection_benchmark(objects, queries=args.queries, seed=args.seed + 1, top_p=args.top_p,
                                                       weights=tuple(args.blend))}
    print(json.dumps(result["selection"], indent=1), flush=True)
    if args.bop:
        result["bop"] = bop_benchmark(objects, args.out, images=args.bop, seed=args.seed + 2)
        print(json.dumps(result["bop"], indent=1))
    (args.out / "result.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
