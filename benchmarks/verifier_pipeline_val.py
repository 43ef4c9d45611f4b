"""Verifier v2's validation on the pipeline's own hypotheses (issue 9 item 3, sixth session, branch verify2).

The "pipeline" verifier data (``refpose train verifier --pipeline``, :mod:`refpose_cv.training.verifier_data`)
stores per query the poses the real pipeline made: its hypotheses after their first iterations, the flip
candidates its verifier rated, its final pose (``kind``). On the held-back validation objects (the trainer's
split, :func:`refpose_cv.training.train.split_objects`), for each verifier file: among the queries where one of
the pipeline's own poses is within 15 degrees, how often the verifier's top-scored pipeline pose is one (against
the final pose, the pipeline's own choice), and the pairwise AUC among them. Also the data's counts.

    python benchmarks/verifier_pipeline_val.py PARTS_DIR MODEL.onnx [MODEL.onnx ...]

(run with the training venv: the split comes from the trainer's module).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HIT_DEG = 15.0


def _logits(path: Path, inputs: np.ndarray) -> np.ndarray:
    from refpose_cv.onnx_session import cpu_session

    sess = cpu_session(path, threads=1)
    x = inputs.reshape(-1, *inputs.shape[2:]).astype(np.float32)
    out = sess.run(["logit"], {"pairs": x, "prior": np.zeros(len(x), np.float32)})[0]
    return np.asarray(out).reshape(inputs.shape[:2])


def _report(name: str, score: np.ndarray, err: np.ndarray, kind: np.ndarray, *, final: bool = True) -> str:
    """The top-scored own pose's hit rate and the AUC; ``final=False``: among the hypotheses and flip candidates
    only (what the verifier chooses among at run time; the final pose is refined further)."""
    from refpose_cv.training.verifier_data import KIND

    own = (kind != KIND["synthetic"]) & (final | (kind != KIND["final"]))
    hit = (err < HIT_DEG) & own
    has = hit.any(1)
    s = np.where(own, score, -np.inf)[has]
    top = hit[has][np.arange(has.sum()), np.argmax(s, 1)]
    ok = pairs = 0
    for row, h, o in zip(score[has], hit[has], own[has]):
        good, bad = row[h], row[o & ~h]
        ok += int((good[:, None] > bad[None, :]).sum())
        pairs += good.size * bad.size
    return f"{name}: top-scored own pose a hit {top.mean():.3f} ({top.sum()}/{has.sum()}), AUC {ok / max(pairs, 1):.3f}"


def main(parts: Path, models: list) -> None:
    from refpose_cv.training.train import split_objects
    from refpose_cv.training.verifier_data import KIND

    files = sorted(parts.glob("obj_*.npz"))
    data = [dict(np.load(f)) for f in files]
    err, kind = np.concatenate([d["err"] for d in data]), np.concatenate([d["kind"] for d in data])
    names = {v: k for k, v in KIND.items()}
    print(f"{len(files)} objects, {len(err)} queries, {err.size} poses; data {sum(float(d['seconds']) for d in data):.0f} s")
    for k in sorted(names):
        sel = kind == k
        print(f"  {names[k]}: {sel.sum()} ({(err[sel] < HIT_DEG).sum()} positive, {(err[sel] >= HIT_DEG).sum()} negative)")
    own = kind != KIND["synthetic"]
    print(f"  queries with an own pose within {HIT_DEG:g} deg: {((err < HIT_DEG) & own).any(1).sum()}; final a hit: "
          f"{((err < HIT_DEG) & (kind == KIND['final'])).any(1).sum()}")
    _, val = split_objects(74, 0.12, 0)  # the trainer's split of the 74 training objects (HeadRecipe defaults)
    vi = [i for i, f in enumerate(files) if int(f.stem.split("_")[1]) in set(val.tolist())]
    print(f"validation objects present: {[files[i].stem for i in vi]}")
    x = np.concatenate([data[i]["inputs"] for i in vi])
    e, k = np.concatenate([data[i]["err"] for i in vi]), np.concatenate([data[i]["kind"] for i in vi])
    final = np.where(k == KIND["final"], 1.0, 0.0)
    print(_report("final pose (the pipeline's choice)", final, e, k))
    for m in models:
        logits = _logits(Path(m), x)
        print(_report(Path(m).name, logits, e, k))
        print("  " + _report("without the final pose", logits, e, k, final=False))


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2:])
