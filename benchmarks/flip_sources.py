"""Where do the final flips come from? And would local features turn them back? (issue 9, flip target)

Reads a ``bop diagnose`` run (``diagnosis.json``: every target's final pose, its best hypothesis' error) and,
for every target, renders the final pose's outline-keeping flip family (:func:`refpose_cv.flips.flip_candidates`,
the candidates the pipeline's flip recheck compares) on the query. Each *flipped* target (final 150-180 degrees
off, declared symmetries counted) is put in one class:

* ``compared``: a member of the final pose's family within 15 degrees of the truth keeps the outline
  (IoU >= ``--min-iou``): the recheck had the truth among its candidates and the measure picked wrong;
* ``filtered``: a member is within 15 degrees but its outline differs (IoU below the threshold): never compared;
* ``lost_hyp``: no family member is near the truth, but a hypothesis after its first iterations was (the choice
  or the flip check lost it);
* ``near``: neither, but a member is within 45 degrees (a flip of the final pose is proposed, misaligned: its
  rating sees it tens of degrees off);
* ``never``: none of these: the truth (or a flip of the final pose that reaches it) was never proposed.

Then, over every target whose family holds a member within 15 degrees that keeps the outline (flipped ones and
correct ones alike), each measure picks the member it rates best among those that keep the outline: "right"
is the share of picks within 15 degrees (the chroma rule adds the final's agreement to all alike, so it is the
argmax of chroma; ``features`` is :class:`refpose_cv.flip_features.QueryFeatures`; ``both`` their sum).

Usage::

    python benchmarks/flip_sources.py DATASET RUN [--masks/--no-masks] [--out sources.json]
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter, defaultdict

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.bop.symmetry import get_symmetry_transformations
from refpose_cv.diagnose import symmetric_rotation_errors_deg
from refpose_cv.flip_features import FeatureParams, QueryFeatures
from refpose_cv.flips import FlipParams, flip_candidates, rate_poses
from refpose_cv.mesh import load_mesh
from refpose_cv.refine import projected_bbox
from refpose_cv.render import Renderer

CLASSES = ("compared", "filtered", "lost_hyp", "near", "never")


def _gt_instance(image, rec):
    """The GT instance of a diagnosis record: same object, translation nearest the final pose's."""
    inst = [g for g in image.gt if g.obj_id == rec["obj_id"]]
    t = np.asarray(rec["cam_from_obj"])[:3, 3] if rec["cam_from_obj"] is not None else np.zeros(3)
    return min(inst, key=lambda g: np.linalg.norm(g.t - t))


def iter_targets(ds, recs):
    """(record, BOP image, mesh, declared symmetries) of each diagnosis record, meshes and scenes loaded once."""
    meshes, syms, scenes = {}, {}, {}
    for rec in recs:
        o = rec["obj_id"]
        if o not in meshes:
            meshes[o] = load_mesh(ds.model_path(o))
            syms[o] = get_symmetry_transformations(ds.models_info[o], 0.01)[0]
        if rec["scene_id"] not in scenes:
            scenes[rec["scene_id"]] = ds.load_scene(rec["scene_id"])
        yield rec, scenes[rec["scene_id"]].images[rec["im_id"]], meshes[o], syms[o]


def target_row(rec, image, rgb, mesh, sym, renderer, use_masks: bool, args) -> dict:
    """Family errors, IoUs and the measures' ratings of one target."""
    g = _gt_instance(image, rec)
    final = np.asarray(rec["cam_from_obj"], np.float64)
    if args.at_truth:  # the truth, a refined pose's error away, instead of the final pose
        final = _perturbed(g.cam_from_obj, args.at_truth, np.random.default_rng(rec["im_id"] * 1000 + rec["obj_id"]))
        rec = dict(rec, flip=False, best_hyp_err=0.0)
    fam = flip_candidates(final, mesh)
    err = symmetric_rotation_errors_deg(fam[:, :3, :3], g.R, sym)
    mask = image.load_mask_visib(g.gt_id) if use_masks else None
    bbox = projected_bbox(mesh, final, image.K)
    t0 = time.process_time()
    chroma, iou, _ = rate_poses(rgb, image.K, mask, mesh, renderer, fam, bbox, FlipParams(), min_iou=0.0)
    t1 = time.process_time()
    box = g.bbox_visib if g.bbox_visib is not None else bbox
    qf = QueryFeatures(rgb, image.K, mask, box, mesh, renderer, FeatureParams(**args.feature))
    counts = qf.counts(fam)
    t2 = time.process_time()
    return {"obj": rec["obj_id"], "im": rec["im_id"], "scene": rec["scene_id"], "flip": bool(rec["flip"]),
            "final_err": rec["final_err"], "best_hyp_err": rec["best_hyp_err"], "err": err.tolist(),
            "iou": iou.tolist(), "chroma": np.nan_to_num(chroma, nan=0.0).tolist(), "counts": counts.tolist(),
            "n_query": qf.n_query, "s_chroma": t1 - t0, "s_features": t2 - t1}


