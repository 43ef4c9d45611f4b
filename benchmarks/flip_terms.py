"""Which score term of the flip check ranks a flip above the truth? (issue 9, flips on symmetric shapes)

Runs the estimator again on chosen targets (the flipped targets of a ``bop diagnose`` run's shape-symmetric
subset by default; the same configuration and seed give the same poses, checked against the run) with
:func:`refpose_cv.flips.choose_flip` instrumented. For every call (the hypotheses' flip check, then the
recheck) it rates each hypothesis' whole flip family (:func:`refpose_cv.flips.flip_candidates` with the spin
members) term by term as the check does, ``agreement + weight * chroma + verifier + encoder``:

* ``agree``: the hypothesis' score (render-and-compare agreement, verifier already added): the silhouette term,
  shared by a family;
* ``chroma``: ``FlipParams.weight`` x the colour-ratio correlation on the flip crop (:func:`refpose_cv.flips.rate_poses`);
* ``verif``: ``final_verifier_weight`` x the verifier logit relative to the hypothesis';
* ``enc``: ``flip_encoder_weight`` x the stride-8 encoder similarity relative to the hypothesis'.

Per call it prints the winner (what the pipeline chose) and the best-rated "right" member (within 15 degrees of
the truth, declared symmetries counted) with its status in the pipeline (``rated``; ``outline``: IoU below
``min_iou``; ``pixels``; ``cut64``: a spin member dropped by the ``spin_size`` ranking; ``cut_top``: past
``spin_top``), each term of both and the term that favours the winner most (``culprit``). The truth itself
(the ground-truth pose, not refined) is rated on the same crop as a reference.

Usage::

    python benchmarks/flip_terms.py DATASET --run RUN [--no-masks] [--set F=V ...] [--out rows.json]
    python benchmarks/flip_terms.py DATASET --target SCENE/IM/OBJ ... [--no-masks] [--set F=V ...]
    python benchmarks/flip_terms.py - --rows rows.json       # the table again from a saved --out file
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field

import numpy as np

import refpose_cv.flips as flips
from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.diagnose import DiagnoseParams, _instances, _symmetries, symmetric_rotation_errors_deg
from refpose_cv.estimator import PoseEstimator
from refpose_cv.refine import projected_bbox

TERMS = ("agree", "chroma", "verif", "enc")


@dataclass
class _Recorder:
    """What the instrumented estimate saw: the verifier of the query and every choose_flip call's breakdown."""

    est: PoseEstimator
    gt_pose: np.ndarray
    sym: np.ndarray
    verify: object = None
    calls: list = field(default_factory=list)


def _family_terms(rec: _Recorder, query, mesh, pose, agreement: float, params) -> dict:
    """Terms (n,) of every member of ``pose``'s full flip family, its errors and its status in the pipeline."""
    c = rec.est.config
    renderer = rec.est._renderer
    full = flips.flip_candidates(pose, mesh, params.spin)
    _, index, _, _, unrated = flips._rated_family(query, mesh, renderer, pose, params)
    everyone = np.concatenate([full, rec.gt_pose[None]])  # the truth last, rated on the hypothesis' crop
    chroma, iou, pixels = flips.rate_poses(query.image, query.K, query.mask, mesh, renderer, everyone,
                                           projected_bbox(mesh, pose, query.K), params, min_iou=0.0)
    verif = np.zeros(len(everyone))
    if rec.verify is not None:
        v = rec.verify.score(list(everyone))
        verif = c.final_verifier_weight * (v - v[0])
    enc = np.zeros(len(everyone))
    if c.flip_encoder_weight > 0:
        enc = c.flip_encoder_weight * rec.est._flip_encoder_score(everyone, query, mesh)
    status = []
    n_base = len(flips.flip_candidates(pose, mesh))
    pos = {int(i): k for k, i in enumerate(index)}
    for i in range(len(full)):
        if iou[i] < params.min_iou:
            status.append("outline")
        elif pixels[i] < params.min_pixels:
            status.append("pixels")
        elif i not in pos:
            status.append("cut64")
        elif unrated[pos[i]]:
            status.append("cut_top" if i >= n_base else "unrated")
        else:
            status.append("rated")
    err = symmetric_rotation_errors_deg(everyone[:, :3, :3], rec.gt_pose[:3, :3], rec.sym)
    return dict(agree=np.full(len(everyone), agreement), chroma=params.weight * np.nan_to_num(chroma), verif=verif,
                enc=enc, err=err, iou=iou, status=status + ["truth"], spin=np.arange(len(everyone)) >= n_base)


