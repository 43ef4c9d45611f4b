"""Selection heads on the held-back validation objects of head training data (issue 9, seventeenth session).

For one or more ``refpose train head`` data files of one object list (``head_data.npz``; concatenated as the
trainer concatenates them), the trainer's validation split (:func:`refpose_cv.training.train.split_objects`,
``HeadRecipe``'s fraction and seed) and each exported head: hit@1 / hit@4 of the stored pairs ranked by the
head's logit (with the stored standardised prior, as at run time with ``head_prior_weight`` 0), next to the
training-free order the pairs are stored in; all queries, those with their visible mask and the box-only ones.
A head is run on the data's features whatever encoder it was trained on (how v2 does on EfficientNet-Lite0's
features is one of the questions).

    python benchmarks/head_val.py DATA.npz [DATA.npz ...] --model v2=models_onnx/selection_head_v2.onnx \\
        --model v6=runs/head_v6/selection_head.onnx [--seed 0]

(run with the training venv: the split comes from the trainer's module).
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def head_scores(path, inputs: np.ndarray, prior: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Logits (Q, K) of the head ONNX file at ``path`` on stored pairs ``inputs`` (Q, K, 27, h, w) float16 and
    their priors (Q, K) float32."""
    from refpose_cv.onnx_session import cpu_session

    sess = cpu_session(path, threads=1)
    out = []
    for i in range(0, len(inputs), chunk):
        x = inputs[i:i + chunk].astype(np.float32)
        p = prior[i:i + chunk].astype(np.float32)
        out.append(sess.run(["logit"], {"pairs": x.reshape(-1, *x.shape[2:]), "prior": p.reshape(-1)})[0]
                   .reshape(len(x), -1))
    return np.concatenate(out)


def main(argv=None) -> None:
    from refpose_cv.training.head_train import HeadRecipe, _load, hits_at
    from refpose_cv.training.train import split_objects

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="+")
    ap.add_argument("--model", action="append", default=[], help="NAME=PATH of an exported head (repeatable).")
    ap.add_argument("--seed", type=int, default=0, help="The trainer's --seed (the split).")
    args = ap.parse_args(argv)
    data = _load(args.data)
    _, va_obj = split_objects(data["n_objects"], HeadRecipe().val_fraction, args.seed)
    idx = np.flatnonzero(np.isin(data["query_object"], va_obj))
    pos, masked = data["err"][idx] < HeadRecipe().positive_deg, data["has_mask"][idx].astype(bool)
    scores = {"training-free": -np.arange(pos.shape[1], dtype=np.float32)[None].repeat(len(idx), 0)}
    for item in args.model:
        name, _, path = item.partition("=")
        scores[name] = head_scores(path, data["inputs"][idx], data["prior"][idx])
    rows = {}
    for name, s in scores.items():
        rows[name] = {f"{part}_hit@{k}": hits_at(s[sel], pos[sel], k)
                      for part, sel in (("all", np.ones(len(idx), bool)), ("masks", masked), ("boxes", ~masked))
                      for k in (1, 4)}
    print(json.dumps({"val_objects": [int(o) for o in va_obj], "n_queries": int(len(idx)),
                      "n_masks": int(masked.sum()), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
