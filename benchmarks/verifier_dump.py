"""Per-hypothesis data of the final choice, for choosing the verifier's weight offline (issue 9 item 3).

``dump``: runs ``bop diagnose``'s loop with ``final_verifier`` on (weight 0 by default, so the poses are the
verifier-off poses) and stores, per target, each refined hypothesis' rotation error (symmetry-aware, as
``bop diagnose`` counts), its score before the verifier, the verifier's logit, and the flip family (IoU >= 0.85)
of the two best hypotheses with their errors, chroma measure and logits; also ``results.csv`` for ``bop eval``.

``offline``: how often the hypothesis each weight would choose is within 15 degrees, the ceiling ("any"), the
pairwise AUC of the scores, and the flip-family picks.

    python benchmarks/verifier_dump.py dump DATASET OUT masks|boxes [FIELD=VALUE ...]
    python benchmarks/verifier_dump.py offline OUT [OUT ...]
"""

from __future__ import annotations

import json
import pickle
import sys
from pathlib import Path

import numpy as np

HIT_DEG = 15.0
WEIGHTS = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0)


def _config(pairs: list):
    from refpose_cv.config import EstimatorConfig

    cfg, changes = EstimatorConfig(), {"final_verifier": "head", "final_verifier_weight": 0.0}
    for item in pairs:
        key, value = item.split("=", 1)
        kind = type(getattr(cfg, key))
        changes[key] = (value.lower() == "true") if kind is bool else kind(value)
    return cfg.with_(**changes)


def _families(est, query: dict, hyp: np.ndarray, before: np.ndarray, gt: np.ndarray, sym_R: np.ndarray) -> list:
    """The flip families of the two best hypotheses (by the score before the verifier)."""
    from refpose_cv.diagnose import symmetric_rotation_errors_deg
    from refpose_cv.flips import flip_candidates, rate_poses
    from refpose_cv.refine import projected_bbox

    mesh, out = est.mesh(query["obj_id"]), []
    for h in np.argsort(-before)[:2]:
        fam = flip_candidates(hyp[h], mesh)
        chroma, ious, pixels = rate_poses(query["image"], query["K"], query["mask"], mesh, est._renderer, fam,
                                          projected_bbox(mesh, fam[0], query["K"]), est.config.flip_params())
        keep = ious >= 0.85
        logit = est._verifier.score(query["image"], query["K"], query["mask"], query["bbox"], mesh, est._renderer,
                                    list(fam[keep]))
        out.append(dict(h=int(h), err=symmetric_rotation_errors_deg(fam[keep][:, :3, :3], gt[:3, :3], sym_R),
                        chroma=chroma[keep], logit=logit))
    return out


def dump(dataset: str, out: Path, use_masks: bool, settings: list) -> None:
    import refpose_cv.diagnose as dg
    from refpose_cv.bop.results import write_bop_results
    from refpose_cv.estimator import PoseEstimator

    rows, query = [], {}
    estimate, diagnose_trace = PoseEstimator.estimate, dg.diagnose_trace

    def est_wrap(self, image, K, *, bbox=None, mask=None, obj_id=None, trace=None):
        query.update(image=image, K=np.asarray(K, float), bbox=bbox, mask=mask, obj_id=obj_id, est=self)
        return estimate(self, image, K, bbox=bbox, mask=mask, obj_id=obj_id, trace=trace)

    def trace_wrap(trace, final_pose, gt, sym_R, diameter, **kw):
        d = diagnose_trace(trace, final_pose, gt, sym_R, diameter, **kw)
        if "verifier" in trace:
            hyp = np.stack([p for p, _ in trace["hypotheses"]])
            before = np.array(trace["scores_before"])
            rows.append(dict(err=dg.symmetric_rotation_errors_deg(hyp[:, :3, :3], gt[:3, :3], sym_R), before=before,
                             logit=np.asarray(trace["verifier"]), final_err=d["final_err"],
                             fam=_families(query["est"], query, hyp, before, gt, sym_R)))
        return d

    PoseEstimator.estimate, dg.diagnose_trace = est_wrap, trace_wrap
    with PoseEstimator.from_bop_models(Path(dataset) / "models", config=_config(settings),
                                       cache_dir="/tmp/v-cache") as est:
        records = dg.diagnose_bop(dataset, est, use_masks=use_masks, progress=False)
    out.mkdir(parents=True, exist_ok=True)
    (out / "dump.pkl").write_bytes(pickle.dumps(rows))
    write_bop_results(out / "results.csv", dg.bop_estimates(records))
    summary = dg.summarize(records)
    (out / "diagnosis.json").write_text(json.dumps({"summary": summary, "targets": dg.records_to_dicts(records)}))
    print(json.dumps({k: round(v, 3) for k, v in summary.items()}))


def _auc(rows: list, key: str) -> float:
    ok = pairs = 0
    for r in rows:
        good, bad = r[key][r["err"] < HIT_DEG], r[key][r["err"] >= HIT_DEG]
        ok += int((good[:, None] > bad[None, :]).sum())
        pairs += good.size * bad.size
    return ok / max(pairs, 1)


def offline(out: Path) -> None:
    rows = [r for r in pickle.loads((out / "dump.pkl").read_bytes()) if r is not None]
    pick = {w: np.mean([r["err"][int(np.argmax(r["before"] + w * r["logit"]))] < HIT_DEG for r in rows])
            for w in WEIGHTS}
    alone = np.mean([r["err"][int(np.argmax(r["logit"]))] < HIT_DEG for r in rows])
    print(f"{out.name}: n={len(rows)} any={np.mean([r['err'].min() < HIT_DEG for r in rows]):.3f} "
          f"AUC before={_auc(rows, 'before'):.3f} logit={_auc(rows, 'logit'):.3f} logit alone={alone:.3f}")
    print("  " + " ".join(f"w{w}:{v:.3f}" for w, v in pick.items()))
    fams = [r["fam"][0] for r in rows if r["fam"] and (r["fam"][0]["err"] < HIT_DEG).any()]
    picks = {name: sum(bool(f["err"][i] < HIT_DEG) for f, i in zip(fams, idx)) for name, idx in (
        ("keep", [0] * len(fams)), ("logit", [int(np.argmax(f["logit"])) for f in fams]),
        ("chroma", [int(np.argmax(np.nan_to_num(f["chroma"], nan=-9.0))) for f in fams]))}
    print(f"  flip family with a good member: {len(fams)}; picks {picks}; "
          f"final<15: {sum(r['final_err'] < HIT_DEG for r in rows)}")


if __name__ == "__main__":
    if sys.argv[1] == "dump":
        dump(sys.argv[2], Path(sys.argv[3]), sys.argv[4] == "masks", sys.argv[5:])
    else:
        for d in sys.argv[2:]:
            offline(Path(d))