def _member(fam: dict, h: int, i: int) -> dict:
    terms = {t: float(fam[t][i]) for t in TERMS}
    return dict(h=h, i=int(i), err=float(fam["err"][i]), iou=float(fam["iou"][i]), status=fam["status"][i],
                spin=bool(fam["spin"][i]),
                total=float(sum(terms.values())), **terms)


def _breakdown(rec: _Recorder, query, mesh, poses, agreements, params, chosen) -> dict:
    """One choose_flip call: the winner, the best right member, the truth's rating, and the culprit term."""
    agreements = np.asarray(agreements, np.float64)
    order = np.argsort(-agreements, kind="stable")[: params.hypotheses]
    members, truth = [], None
    for h in order:
        fam = _family_terms(rec, query, mesh, np.asarray(poses[h], np.float64), float(agreements[h]), params)
        members += [_member(fam, int(h), i) for i in range(len(fam["err"]) - 1)]
        if truth is None:
            truth = _member(fam, int(h), len(fam["err"]) - 1)
    h, flip = chosen
    winner = next(m for m in members if m["h"] == h and m["i"] == flip)
    right = [m for m in members if m["err"] < 15.0]
    best_right = max(right, key=lambda m: (m["status"] == "rated", m["total"])) if right else None
    out = dict(winner=winner, right=best_right, truth=truth, n_right=len(right),
               margin=params.margin, culprit=None)
    if best_right is not None and winner["err"] >= 15.0:
        delta = {t: winner[t] - best_right[t] for t in TERMS}
        out["delta"] = delta
        out["culprit"] = _culprit(delta)
    return out


def _culprit(delta: dict) -> str:
    """The term that favours the winner over the right member most; "margin" when the right member is rated at or
    above the winner (the winner is then the hypothesis, which a candidate must beat by ``FlipParams.margin``)."""
    return max(delta, key=delta.get) if sum(delta.values()) > 0 else "margin"


def _instrumented(rec: _Recorder):
    """Patch choose_flip and the estimator's flip extra so that every call is broken down into ``rec``."""
    original, extra_of = flips.choose_flip, rec.est._flip_extra

    def flip_extra(verify, feats=None, seen=None):
        rec.verify = verify if rec.est.config.final_verifier_flips else None
        return extra_of(verify, feats, seen)

    def choose_flip(query, mesh, renderer, poses, agreements, params=flips.FlipParams(), *, extra=None):
        pose, h, flip = original(query, mesh, renderer, poses, agreements, params, extra=extra)
        rec.calls.append(_breakdown(rec, query, mesh, poses, agreements, params, (h, flip)))
        return pose, h, flip

    rec.est._flip_extra = flip_extra
    flips.choose_flip = choose_flip
    return lambda: setattr(flips, "choose_flip", original) or rec.est.__dict__.pop("_flip_extra", None)


def run_target(est, ds, key, use_masks: bool, final=None) -> list:
    """The breakdown rows of one target ``key`` (scene, im, obj): one per instance (the one nearest ``final``)."""
    scene, im, obj = key
    image = ds.load_scene(scene).images[im]
    declared, _ = _symmetries(ds, obj, est.mesh, DiagnoseParams(), {})
    inst = _instances(image, obj, 10, use_masks)
    if final is not None:
        inst = [min(inst, key=lambda x: np.linalg.norm(x[0].t - np.asarray(final)[:3, 3]))]
    rows = []
    for g, bbox, mask in inst:
        # mask_preset: a masked query is estimated by the estimator's twin under the preset's fields
        work = est._masked if mask is not None and est._masked is not None else est
        rec = _Recorder(work, g.cam_from_obj, declared)
        undo = _instrumented(rec)
        try:
            res = est.estimate(image.load_rgb(), image.K, bbox=bbox, mask=mask, obj_id=obj)
        finally:
            undo()
        err = float(symmetric_rotation_errors_deg(res.cam_from_obj[:3, :3], g.R, declared)[0]) if res.success \
            else 180.0
        same = None if final is None else bool(np.allclose(res.cam_from_obj, np.asarray(final), atol=1e-6))
        rows.append(dict(key=list(key), final_err=err, score=float(res.score), same_as_run=same, calls=rec.calls))
    return rows


