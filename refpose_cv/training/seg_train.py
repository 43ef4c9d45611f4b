"""The box segmenter's decoder: network, training (BCE + Dice on whole held-back objects) and ONNX export.

The frozen encoder's maps of the crop (:mod:`refpose_cv.training.seg_data`: ``feat16`` 96 x S/16, ``feat8``
32 x S/8) are fused coarse to fine, with a shallow stem of the crop's own pixels (for edges the encoder's
stride-8 maps cannot place) and the box's prior channel at every scale; the output is a logit per pixel at
S/2, bilinearly upsampled to S (:class:`SegDecoder`). Only this decoder trains; the encoder stays frozen (its
features are precomputed). Loss: binary cross-entropy against the visible share of each pixel plus soft
Dice. Validation: mean IoU of the thresholded probability on whole held-back training objects, next to the
IoU of the box filled (the trivial mask).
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
from .onnx_metadata import write_metadata
from .train import split_objects

__all__ = ["SegDecoder", "SegRecipe", "train_segmenter", "export_segmenter_onnx", "mask_iou"]

log = logging.getLogger(__name__)


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class SegDecoder(nn.Module):
    """(image (B, 3, S, S) BGR 0..255, prior (B, 1, S, S), feat8 (B, 32, S/8, S/8), feat16 (B, 96, S/16, S/16))
    float32 -> logit (B, 1, S, S)."""

    def __init__(self, width: int = 48):
        super().__init__()
        self.stem2 = _block(4, 8, 2)           # S/2
        self.stem4 = _block(8, 24, 2)          # S/4
        self.f16 = nn.Sequential(nn.Conv2d(96 + 1, width, 1), nn.ReLU(inplace=True), _block(width, width))
        self.f8 = _block(width + 32 + 1, width)
        self.d4 = _block(width + 24 + 1, 24)
        self.d2 = _block(24 + 8 + 1, 12)
        self.out = nn.Conv2d(12, 1, 1)

    @staticmethod
    def _up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)

    def forward(self, image, prior, feat8, feat16):
        p2, p4, p8, p16 = (F.avg_pool2d(prior, k) for k in (2, 4, 8, 16))
        s2 = self.stem2(torch.cat([image / 127.5 - 1.0, prior], 1))
        s4 = self.stem4(s2)
        x = self.f16(torch.cat([feat16, p16], 1))
        x = self.f8(torch.cat([self._up(x, feat8), feat8, p8], 1))
        x = self.d4(torch.cat([self._up(x, s4), s4, p4], 1))
        x = self.d2(torch.cat([self._up(x, s2), s2, p2], 1))
        return self._up(self.out(x), image)


@dataclass(frozen=True)
class SegRecipe:
    """Training settings of :func:`train_segmenter`."""

    width: int = 48
    batch: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    max_seconds: float = 900.0
    max_steps: int = 6000
    val_fraction: float = 0.1
    val_every: int = 200
    dice_weight: float = 0.5
    seed: int = 0


def mask_iou(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """IoU (B,) float of (B, S, S) bool masks ``pred`` and ``truth`` (1 where both are empty)."""
    inter = (pred & truth).sum((1, 2))
    union = (pred | truth).sum((1, 2))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


def _tensors(data: dict, idx: np.ndarray) -> tuple:
    """(image, prior, feat8, feat16, target) float32 tensors of queries ``idx``."""
    return (torch.from_numpy(data["crop"][idx].transpose(0, 3, 1, 2).astype(np.float32)),
            torch.from_numpy(data["prior"][idx][:, None].astype(np.float32)),
            torch.from_numpy(data["feat8"][idx].astype(np.float32)),
            torch.from_numpy(data["feat16"][idx].astype(np.float32)),
            torch.from_numpy(data["target"][idx][:, None].astype(np.float32) / 255.0))


def _loss(logit: torch.Tensor, target: torch.Tensor, dice_weight: float) -> torch.Tensor:
    bce = F.binary_cross_entropy_with_logits(logit, target)
    p = torch.sigmoid(logit)
    dice = 1.0 - (2 * (p * target).sum((1, 2, 3)) + 1.0) / (p.sum((1, 2, 3)) + target.sum((1, 2, 3)) + 1.0)
    return bce + dice_weight * dice.mean()


def _validate(model, data: dict, idx: np.ndarray, chunk: int = 64) -> dict:
    """Mean IoU of the learned mask (p >= 0.5) and of the filled box against the visible mask (> half)."""
    model.eval()
    ious, box = [], []
    with torch.no_grad():
        for i in range(0, len(idx), chunk):
            b = idx[i:i + chunk]
            image, prior, f8, f16, target = _tensors(data, b)
            pred = (torch.sigmoid(model(image, prior, f8, f16)) >= 0.5).numpy()[:, 0]
            truth = target.numpy()[:, 0] >= 0.5
            ious.append(mask_iou(pred, truth))
            box.append(mask_iou(prior.numpy()[:, 0] > 0, truth))
    model.train()
    return {"iou": float(np.concatenate(ious).mean()), "box_iou": float(np.concatenate(box).mean())}


_KEYS = ("crop", "prior", "target", "feat8", "feat16", "query_object")


def _load(paths) -> dict:
    """One data file, or several rendered from the same object list concatenated (object ``i`` of each file is
    object ``i``: their configurations' ``seed`` and ``n_objects`` must agree)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    parts, lists = [], set()
    for path in paths:
        with np.load(Path(path)) as z:
            parts.append({k: z[k] for k in _KEYS})
            parts[-1]["data_seconds"] = float(z["seconds"])
            cfg = json.loads(str(z["config"])) if "config" in z.files else {}
        lists.add((cfg.get("seed"), cfg.get("n_objects")))
    if len(lists) > 1:
        raise InputError(f"data_path: {[str(p) for p in paths]} were rendered from other object lists "
                         f"(seed, n_objects) {sorted(lists, key=str)}; pass files of one object list")
    data = {k: np.concatenate([p[k] for p in parts]) for k in _KEYS}
    data["data_seconds"] = sum(p["data_seconds"] for p in parts)
    return data


def train_segmenter(data_path, out_dir, recipe: SegRecipe = SegRecipe(), *, threads: int = 1, on_val=None) -> dict:
    """Train the decoder on ``data_path`` (:func:`~refpose_cv.training.seg_data.generate_seg_data`; or a list of
    such files of the same object list, concatenated) until
    ``recipe.max_seconds`` or ``max_steps``; the best validation IoU's weights go to ``OUT/best.pt``.

    Returns the summary dict (steps, seconds, hardware, queries, validation history, best numbers).
    """
    torch.set_num_threads(int(threads))
    torch.manual_seed(recipe.seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = _load(data_path)
    n_obj = int(data["query_object"].max()) + 1
    if n_obj < 2:
        raise InputError(f"data_path: expected queries of at least 2 objects, got {n_obj}")
    tr_obj, va_obj = split_objects(n_obj, recipe.val_fraction, recipe.seed)
    train_idx = np.flatnonzero(np.isin(data["query_object"], tr_obj))
    val_idx = np.flatnonzero(np.isin(data["query_object"], va_obj))
    model = SegDecoder(recipe.width)
    opt = torch.optim.AdamW(model.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=recipe.lr, total_steps=recipe.max_steps, pct_start=0.05)
    rng = np.random.default_rng(recipe.seed)
    history, best, step, t0 = [], -1.0, 0, time.perf_counter()
    while step < recipe.max_steps and time.perf_counter() - t0 < recipe.max_seconds:
        *x, target = _tensors(data, np.sort(rng.choice(train_idx, recipe.batch, replace=False)))
        loss = _loss(model(*x), target, recipe.dice_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        if step % recipe.val_every == 0:
            val = _validate(model, data, val_idx)
            history.append({"step": step, "seconds": time.perf_counter() - t0, "loss": float(loss.detach()), **val})
            if val["iou"] > best:
                best = val["iou"]
                torch.save({"model": model.state_dict(), "recipe": asdict(recipe), "step": step}, out_dir / "best.pt")
            if on_val:
                on_val(step, history[-1])
    if not history:  # stopped before the first validation: keep what there is
        history.append({"step": step, "seconds": time.perf_counter() - t0, **_validate(model, data, val_idx)})
        torch.save({"model": model.state_dict(), "recipe": asdict(recipe), "step": step}, out_dir / "best.pt")
    top = max(history, key=lambda h: h["iou"])
    return {"steps": step, "seconds": time.perf_counter() - t0, "threads": threads,
            "hardware": f"{platform.processor() or platform.machine()}, {threads} torch thread(s), CPU",
            "n_train_queries": int(len(train_idx)), "n_val_queries": int(len(val_idx)),
            "n_objects": n_obj, "data_seconds": data["data_seconds"], "best_step": top["step"],
            "best_val": {k: top[k] for k in ("iou", "box_iou")}, "recipe": asdict(recipe), "history": history}


def export_segmenter_onnx(checkpoint, onnx_path, *, size: int = 128, metadata: dict | None = None) -> tuple:
    """Write ``onnx_path`` (inputs ``image``, ``prior``, ``feat8``, ``feat16``; output ``logit``; B dynamic) from a
    checkpoint; returns (path, max |onnx - torch|) on a random batch and raises when it is above 1e-3."""
    from ..onnx_session import cpu_session

    onnx_path = Path(onnx_path)
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    model = SegDecoder(state["recipe"]["width"])
    model.load_state_dict(state["model"])
    model.eval()
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(2, 3, size, size, generator=g) * 255, (torch.rand(2, 1, size, size, generator=g) > 0.5).float(),
         torch.randn(2, 32, size // 8, size // 8, generator=g), torch.randn(2, 96, size // 16, size // 16, generator=g))
    names = ["image", "prior", "feat8", "feat16"]
    torch.onnx.export(model, x, str(onnx_path), dynamo=False, opset_version=17, input_names=names,
                      output_names=["logit"], dynamic_axes={n: {0: "B"} for n in names + ["logit"]})
    write_metadata(onnx_path, {"producer": "refpose_cv.training.seg_train", "crop_size": str(size),
                               "encoder": "models_onnx/appearance_encoder.onnx (feat8, feat16 at the crop size)",
                               "recipe": json.dumps(state["recipe"]), "steps": str(state["step"])}, metadata)
    sess = cpu_session(onnx_path, threads=1)
    with torch.no_grad():
        ref = model(*x).numpy()
    got = sess.run(["logit"], {n: t.numpy() for n, t in zip(names, x)})[0]
    err = float(np.abs(got - ref).max())
    if err > 1e-3:
        raise RuntimeError(f"ONNX export of {checkpoint} differs from torch by {err:g}")
    return onnx_path, err
