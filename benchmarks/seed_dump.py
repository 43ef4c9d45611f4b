"""More hypothesis seeds ranked by the verifier: choose the number of seeds and the ranking rule offline.

``dump``: runs ``bop diagnose``'s loop with ``hypothesis_seeds=N`` but no refinement (the first start is
returned as it is; with ``hypothesis_seed_pose=candidate`` not even the warping), and stores per target every
seed's rotation error (symmetry-aware, as ``bop diagnose`` counts), the verifier's logit of its pose and the
selector's score, in the selector's order.

``offline``: how often a seed within 15 degrees is among the ``hypotheses`` seeds each rule keeps, against the
first ``hypotheses`` (the default) and any of the N (the ceiling).

    python benchmarks/seed_dump.py dump DATASET OUT masks|boxes CACHE [FIELD=VALUE ...]
    python benchmarks/seed_dump.py offline OUT [OUT ...]
"""

from __future__ import annotations

import pickle
import sys
import time
from pathlib import Path

import numpy as np

HIT_DEG = 15.0


def _config(pairs: list):
    from refpose_cv.config import EstimatorConfig

    cfg, changes = EstimatorConfig(), {"hypothesis_seeds": 16}
    for item in pairs:
        key, value = item.split("=", 1)
        kind = type(getattr(cfg, key))
        changes[key] = (value.lower() == "true") if kind is bool else kind(value)
    return cfg.with_(**changes)


def dump(dataset: str, out: Path, use_masks: bool, cache: str, settings: list) -> None:
    import refpose_cv.diagnose as dg
    from refpose_cv.estimator import PoseEstimator
    from refpose_cv.geometry import ray_rotation
    from refpose_cv.refine import RefineState

    config = _config(settings)
    rows, diagnose_trace = [], dg.diagnose_trace

    def no_refinement(self, query, mesh, starts, rng, trace=None, *args, **kwargs):
        if trace is not None:
            trace["hypotheses"] = [(p.copy(), 0.0) for p in starts]
        return 0, RefineState(starts[0])

    def trace_wrap(trace, final_pose, gt, sym_R, diameter, **kw):
        pool = trace["seed_pool"]
        ray = ray_rotation(trace["crop_K"], kw["crop_size"])
        err = dg.symmetric_rotation_errors_deg(np.einsum("ij,njk->nik", ray, pool["R"]), gt[:3, :3], sym_R)
        rows.append(dict(err=err, logit=np.asarray(pool["logit"]), score=np.asarray(pool["score"])))
        return diagnose_trace(trace, final_pose, gt, sym_R, diameter, **kw)

    PoseEstimator._refine_hypotheses, dg.diagnose_trace = no_refinement, trace_wrap
    if config.hypothesis_seed_pose == "candidate":
        PoseEstimator._coarse_starts = lambda self, q, groups, bank, mesh, params, rng: [
            np.eye(4) for _ in groups]
    t0 = time.process_time()
    with PoseEstimator.from_bop_models(Path(dataset) / "models", config=config, cache_dir=cache) as est:
        dg.diagnose_bop(dataset, est, use_masks=use_masks, progress=False)
    out.mkdir(parents=True, exist_ok=True)
    (out / "seeds.pkl").write_bytes(pickle.dumps(rows))
    print(f"{len(rows)} targets, {time.process_time() - t0:.1f} s CPU")


def _kept_hit(rows: list, hypotheses: int, keep: int, weight: float, n: int) -> float:
    from refpose_cv.coarse import keep_seeds

    hits = []
    for r in rows:
        m = min(n, len(r["err"]))
        kept = keep_seeds(r["logit"][:m], r["score"][:m], hypotheses=hypotheses, keep_first=keep, prior_weight=weight)
        hits.append(bool((r["err"][kept] < HIT_DEG).any()))
    return float(np.mean(hits))


def offline(out: Path, hypotheses: int = 4) -> None:
    rows = pickle.loads((out / "seeds.pkl").read_bytes())
    print(f"{out.name}: n={len(rows)} default(first {hypotheses})="
          f"{np.mean([(r['err'][:hypotheses] < HIT_DEG).any() for r in rows]):.3f}")
    for n in (6, 8, 12, 16):
        anyn = np.mean([(r["err"][:n] < HIT_DEG).any() for r in rows])
        cells = [f"k{k}w{w:g}:{_kept_hit(rows, hypotheses, k, w, n):.3f}" for k in (0, 1, 2) for w in (0.0, 0.5, 1.0)]
        print(f"  N={n:2d} any={anyn:.3f} " + " ".join(cells))


if __name__ == "__main__":
    if sys.argv[1] == "dump":
        dump(sys.argv[2], Path(sys.argv[3]), sys.argv[4] == "masks", sys.argv[5], sys.argv[6:])
    else:
        for d in sys.argv[2:]:
            offline(Path(d))