def _fmt(m) -> str:
    if m is None:
        return "none"
    return (f"h{m['h']}#{m['i']}{'s' if m['spin'] else ''} {m['err']:5.1f}d iou {m.get('iou', float('nan')):.3f} {m['status']:7s} "
            + " ".join(f"{t}={m[t]:+.3f}" for t in TERMS) + f" tot={m['total']:+.3f}")


def print_rows(rows) -> None:
    for r in rows:
        s, i, o = r["key"]
        print(f"== scene {s} im {i} obj {o}: final {r['final_err']:.1f} deg, score {r['score']:.2f}, "
              f"same as run: {r['same_as_run']}")
        for k, c in enumerate(r["calls"]):
            name = "check" if k == 0 else f"recheck{k}"
            print(f"  {name}: winner {_fmt(c['winner'])}")
            print(f"  {' ' * len(name)}  right  {_fmt(c['right'])}  (right members: {c['n_right']})")
            print(f"  {' ' * len(name)}  truth  {_fmt(c['truth'])}")
            if c["culprit"]:
                d = c["delta"]
                print(f"  {' ' * len(name)}  winner - right: " + " ".join(f"{t} {d[t]:+.3f}" for t in TERMS)
                      + f"  -> culprit {c['culprit']}")


def _summary(rows) -> None:
    """Per call kind: how often a right member existed, was rated, and which term lost it."""
    from collections import Counter

    for k, name in ((0, "check"), (1, "recheck")):
        calls = [r["calls"][k] for r in rows if len(r["calls"]) > k]
        lost = [c for c in calls if c["winner"]["err"] >= 15.0]
        status = Counter(c["right"]["status"] if c["right"] else "absent" for c in lost)
        culprit = Counter(c["culprit"] for c in lost if c["culprit"] and c["right"]["status"] == "rated")
        truth = sum(c["truth"]["total"] > c["winner"]["total"] + c["margin"] for c in lost)
        print(f"{name}: {len(calls)} calls, winner wrong in {len(lost)}; right member there: {dict(status)}; "
              f"culprit term where it was rated: {dict(culprit)}; the exact truth rated over the winner by the "
              f"margin: {truth}")


def main() -> None:
    from cli.options import make_config

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("--run", help="a bop diagnose run: its shape-symmetric flipped targets (--all: every flip)")
    p.add_argument("--all", action="store_true", help="with --run: every flipped target, not only the subset's")
    p.add_argument("--target", action="append", default=[], help="SCENE/IM/OBJ (repeatable)")
    p.add_argument("--masks", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--cache", default="/tmp/lead-cache")
    p.add_argument("--set", action="append", default=[], dest="settings")
    p.add_argument("--max", type=int, default=0, help="at most this many targets")
    p.add_argument("--out")
    p.add_argument("--rows", help="print the table of a saved --out file instead (DATASET is ignored)")
    args = p.parse_args()
    if args.rows:
        rows = json.load(open(args.rows))
        for c in (c for r in rows for c in r["calls"] if c.get("delta")):
            c["culprit"] = _culprit(c["delta"])
        print_rows(rows)
        print("---")
        _summary(rows)
        return
    ds = read_bop_dataset(args.dataset)
    jobs = [(tuple(int(v) for v in t.split("/")), None) for t in args.target]
    if args.run:
        recs = json.load(open(f"{args.run}/diagnosis.json"))["targets"]
        jobs += [((r["scene_id"], r["im_id"], r["obj_id"]), r["cam_from_obj"]) for r in recs
                 if r["flip"] and r["cam_from_obj"] is not None and (args.all or r.get("shape_sym"))]
    jobs = jobs[: args.max] if args.max else jobs
    config = make_config(settings=tuple(args.settings))
    rows = []
    with PoseEstimator.from_bop_models(ds.models_dir, config=config, cache_dir=args.cache) as est:
        for key, final in jobs:
            rows += run_target(est, ds, key, args.masks, final)
            print_rows(rows[-1:])
    print("---")
    _summary(rows)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1, default=float)


if __name__ == "__main__":
    main()
