"""The selection head: its network, training (BCE + listwise loss, checkpoints, resume) and ONNX export.

The network (:class:`SelectionHead`) reads one (angle, template) pair's
:func:`~refpose_cv.selection.encoder_head.pair_inputs` (27 x 8 x 8: a 5 x 5 local correlation volume of the
frozen encoder's stride-16 features, the template silhouette and the query mask weight) through three 3 x 3
convolutions, pools them (mean over the template silhouette and max over all cells) and, with the pair's
standardised training-free score (so it learns a correction of that order, not a new one), gives one logit.

Loss, per query (its training-free top-K pairs, :mod:`refpose_cv.training.head_data`): binary cross-entropy of
each pair against "within ``positive_deg`` of the truth", plus ``listwise_weight`` times the softmax
cross-entropy of the positives among the K (what re-ranking needs: a positive first). Validation is on
whole held-back training objects: the fraction of queries whose first pair is positive (hit@1) and with a
positive among the first four (hit@4), for the head's order and for the training-free order.
"""

from __future__ import annotations

import json
import logging
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..errors import InputError
from ..selection.encoder_head import HEAD_RADIUS, pair_prior
from .train import split_objects
from .onnx_metadata import write_metadata

__all__ = ["SelectionHead", "HeadRecipe", "train_head", "export_head_onnx", "hits_at", "initial_weights"]

log = logging.getLogger(__name__)

IN_CHANNELS = (2 * HEAD_RADIUS + 1) ** 2 + 2


