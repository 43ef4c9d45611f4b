"""Training and ONNX export of the learned refiner's two networks (torch; the ``train`` extra).

``train_refiner_net`` trains the geometry network (L1 on G_q^pos inside the object + mask BCE) or the
relative-pose network (sequence loss of grid-matching + grid-distance losses) on
``refine_pairs.npz`` (:mod:`refpose_cv.training.refine_data`). Whole objects are held out for validation.
``OUT/checkpoint.pt`` is written every ``checkpoint_every`` steps and at the end, and the validation
metrics are appended to ``OUT/val_log.jsonl`` (with the copy-the-reference and zero-flow baselines); ``resume=True``
continues from it. ``RefinerRecipe.warp`` trains the flow-warp geometry network (flow L1 to
:func:`~refpose_cv.training.geometry_model.flow_targets` added to the loss, flips and transposes as augmentation). A wall-clock limit stops the run early (the summary says how many steps ran).

The relative-pose network is trained with M = 1 (one step from the perturbed reference; its input is
the true G_q^pos with noise and occlusion-like holes): iterating with a re-render inside training is
beyond this CPU budget. The sequence loss is implemented for any M and used with M = 1.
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

from ..photometric import local_normalize, to_gray
from ..refine_views import bbox_grid
from .geometry_model import GeometryNet, flow_targets, geometry_loss, posenc_torch
from .relpose_model import RelPoseNet, apply_delta_torch, grid_losses, sequence_loss
from .onnx_metadata import write_metadata

__all__ = ["RefinerRecipe", "train_refiner_net", "export_refiner_onnx", "load_refine_pairs", "load_refine_pairs_union"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefinerRecipe:
    """Everything that determines one trained refiner network."""

    net: str = "geometry"
    """"geometry" or "relpose"."""
    ablation: str = "none"
    """Geometry network ablation: none | no_pe | bilinear | no_cg."""
    steps: int = 1500
    """Optimiser steps."""
    batch_size: int = 24
    """Pairs per step."""
    lr: float | None = None
    """AdamW learning rate (cosine decay to 5 %); None: 2e-3 for the geometry network, 5e-4 for relpose."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    gamma: float = 0.8
    """[gamma] sequence-loss decay (relpose)."""
    iterations: int = 1
    """[M] unrolled iterations in training (relpose; 1 here, see the module docstring)."""
    seed: int = 0
    """Seeds the batches and the initial weights."""
    checkpoint_every: int = 100
    """Steps between checkpoints."""
    warp: bool = False
    """Geometry network: predict a flow that warps G_r^pos, supervised by :func:`flow_targets` (see
    :mod:`refpose_cv.training.geometry_model`). Off for the 220-step networks of the first session."""
    flow_weight: float = 0.1
    """Weight of the flow L1 (pixels) in the geometry loss when ``warp``."""

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


def load_refine_pairs(path) -> dict:
    """The arrays of ``refine_pairs.npz`` plus the image channels of both crops (float16)."""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    for side in ("q", "r"):
        rgb = d[f"{side}_rgb"]
        g = np.stack([local_normalize(to_gray(x)) for x in rgb])[..., None]
        d[f"{side}_img"] = (np.concatenate([g, rgb], -1).astype(np.float32) / 255.0 - 0.5).transpose(0, 3, 1, 2).astype(np.float16)
    return d


def _mesh_key(source: str) -> str:
    """An object's source without the install prefix (the same pybullet mesh under two venvs is one object)."""
    s = str(source)
    return s.split("pybullet_data/", 1)[1] if "pybullet_data/" in s else s


def _val_objects(objs: np.ndarray) -> np.ndarray:
    """Pair indices of the validation objects (object index = 9 mod 10, or the last object of a small set)."""
    return np.flatnonzero(objs % 10 == 9) if objs.max() >= 9 else np.flatnonzero(objs == objs.max())


