"""Training loop of the template classifier: BCE on flow-accuracy labels, checkpoints and resume.

Runs on the CPU (``threads`` torch threads) or on a CUDA GPU when one is available. Each epoch
writes ``checkpoint.pt`` (model, optimiser, scheduler, epoch, history, RNG state); ``resume=True``
continues from it. The epoch with the best validation AUC is kept as ``best.pt``.
"""

from __future__ import annotations

import logging
import platform
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from .labels import EPE_PX, MIN_COVISIBLE
from .model import TemplateClassifier
from .recipe import ClassifierRecipe, load_pairs

__all__ = ["train_classifier", "split_objects", "auc"]

log = logging.getLogger(__name__)


def split_objects(n_objects: int, val_fraction: float, seed: int) -> tuple:
    """(train object ids, validation object ids): whole objects, chosen by ``seed``."""
    order = np.random.default_rng(seed).permutation(n_objects)
    n_val = max(1, int(round(val_fraction * n_objects))) if n_objects > 1 else 0
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U); nan when one class is absent."""
    labels = labels.astype(bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = np.empty(len(scores))
    ranks[np.argsort(scores, kind="stable")] = np.arange(1, len(scores) + 1)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _batch(data: dict, idx: np.ndarray, device, rng=None) -> tuple:
    q = torch.from_numpy(data["query"][idx]).to(device).float()
    t = torch.from_numpy(data["templates"][data["pair_object"][idx], data["template"][idx]]).to(device).float()
    if rng is not None:
        # Joint augmentations that leave "flow between the two is accurate" unchanged.
        if rng.random() < 0.5:
            q, t = q.flip(3), t.flip(3)
        perm = [0] + list(1 + rng.permutation(3))
        q, t = q[:, perm], t[:, perm]
    y = torch.from_numpy(data["y"][idx]).to(device).float()
    return q, t, y


def _evaluate(model, data, idx, device, batch_size) -> dict:
    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(idx), batch_size):
            q, t, _ = _batch(data, idx[i:i + batch_size], device)
            out.append(model(q, t).float().cpu().numpy())
    s = np.concatenate(out) if out else np.zeros(0)
    y = data["y"][idx]
    loss = float(F.binary_cross_entropy_with_logits(torch.from_numpy(s), torch.from_numpy(y).float())) if len(s) else 0.0
    return {"loss": loss, "auc": auc(s, y), "accuracy": float(((s > 0) == y).mean()) if len(s) else float("nan")}


def train_classifier(pairs_path, out_dir, recipe: ClassifierRecipe, *, resume: bool = False, threads: int = 2,
                     device: str | None = None, on_epoch=None) -> dict:
    """Train on ``pairs_path``; checkpoints in ``out_dir``. Returns the summary (history, hardware, seconds).

    Parameters
    ----------
    recipe : the epochs, batch size, learning rate, validation split and seed.
    resume : continue from ``out_dir/checkpoint.pt`` (its recipe must match).
    threads : torch CPU threads.
    device : "cpu", "cuda", or None for CUDA when available.
    on_epoch : callable(epoch, record) after each epoch.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(threads))
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    data, tr, va, val_obj = _load_split(pairs_path, recipe)
    pos = float(data["y"][tr].sum())
    pos_weight = float(np.sqrt(max(len(tr) - pos, 1.0) / max(pos, 1.0)))

    torch.manual_seed(recipe.seed)
    model = TemplateClassifier().to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    steps = max(1, recipe.epochs * int(np.ceil(len(tr) / recipe.batch_size)))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=recipe.lr, total_steps=steps, pct_start=0.1,
                                                final_div_factor=20.0)
    history, start, best_auc, seconds = [], 0, -1.0, 0.0
    rng = np.random.default_rng(recipe.seed)
    ckpt = out_dir / "checkpoint.pt"
    if resume and ckpt.is_file():
        history, start, best_auc, seconds = _resume(ckpt, (model, opt, sched), recipe, rng, device)
    pw = torch.tensor(pos_weight, device=device)
    for epoch in range(start, recipe.epochs):
        t0 = time.perf_counter()
        losses = _train_epoch((model, opt, sched), data, rng.permutation(tr), recipe.batch_size, device, rng, pw)
        val = _evaluate(model, data, va, device, 256)
        seconds += time.perf_counter() - t0
        record = {"epoch": epoch, "train_loss": float(np.mean(losses)) if losses else 0.0, "val": val,
                  "seconds": seconds}
        history.append(record)
        score = val["auc"] if np.isfinite(val["auc"]) else -record["train_loss"]
        if score > best_auc or not (out_dir / "best.pt").is_file():
            best_auc = score
            torch.save({"model": model.state_dict(), "epoch": epoch, "val": val}, out_dir / "best.pt")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "epoch": epoch, "history": history, "best_auc": best_auc, "seconds": seconds,
                    "rng": rng.bit_generator.state, "recipe": recipe.to_json()}, ckpt)
        log.info("epoch %d: train loss %.4f, val loss %.4f, val AUC %.3f (%.0f s)", epoch, record["train_loss"],
                 val["loss"], val["auc"], seconds)
        if on_epoch:
            on_epoch(epoch, record)
    hardware = (torch.cuda.get_device_name(0) if device.type == "cuda"
                else f"CPU {platform.processor() or platform.machine()}, {threads} torch threads")
    return {"history": history, "seconds": seconds, "hardware": hardware, "device": device.type,
            "n_train_pairs": int(len(tr)), "n_val_pairs": int(len(va)), "n_objects": int(len(data["templates"])),
            "n_val_objects": int(len(val_obj)), "train_positive_fraction": pos / max(len(tr), 1),
            "pos_weight": pos_weight, "best_val_auc": best_auc}