def _perturbed(pose: np.ndarray, deg: float, rng) -> np.ndarray:
    """``pose`` (4, 4) turned ``deg`` degrees about a random axis through the camera-frame origin of the object."""
    import cv2

    axis = rng.normal(size=3)
    dR, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(deg))
    out = pose.copy()
    out[:3, :3] = dR @ pose[:3, :3]
    return out


def classify(row, min_iou: float) -> str:
    err, iou = np.array(row["err"]), np.array(row["iou"])
    if np.any((err < 15) & (iou >= min_iou)):
        return "compared"
    if np.any(err < 15):
        return "filtered"
    if row["best_hyp_err"] < 15:
        return "lost_hyp"
    return "near" if err.min() < 45 else "never"


def picks(row, min_iou: float, half: float, weight: float) -> dict:
    """Is each measure's best member (among those keeping the outline) within 15 degrees?"""
    err, iou = np.array(row["err"]), np.array(row["iou"])
    ok = iou >= min_iou
    c = np.array(row["counts"], np.float64)
    feat = c / (c + half)
    out = {}
    for name, s in (("keep", -np.arange(len(err), dtype=float)), ("chroma", np.array(row["chroma"])),
                    ("features", feat), ("both", np.array(row["chroma"]) + weight * feat)):
        s = np.where(ok, s, -np.inf)
        out[name] = bool(err[int(np.argmax(s))] < 15)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("run")
    p.add_argument("--masks", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--min-iou", type=float, default=0.85)
    p.add_argument("--weight", type=float, default=1.0, help="weight of the feature score in 'both'")
    p.add_argument("--feature", type=json.loads, default={}, help="FeatureParams fields as JSON")
    p.add_argument("--at-truth", type=float, default=0.0, metavar="DEG",
                   help="rate the truth's family (turned DEG degrees) instead of the final pose's")
    p.add_argument("--rows", help="summarize the rows of a saved --out file (DATASET and RUN are ignored)")
    p.add_argument("--out")
    args = p.parse_args()
    if args.rows:  # the table again from a saved --out file
        rows = json.load(open(args.rows))["rows"]
        print(json.dumps(summarize(rows, args), indent=1))
        return
    ds = read_bop_dataset(args.dataset)
    recs = [r for r in json.load(open(f"{args.run}/diagnosis.json"))["targets"] if r["cam_from_obj"] is not None]
    with Renderer() as renderer:
        rows = [target_row(rec, image, image.load_rgb(), mesh, sym, renderer, args.masks, args)
                for rec, image, mesh, sym in iter_targets(ds, recs)]
    report = summarize(rows, args)
    print(json.dumps(report, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"report": report, "rows": rows}, f, indent=1)


def _pairwise(cand, min_iou: float) -> dict:
    """Over targets with a good member: how often its feature count beats / loses to every other member's."""
    win = lose = 0
    for r in cand:
        err, iou, c = np.array(r["err"]), np.array(r["iou"]), np.array(r["counts"])
        good = (err < 15) & (iou >= min_iou)
        bad = ~good & (iou >= min_iou)
        if not bad.any():
            continue
        win += int(c[good].max() > c[bad].max())
        lose += int(c[good].max() < c[bad].max())
    return {"feat_win": win, "feat_lose": lose}


def summarize(rows, args) -> dict:
    half = FeatureParams(**args.feature).half_count
    by_obj = defaultdict(list)
    for r in rows:
        by_obj[r["obj"]].append(r)
    out = {}
    for key, rs in [("all", rows)] + [(str(o), v) for o, v in sorted(by_obj.items())]:
        flipped = [r for r in rs if r["flip"]]
        cls = Counter(classify(r, args.min_iou) for r in flipped)
        cand = [r for r in rs if classify(r, args.min_iou) == "compared" or
                (not r["flip"] and r["err"][0] < 15 and r["iou"][0] >= args.min_iou)]
        pk = [picks(r, args.min_iou, half, args.weight) for r in cand]
        out[key] = {"n": len(rs), "flips": len(flipped), **{c: cls.get(c, 0) for c in CLASSES},
                    "n_cand": len(cand), **{f"right_{m}": int(sum(x[m] for x in pk)) for m in
                                            ("keep", "chroma", "features", "both")},
                    "s_features": float(np.mean([r["s_features"] for r in rs])), **_pairwise(cand, args.min_iou)}
    return out


if __name__ == "__main__":
    main()