def load_refine_pairs_union(paths) -> dict:
    """The pairs of several ``refine_pairs.npz`` files; validation stays that of the first file.

    Pairs of later files become training pairs (object indices 10 k, never 9 mod 10), except those of a
    mesh among the first file's validation objects, which are dropped (procedural shapes are drawn per
    seed and never shared). So the validation pairs, and the curves of ``val_log.jsonl``, stay comparable.
    """
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    first = load_refine_pairs(paths[0])
    if len(paths) == 1:
        return first
    src0 = first["object_source"]
    held = {_mesh_key(src0[i]) for i in np.unique(first["object"][_val_objects(first["object"])])}
    held = {h for h in held if not h.startswith("procedural:")}
    parts, next_id = [first], 10 * (int(first["object"].max()) // 10 + 1)
    for p in paths[1:]:
        d = load_refine_pairs(p)
        keep = np.array([_mesh_key(d["object_source"][o]) not in held for o in d["object"]])
        ids = {o: next_id + 10 * k for k, o in enumerate(np.unique(d["object"]))}
        next_id += 10 * len(ids)
        d["object"] = np.array([ids[o] for o in d["object"]], np.int64)
        parts.append({k: v[keep] for k, v in d.items() if isinstance(v, np.ndarray) and v.ndim and len(v) == len(keep)})
    n = len(first["object"])
    keys = [k for k, v in first.items() if isinstance(v, np.ndarray) and v.ndim and len(v) == n]
    return {k: np.concatenate([q[k] for q in parts]) for k in keys}


def _t(a, dtype=torch.float32):
    return torch.from_numpy(np.ascontiguousarray(a)).to(dtype)


def _code(u, mask, pe: bool):
    """(B, S, S, 3) normalised coordinates, (B, S, S) mask -> (B, C + 1, S, S) network geometry input."""
    u = _t(u).permute(0, 3, 1, 2)
    m = _t(mask).unsqueeze(1)
    c = posenc_torch(u) if pe else u
    return torch.cat([c * m, m], 1)


def _geometry_batch(d, idx, rng, pe: bool, recipe_warp: bool = False):
    q, r = _t(d["q_img"][idx]), _t(d["r_img"][idx])
    ref = _code(d["r_u"][idx], d["r_mask"][idx], pe)
    target = _code(d["q_u"][idx], d["q_mask"][idx], pe)[:, :-1]
    vis = _t(d["q_visible"][idx])
    flow = d["flow"][idx].clone() if "flow" in d else torch.zeros(len(idx), 2, *vis.shape[1:])
    fvalid = d["flow_valid"][idx] if "flow" in d else torch.zeros(vis.shape, dtype=torch.bool)
    out = [q, r, ref, target, vis, flow, fvalid]
    if rng is not None:
        out = _dihedral(out, rng, more=recipe_warp)
    return tuple(out)


def _dihedral(arrays, rng, more: bool):
    """Joint mirror (and, with ``more``, vertical flip and transpose) of every map of a batch: each keeps
    every pixel's correspondence (the object coordinates move with the pixels); the flow's components follow.
    The flow map is ``arrays[5]``."""
    if rng.random() < 0.5:
        arrays = [x.flip(-1) for x in arrays]
        arrays[5][:, 0] = -arrays[5][:, 0]
    if more and rng.random() < 0.5:
        arrays = [x.flip(-2) for x in arrays]
        arrays[5][:, 1] = -arrays[5][:, 1]
    if more and rng.random() < 0.5:
        arrays = [x.transpose(-1, -2) for x in arrays]
        arrays[5] = arrays[5].flip(1)
    return [x.contiguous() for x in arrays]


def _geometry_loss(model, batch, recipe):
    """(total, l1, code, mask_logit, flow) of one geometry batch."""
    q, r, ref, target, vis, flow_gt, fvalid = batch
    code, ml, flow = model.forward_with_flow(q, r, ref)
    total, l1, _ = geometry_loss(code, ml, target, vis)
    if flow is not None:
        v = fvalid.unsqueeze(1).float()
        total = total + recipe.flow_weight * ((flow - flow_gt).abs() * v).sum() / (2 * v.sum()).clamp(min=1.0)
    return total, l1, code, ml, flow


def _band0_u(code):
    """Normalised coordinates (B, 3, S, S) from the lowest PE band (sin, cos of pi/2 u: invertible on [-1, 1])."""
    return torch.atan2(code[:, 0:3], code[:, 3:6]) * (2.0 / np.pi)


def _geometry_val(model, d, b, recipe) -> dict:
    batch = _geometry_batch(d, b, None, recipe.ablation != "no_pe")
    q, r, ref, target, vis, flow_gt, fvalid = batch
    _, l1, code, ml, flow = _geometry_loss(model, batch, recipe)
    pred, v = ml[:, 0] > 0, vis.bool()
    iou = ((pred & v).sum((1, 2)).float() / (pred | v).sum((1, 2)).clamp(min=1).float()).mean()
    _, copy_l1, _ = geometry_loss(ref[:, :-1], ref[:, -1:], target, vis)
    out = {"l1": float(l1), "copy_l1": float(copy_l1), "mask_iou": float(iou)}
    if recipe.ablation != "no_pe":  # median |u - u_gt| on visible pixels that both cover, net vs copy
        both = (v & pred & (ref[:, -1] > 0.5)).unsqueeze(1).expand(-1, 3, -1, -1)
        gt = _band0_u(target)
        out["med_u_err"] = float((_band0_u(code) - gt).abs()[both].median()) if both.any() else float("nan")
        out["copy_med_u_err"] = float((_band0_u(ref[:, :-1]) - gt).abs()[both].median()) if both.any() else float("nan")
    if flow is not None and fvalid.any():
        out["flow_epe_px"] = float((flow - flow_gt).norm(dim=1)[fvalid].mean())
        out["zero_flow_epe_px"] = float(flow_gt.norm(dim=1)[fvalid].mean())
    return out


def _holes(mask: np.ndarray, rng) -> np.ndarray:
    """Random rectangles removed from masks (B, S, S): the geometry network's misses and occlusions."""
    out = mask.copy()
    S = mask.shape[1]
    for b in range(len(out)):
        for _ in range(rng.integers(0, 3)):
            h, w = rng.integers(S // 8, S // 2, size=2)
            y, x = rng.integers(0, S - h), rng.integers(0, S - w)
            out[b, y:y + h, x:x + w] = False
    return out


def _relpose_batch(d, idx, rng):
    vis = d["q_visible"][idx] if rng is None else _holes(d["q_visible"][idx], rng)
    qc = _code(d["q_u"][idx], vis, True)
    if rng is not None:
        qc[:, :-1] += 0.15 * torch.randn_like(qc[:, :-1]) * qc[:, -1:]
    rc = _code(d["r_u"][idx], d["r_mask"][idx], True)
    grid = np.stack([bbox_grid(lo, hi) for lo, hi in zip(d["bbox_min"][idx], d["bbox_max"][idx])])
    ref, gt = _t(d["ref_pose"][idx]), _t(d["gt_pose"][idx])
    return qc, rc, ref, gt, _t(grid), _t(d["diameter"][idx]), _t(d["K"][idx])


def _relpose_loss(model, batch, recipe, size):
    qc, rc, ref, gt, grid, diam, K = batch
    R, t = ref[:, :3, :3], ref[:, :3, 3]
    losses = []
    for _ in range(recipe.iterations):
        R, t = apply_delta_torch(R, t, model(qc, rc), K, size)
        match, dist = grid_losses(R, t, gt[:, :3, :3], gt[:, :3, 3], grid, diam, K, size)
        losses.append((match + dist).mean())
    return sequence_loss(losses, recipe.gamma), R, t


def _rot_err_deg(Ra, Rb):
    tr = torch.einsum("bij,bij->b", Ra, Rb)
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1)))