def _load_split(pairs_path, recipe: ClassifierRecipe) -> tuple:
    """(pairs with labels ``y``, training pair indices, validation pair indices, validation object ids).

    Whole objects are held out for validation, never pairs of a training object.
    """
    data = load_pairs(pairs_path)
    data["y"] = ((data["epe"] < EPE_PX) & (data["covisible"] >= MIN_COVISIBLE)).astype(np.float32)
    train_obj, val_obj = split_objects(len(data["templates"]), recipe.val_fraction, recipe.seed)
    tr = np.flatnonzero(np.isin(data["pair_object"], train_obj))
    va = np.flatnonzero(np.isin(data["pair_object"], val_obj))
    return data, tr, va, val_obj


def _resume(ckpt: Path, training: tuple, recipe: ClassifierRecipe, rng, device) -> tuple:
    """Restore (model, optimiser, scheduler) and ``rng`` from ``ckpt``; returns (history, next epoch, best AUC,
    seconds). A checkpoint of another recipe is refused: resuming it would mix two trainings."""
    model, opt, sched = training
    state = torch.load(ckpt, map_location=device, weights_only=False)
    if state["recipe"] != recipe.to_json():
        raise ValueError(f"resume: {ckpt} was written by another recipe; use a fresh --out or the same options")
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    rng.bit_generator.state = state["rng"]
    log.info("resumed from %s at epoch %d", ckpt, state["epoch"] + 1)
    return state["history"], state["epoch"] + 1, state["best_auc"], state["seconds"]


def _train_epoch(training: tuple, data: dict, order: np.ndarray, batch_size: int, device, rng, pos_weight) -> list:
    """One pass over the training pairs in ``order``; returns the batch losses."""
    model, opt, sched = training
    model.train()
    losses = []
    for i in range(0, len(order), batch_size):
        q, t, y = _batch(data, order[i:i + batch_size], device, rng)
        loss = F.binary_cross_entropy_with_logits(model(q, t), y, pos_weight=pos_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    return losses