class SelectionHead(nn.Module):
    """(B, 27, h, w) pair inputs and (B,) standardised training-free scores -> (B,) logits."""

    def __init__(self, width: int = 48):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(IN_CHANNELS, width, 3, padding=1), nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=1), nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=1), nn.ReLU())
        self.fc = nn.Sequential(nn.Linear(2 * width + 1, width), nn.ReLU(), nn.Linear(width, 1))
        # The logit starts as the training-free order (prior_scale x prior) and learns a correction of it.
        self.prior_scale = nn.Parameter(torch.tensor(1.0))
        nn.init.zeros_(self.fc[-1].weight)

    def forward(self, pairs: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        f = self.body(pairs)
        sil = pairs[:, IN_CHANNELS - 2:IN_CHANNELS - 1]  # the template's silhouette fraction per cell
        inside = (f * sil).sum((2, 3)) / (sil.sum((2, 3)) + 1e-3)
        correction = self.fc(torch.cat([inside, f.amax((2, 3)), prior[:, None]], 1)).squeeze(1)
        return self.prior_scale * prior + correction


@dataclass(frozen=True)
class HeadRecipe:
    """How the selection head is trained."""

    epochs: int = 15
    batch_queries: int = 48
    """Queries per step (each with its K pairs)."""
    lr: float = 2e-3
    weight_decay: float = 1e-4
    width: int = 32
    positive_deg: float = 15.0
    listwise_weight: float = 1.0
    mirror: bool = True
    """Augment by mirroring the pair inputs left-right and up-down (each with probability 0.5)."""
    val_fraction: float = 0.12
    """Fraction of the training objects held back (whole objects) for validation."""
    seed: int = 0
    max_seconds: float = 3600.0
    """Stop after this much wall time (the checkpoint says how many epochs ran)."""


def hits_at(scores: np.ndarray, positive: np.ndarray, k: int) -> float:
    """Fraction of queries (rows of (Q, K) ``scores``) with a positive among their ``k`` best-scored pairs."""
    if len(scores) == 0:
        return float("nan")
    order = np.argsort(-scores, axis=1, kind="stable")[:, :k]
    return float(np.take_along_axis(positive, order, axis=1).any(1).mean())


def _loss(model, x, prior, y, listwise_weight: float) -> torch.Tensor:
    """x (B, K, 27, h, w), prior (B, K), y (B, K) {0, 1}: mean BCE + listwise cross-entropy of the positives."""
    B, K = y.shape
    logits = model(x.reshape(B * K, *x.shape[2:]), prior.reshape(B * K)).reshape(B, K)
    loss = F.binary_cross_entropy_with_logits(logits, y)
    has = y.sum(1) > 0
    if listwise_weight and bool(has.any()):
        lg = logits[has]
        pos = torch.logsumexp(lg.masked_fill(y[has] < 0.5, -1e4), 1)
        loss = loss + listwise_weight * (torch.logsumexp(lg, 1) - pos).mean()
    return loss


def _scores(model, x: np.ndarray, prior: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Head logits (Q, K) of stored inputs (Q, K, 27, h, w) and priors (Q, K)."""
    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(x), chunk):
            xb = torch.from_numpy(x[i:i + chunk].astype(np.float32))
            pb = torch.from_numpy(prior[i:i + chunk].astype(np.float32)).reshape(-1)
            out.append(model(xb.reshape(-1, *xb.shape[2:]), pb).reshape(len(xb), -1).numpy())
    return np.concatenate(out) if out else np.zeros((0, x.shape[1]), np.float32)


def _validate(model, data: dict, idx: np.ndarray, positive_deg: float) -> dict:
    pos = data["err"][idx] < positive_deg
    head = _scores(model, data["inputs"][idx], data["prior"][idx])
    base = -np.arange(pos.shape[1], dtype=np.float32)[None].repeat(len(idx), 0)  # stored in training-free order
    res = {}
    for name, s in (("head", head), ("base", base), ("head+prior", head + data["base_z"][idx])):
        for k in (1, 4):
            res[f"{name}_hit@{k}"] = hits_at(s, pos, k)
    return res


_KEYS = ("inputs", "err", "base_z", "has_mask", "query_object")


def _load(paths) -> dict:
    """One data file, or several of the same object list concatenated (object ``i`` of each file is object ``i``:
    their ``object_source`` must agree where both have it)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    parts, sources = [], []
    for path in paths:
        with np.load(path) as z:
            parts.append({k: z[k] for k in _KEYS})
            src = [str(s) for s in z["object_source"]]
        common = min(len(src), len(sources))
        if src[:common] != sources[:common]:
            raise InputError(f"data_path: {path} lists other objects than {paths[0]}; pass files of one object list")
        sources = sources if len(sources) >= len(src) else src
        if parts[0]["inputs"].shape[1:] != parts[-1]["inputs"].shape[1:]:
            raise InputError(f"data_path: {path} has pairs of shape {parts[-1]['inputs'].shape[1:]}, "
                             f"{paths[0]} {parts[0]['inputs'].shape[1:]}")
    data = {k: np.concatenate([p[k] for p in parts]) for k in _KEYS}
    data["n_objects"] = len(sources)
    data["prior"] = pair_prior(data["base_z"])
    return data


def _start(out_dir: Path, recipe: HeadRecipe, resume: bool, init=None) -> tuple:
    """Model, optimiser and the state to continue from (epoch, history, best) for a fresh or resumed run."""
    torch.manual_seed(recipe.seed)
    model = SelectionHead(recipe.width)
    opt = torch.optim.AdamW(model.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    state = {"epoch": 0, "history": [], "best": -1.0, "seconds": 0.0}
    ck = out_dir / "checkpoint.pt"
    if resume and ck.is_file():
        saved = torch.load(ck, map_location="cpu", weights_only=False)
        if saved["recipe"] != asdict(recipe):
            log.warning("resuming with another recipe than %s was trained with", ck)
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        state = {k: saved[k] for k in state}
    elif init is not None:  # a fresh run from another run's weights (the verifier from the selection head's)
        model.load_state_dict(initial_weights(init))
    return model, opt, state


def initial_weights(init) -> dict:
    """The network weights (a state dict of float32 tensors) of ``init``: a checkpoint (.pt, its ``model``) or an
    exported head (.onnx, :func:`export_head_onnx`: its initializers carry the parameters' names), so a run can
    start from a shipped file when no checkpoint of it is left."""
    init = Path(init)
    if init.suffix != ".onnx":
        return torch.load(init, map_location="cpu", weights_only=False)["model"]
    import onnx
    from onnx import numpy_helper

    weights = {t.name: torch.from_numpy(numpy_helper.to_array(t).copy()) for t in onnx.load(str(init)).graph.initializer}
    names = set(SelectionHead().state_dict())
    if not names <= set(weights):
        raise InputError(f"init: {init} lacks the head's parameters {sorted(names - set(weights))}")
    return {k: v for k, v in weights.items() if k in names}


def _mirror(x: torch.Tensor, axis: str) -> torch.Tensor:
    """Pair inputs (B, K, 27, h, w) as if query and template were both mirrored left-right ("x") or up-down
    ("y"): the cells flip and the window offsets (dy, dx) become (dy, -dx) or (-dy, dx); the label is kept."""
    w = 2 * HEAD_RADIUS + 1
    dy, dx = np.divmod(np.arange(w * w), w)
    perm = (dy * w + (w - 1 - dx)) if axis == "x" else ((w - 1 - dy) * w + dx)
    order = torch.from_numpy(np.concatenate([perm, [w * w, w * w + 1]]))
    return x[:, :, order].flip(-1 if axis == "x" else -2)


def _epoch(model, opt, data: dict, train_idx: np.ndarray, recipe: HeadRecipe, rng) -> float:
    model.train()
    losses = []
    order = rng.permutation(train_idx)
    for i in range(0, len(order), recipe.batch_queries):
        b = np.sort(order[i:i + recipe.batch_queries])
        x = torch.from_numpy(data["inputs"][b].astype(np.float32))
        for axis in ("x", "y"):
            if recipe.mirror and rng.random() < 0.5:
                x = _mirror(x, axis)
        y = torch.from_numpy((data["err"][b] < recipe.positive_deg).astype(np.float32))
        prior = torch.from_numpy(data["prior"][b].astype(np.float32))
        loss = _loss(model, x, prior, y, recipe.listwise_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return float(np.mean(losses))


def train_head(data_path, out_dir, recipe: HeadRecipe = HeadRecipe(), *, resume: bool = False, threads: int = 1,
               on_epoch=None, init=None) -> dict:
    """Train the head on ``data_path`` (:func:`~refpose_cv.training.head_data.generate_head_data`; or a list of
    such files of the same object list, concatenated); each epoch
    writes ``OUT/checkpoint.pt``, the best validation epoch (mean of head hit@1 and hit@4) ``OUT/best.pt``.
    ``init``: a checkpoint whose weights a fresh (not resumed) run starts from.

    Returns the summary dict (epochs, seconds, hardware, the validation history and the best epoch's numbers).
    """
    torch.set_num_threads(int(threads))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = _load(data_path)
    tr_obj, va_obj = split_objects(data["n_objects"], recipe.val_fraction, recipe.seed)
    train_idx = np.flatnonzero(np.isin(data["query_object"], tr_obj))
    val_idx = np.flatnonzero(np.isin(data["query_object"], va_obj))
    model, opt, state = _start(out_dir, recipe, resume, init)
    rng = np.random.default_rng([recipe.seed, state["epoch"]])
    t0 = time.perf_counter() - state["seconds"]
    while state["epoch"] < recipe.epochs and time.perf_counter() - t0 < recipe.max_seconds:
        loss = _epoch(model, opt, data, train_idx, recipe, rng)
        val = _validate(model, data, val_idx, recipe.positive_deg)
        state["epoch"] += 1
        state["seconds"] = time.perf_counter() - t0
        state["history"].append({"epoch": state["epoch"], "train_loss": loss, "val": val})
        score = 0.5 * (val["head_hit@1"] + val["head_hit@4"])
        saved = {"model": model.state_dict(), "opt": opt.state_dict(), "recipe": asdict(recipe), **state}
        if score > state["best"]:
            state["best"] = saved["best"] = score
            torch.save(saved, out_dir / "best.pt")
        torch.save(saved, out_dir / "checkpoint.pt")
        if on_epoch:
            on_epoch(state["epoch"], state["history"][-1])
    best = max(state["history"], key=lambda h: 0.5 * (h["val"]["head_hit@1"] + h["val"]["head_hit@4"]))
    return {"epochs": state["epoch"], "seconds": state["seconds"], "threads": threads,
            "hardware": f"{platform.processor() or platform.machine()}, {threads} torch thread(s), CPU",
            "n_train_queries": int(len(train_idx)), "n_val_queries": int(len(val_idx)),
            "pairs_per_query": int(data["err"].shape[1]), "best_epoch": best["epoch"], "best_val": best["val"],
            "history": state["history"]}


def export_head_onnx(checkpoint, onnx_path, *, metadata: dict | None = None) -> tuple:
    """Write ``onnx_path`` (inputs ``pairs`` (B, 27, 8, 8) and ``prior`` (B,) float32, output ``logit`` (B,), B
    dynamic) from a
    checkpoint, and return (path, max |onnx - torch|) on a random batch; raises when it is above 1e-4."""
    from ..onnx_session import cpu_session

    onnx_path = Path(onnx_path)
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    model = SelectionHead(state["recipe"]["width"])
    model.load_state_dict(state["model"])
    model.eval()
    x = torch.randn(7, IN_CHANNELS, 8, 8, generator=torch.Generator().manual_seed(0))
    x[:, -2:] = x[:, -2:].abs().clamp(max=1.0)
    prior = torch.linspace(-2.0, 0.0, 7)
    torch.onnx.export(model, (x, prior), str(onnx_path), dynamo=False, opset_version=17,
                      input_names=["pairs", "prior"], output_names=["logit"],
                      dynamic_axes={"pairs": {0: "B"}, "prior": {0: "B"}, "logit": {0: "B"}})
    write_metadata(onnx_path, {"producer": "refpose_cv.training.head_train",
                               "input": "refpose_cv.selection.encoder_head.pair_inputs",
                               "recipe": json.dumps(state["recipe"]), "epochs": str(state["epoch"])}, metadata)
    sess = cpu_session(onnx_path, threads=1)
    with torch.no_grad():
        ref = model(x, prior).numpy()
    err = float(np.abs(sess.run(["logit"], {"pairs": x.numpy(), "prior": prior.numpy()})[0] - ref).max())
    if err > 1e-4:
        raise RuntimeError(f"ONNX export of {checkpoint} differs from torch by {err:g}")
    return onnx_path, err