def _validate(model, d, idx, recipe, bs=48) -> dict:
    model.eval()
    size = d["q_rgb"].shape[1]
    acc = {}
    with torch.no_grad():
        for i in range(0, len(idx), bs):
            b = idx[i:i + bs]
            if recipe.net == "geometry":
                vals = _geometry_val(model, d, b, recipe)
            else:
                batch = _relpose_batch(d, b, None)
                loss, R, t = _relpose_loss(model, batch, recipe, size)
                _, _, ref, gt, _, diam, _ = batch
                vals = {"loss": float(loss), "rot_before_deg": float(_rot_err_deg(ref[:, :3, :3], gt[:, :3, :3]).mean()),
                        "rot_after_deg": float(_rot_err_deg(R, gt[:, :3, :3]).mean()),
                        "trans_before_rel": float(((ref[:, :3, 3] - gt[:, :3, 3]).norm(dim=1) / diam).mean()),
                        "trans_after_rel": float(((t - gt[:, :3, 3]).norm(dim=1) / diam).mean())}
            for k, v in vals.items():
                acc[k] = acc.get(k, 0.0) + v * len(b)
    model.train()
    return {k: v / max(len(idx), 1) for k, v in acc.items()}


def _log_validation(path, step, seconds, model, d, val, recipe):
    """Append the validation metrics at ``step`` to ``path`` (one JSON line)."""
    vals = _validate(model, d, val, recipe)
    log.info("step %d: val %s", step, vals)
    with open(path, "a") as f:
        f.write(json.dumps({"step": step, "seconds": round(seconds, 1), **vals}) + "\n")


def _without_steps(recipe_json: str) -> dict:
    d = asdict(RefinerRecipe(**json.loads(recipe_json)))  # fields added later take their defaults
    d.pop("steps", None)
    return d


def _make_model(recipe, size):
    torch.manual_seed(recipe.seed)
    return GeometryNet(recipe.ablation, warp=recipe.warp) if recipe.net == "geometry" else RelPoseNet(size=size)


def _step_loss(model, d, b, rng, recipe, size):
    if recipe.net == "geometry":
        return _geometry_loss(model, _geometry_batch(d, b, rng, recipe.ablation != "no_pe", recipe.warp), recipe)[0]
    return _relpose_loss(model, _relpose_batch(d, b, rng), recipe, size)[0]


def train_refiner_net(pairs_path, out_dir, recipe: RefinerRecipe, *, resume: bool = False, threads: int = 2,
                      max_seconds: float | None = None, on_log=None) -> dict:
    """Train one network; returns the summary (steps run, seconds, hardware, validation metrics, history).

    ``pairs_path`` is one ``refine_pairs.npz`` or a list of them (:func:`load_refine_pairs_union`: the
    validation pairs are the first file's).
    """
    torch.set_num_threads(threads)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d = load_refine_pairs_union(pairs_path)
    if recipe.net == "geometry" and recipe.warp:
        d["flow"], d["flow_valid"] = flow_targets(d["q_u"], d["q_visible"], d["r_u"], d["r_mask"])
    size = d["q_rgb"].shape[1]
    objs = d["object"]
    val = _val_objects(objs)
    train = np.setdiff1d(np.arange(len(objs)), val) if len(np.unique(objs)) > 1 else np.arange(len(objs))
    model = _make_model(recipe, size)
    lr = recipe.lr if recipe.lr is not None else (2e-3 if recipe.net == "geometry" else 5e-4)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=recipe.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(s / max(recipe.steps, 1), 1.0))))
    step, history, rng, seconds = 0, [], np.random.default_rng(recipe.seed), 0.0
    ckpt = out_dir / "checkpoint.pt"
    if resume and ckpt.is_file():
        st = torch.load(ckpt, map_location="cpu", weights_only=False)
        if _without_steps(st["recipe"]) != _without_steps(recipe.to_json()):
            raise ValueError(f"resume: {ckpt} was made by another recipe (only --steps may change)")
        model.load_state_dict(st["model"]), opt.load_state_dict(st["opt"]), sched.load_state_dict(st["sched"])
        step, history, seconds = st["step"], st["history"], st["seconds"]
        rng.bit_generator.state = st["rng"]
    t0, model_ = time.perf_counter() - seconds, model.train()
    t_run = time.perf_counter()  # max_seconds bounds this invocation (a resumed run gets its own budget)
    while step < recipe.steps:
        b = rng.choice(train, size=min(recipe.batch_size, len(train)), replace=False)
        loss = _step_loss(model, d, b, rng, recipe, size)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step(), sched.step()
        step += 1
        history.append(float(loss.detach()))
        out_of_time = max_seconds is not None and time.perf_counter() - t_run > max_seconds
        if step % recipe.checkpoint_every == 0 or step == recipe.steps or out_of_time:
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "step": step,
                        "history": history, "seconds": time.perf_counter() - t0, "rng": rng.bit_generator.state,
                        "recipe": recipe.to_json()}, ckpt)
            if on_log:
                on_log(step, float(np.mean(history[-recipe.checkpoint_every:])))
            _log_validation(out_dir / "val_log.jsonl", step, time.perf_counter() - t0, model, d, val, recipe)
        if out_of_time:
            break
    del model_
    summary = {"steps": step, "planned_steps": recipe.steps, "seconds": time.perf_counter() - t0,
               "hardware": f"{platform.processor() or platform.machine()}, {threads} torch threads, {platform.node()}",
               "history_len": len(history), "n_train_pairs": int(len(train)), "n_val_pairs": int(len(val)), "val": _validate(model, d, val, recipe),
               "train_loss_last100": float(np.mean(history[-100:])) if history else float("nan"),
               "recipe": json.loads(recipe.to_json())}
    return summary


def export_refiner_onnx(checkpoint, onnx_path, *, size: int = 64, metadata: dict | None = None) -> tuple:
    """Write ``onnx_path`` from a checkpoint and compare onnxruntime with torch on a batch of 3; (path, max diff)."""
    from ..onnx_session import cpu_session

    st = torch.load(checkpoint, map_location="cpu", weights_only=False)
    recipe = RefinerRecipe(**json.loads(st["recipe"]))
    model = _make_model(recipe, size)
    model.load_state_dict(st["model"])
    model.eval()
    g = torch.Generator().manual_seed(0)
    if recipe.net == "geometry":
        c = model.code_channels + 1
        args = (torch.rand(3, 4, size, size, generator=g) - 0.5, torch.rand(3, 4, size, size, generator=g) - 0.5,
                torch.rand(3, c, size, size, generator=g) * 2 - 1)
        names, outs = ["query", "reference", "ref_geometry"], ["code", "mask_logit"]
    else:
        args = (torch.rand(3, 31, size, size, generator=g) * 2 - 1, torch.rand(3, 31, size, size, generator=g) * 2 - 1)
        names, outs = ["query_code", "ref_code"], ["delta"]
    onnx_path = Path(onnx_path)
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(model, args, str(onnx_path), dynamo=False, opset_version=17, input_names=names,
                      output_names=outs, dynamic_axes={n: {0: "B"} for n in names + outs})
    write_metadata(onnx_path, {"net": recipe.net, "ablation": recipe.ablation, "size": str(size),
                               "recipe": recipe.to_json(), "producer": "refpose_cv.training"}, metadata)
    sess = cpu_session(onnx_path, threads=1)
    got = sess.run(None, {n: a.numpy() for n, a in zip(names, args)})
    with torch.no_grad():
        ref = model(*args)
    ref = ref if isinstance(ref, tuple) else (ref,)
    err = max(float(np.abs(a - b.numpy()).max()) for a, b in zip(got, ref))
    return onnx_path, err
