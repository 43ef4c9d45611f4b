"""The selection head against the order it re-ranks, per object of a BOP set, on the estimator's own path.

For every target the estimator runs as ``refpose bop diagnose`` runs it (GT box, GT visible mask unless
``--no-masks``, the same crops and resolution levels) up to its selection, which is captured and the estimate
stopped there. Of the (in-plane angle, template) table it reports, per object, hit@k of the training-free
encoder order (the head's pool: its top ``head_top_k``) and of the head's re-ranked order, counted as
``bop diagnose`` counts them (within 15 degrees, up to the declared symmetries; the head order's hit@k equals
diagnose's column), plus what the head's first pick is: a hit, a flip (more than 150 degrees off) or neither.
``--axis OBJ:AXIS`` (AXIS x, y or z) also counts object OBJ up to a rotation about that axis of its own and a
half turn across it (a ring, a disc: only the axis is seen), to tell a wrong view from a wrong spin about the axis.

Usage::

    python benchmarks/head_window.py DATASET --cache /tmp/c [--no-masks] [--objs 5,6] [--axis 5:z,2:y] \\
        --variant base: --variant t192:n_templates=192 [--out F.json]
"""

from __future__ import annotations

import contextlib
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset, targets_from_gt
from refpose_cv.bop.symmetry import get_symmetry_transformations
from refpose_cv.diagnose import _instances, ray_rotation, symmetric_rotation_errors_deg
from refpose_cv.estimator import PoseEstimator
from refpose_cv.geometry import rotation_about_z
from refpose_cv.selection import encoder_head, inplane_angles
from selection_bop import dataset_parser, parse_variant

HIT_DEG, FLIP_DEG = 15.0, 150.0


class _Stop(Exception):
    """Raised after the selection: the rest of the estimate is not needed."""


@contextlib.contextmanager
def captured_selection(cap: dict):
    """Within the block, every estimate stops after its selection and leaves in ``cap``: ``base`` (A, N) float32
    training-free scores, ``final`` (A, N) the head's re-ranked table, ``bank_R`` (N, 3, 3) template rotations,
    ``crop_K`` (3, 3) px, ``angles`` (A,) rad, ``crop_size`` px."""
    score0, select0 = encoder_head.EncoderHeadSelector.score, PoseEstimator._select

    def score(self, query, features, angles):
        qf = self.encoder.query_features(query, np.asarray(angles, np.float64))
        cap["base"] = self.encoder.score_query_features(qf, features)
        cap["final"] = score0(self, query, features, angles)
        return cap["final"]

    def select(self, q_crop, bank, params, trace, mesh=None):
        select0(self, q_crop, bank, params, {}, mesh)
        cap.update(bank_R=bank.cam_from_obj[:, :3, :3].copy(), crop_K=q_crop.K.copy(),
                   angles=inplane_angles(params.n_inplane), crop_size=self.config.crop_size)
        raise _Stop

    encoder_head.EncoderHeadSelector.score, PoseEstimator._select = score, select
    try:
        yield cap
    finally:
        encoder_head.EncoderHeadSelector.score, PoseEstimator._select = score0, select0


def axis_symmetry(axis: str, step_deg: float = 1.0) -> np.ndarray:
    """(S, 3, 3) rotations about the object's ``axis`` ("x", "y" or "z") every ``step_deg``, each also with a
    half turn about the next axis (x for z)."""
    k = "xyz".index(axis)
    to_axis = np.roll(np.eye(3), k + 1, axis=0)  # maps z onto the chosen axis (a cyclic permutation, det +1)
    half = np.diag(np.where(np.arange(3) == (k + 1) % 3, 1.0, -1.0))
    turns = [to_axis @ rotation_about_z(np.radians(a)) @ to_axis.T for a in np.arange(0.0, 360.0, step_deg)]
    return np.stack(turns + [t @ half for t in turns])


def first_below(err: np.ndarray) -> int:
    """Index of the first error (n,) degrees below HIT_DEG, or -1."""
    hit = np.nonzero(err < HIT_DEG)[0]
    return int(hit[0]) if len(hit) else -1


def target_record(cap: dict, R_gt: np.ndarray, syms: dict, top_k: int) -> dict:
    """One target's orders from a capture: first-hit ranks of the encoder and head orders (``syms``: name ->
    (S, 3, 3) symmetry rotations, each counted), and the head's first pick's error (degrees, declared ones)."""
    A, N = cap["base"].shape
    Rz = np.stack([rotation_about_z(a) for a in cap["angles"]])
    ray = ray_rotation(cap["crop_K"], cap["crop_size"])
    R = np.einsum("ij,anjk->anik", ray, np.einsum("aij,njk->anik", Rz, cap["bank_R"])).reshape(-1, 3, 3)
    enc = np.argsort(-cap["base"].ravel(), kind="stable")
    head = np.argsort(-cap["final"].ravel(), kind="stable")
    out = {"pick_err": float(symmetric_rotation_errors_deg(R[head[0]], R_gt, syms["declared"])[0])}
    for name, sym_R in syms.items():
        err = symmetric_rotation_errors_deg(R, R_gt, sym_R)
        out[f"enc_{name}"], out[f"head_{name}"] = first_below(err[enc]), first_below(err[head])
        out[f"window_hits_{name}"] = int((err[enc[:top_k]] < HIT_DEG).sum())
    return out


def run_variant(dataset_dir, config, cache_dir, use_masks: bool, objs: set, axis: dict) -> list:
    """Records of every target of the set (of ``objs`` when given) under one configuration; ``axis``: object id
    -> the axis it is also counted about."""
    ds = read_bop_dataset(dataset_dir, split="test")
    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    cap, recs, scenes = {}, [], {}
    with PoseEstimator.from_bop_models(Path(dataset_dir) / "models", config=config, cache_dir=cache_dir) as est, \
            captured_selection(cap):
        for t in targets:
            if objs and t.obj_id not in objs:
                continue
            if t.scene_id not in scenes:
                scenes = {t.scene_id: ds.load_scene(t.scene_id)}
            image = scenes[t.scene_id].images[t.im_id]
            rgb = image.load_rgb()
            syms = {"declared": get_symmetry_transformations(ds.models_info[t.obj_id], 0.01)[0]}
            if t.obj_id in axis:
                syms["axis"] = axis_symmetry(axis[t.obj_id])
            for g, bbox, mask in _instances(image, t.obj_id, t.inst_count, use_masks):
                cap.clear()
                with contextlib.suppress(_Stop):
                    est.estimate(rgb, image.K, bbox=bbox, mask=mask, obj_id=t.obj_id, trace={})
                rec = target_record(cap, g.cam_from_obj[:3, :3], syms, config.head_top_k)
                recs.append(dict(scene_id=t.scene_id, im_id=t.im_id, obj_id=t.obj_id, **rec))
    return recs


def summary_rows(name: str, recs: list) -> list:
    """Markdown rows per object (and all) of one variant's records."""
    by = defaultdict(list)
    for r in recs:
        by[r["obj_id"]].append(r)
        by["all"].append(r)
    hit = lambda L, key, k: sum(0 <= r[key] < k for r in L)  # noqa: E731
    rows = []
    for obj in sorted(by, key=lambda o: (o == "all", str(o))):
        L = by[obj]
        cells = [f"{hit(L, 'enc_declared', k)} / {hit(L, 'head_declared', k)}" for k in (1, 4, 16)]
        picks = [sum(r["pick_err"] < HIT_DEG for r in L), sum(r["pick_err"] > FLIP_DEG for r in L)]
        axis = [x for x in L if "head_axis" in x]
        ax = f"{hit(axis, 'enc_axis', 1)} / {hit(axis, 'head_axis', 1)}, {hit(axis, 'head_axis', 4)}" if axis else "-"
        rows.append(f"| {name} | {obj} | {len(L)} | " + " | ".join(cells) +
                    f" | {np.mean([r['window_hits_declared'] for r in L]):.1f} | {picks[0]} / {picks[1]} | {ax} |")
    return rows


def main() -> None:
    p = dataset_parser(__doc__.splitlines()[0])
    p.add_argument("--objs", default="", help="comma-separated object ids (default all)")
    p.add_argument("--axis", default="", help="comma-separated OBJ:AXIS (x, y, z), also counted up to that axis")
    p.add_argument("--variant", action="append", required=True, help="NAME:field=value,... (as selection_bop.py)")
    p.add_argument("--out", default=None, help="JSON file of every target's record")
    a = p.parse_args()
    ids = lambda s: {int(x) for x in s.split(",") if x}  # noqa: E731
    print(f"{Path(a.dataset).name} {'boxes' if a.no_masks else 'masks'}")
    print("| variant | obj | n | hit@1 enc / head | hit@4 enc / head | hit@16 enc / head | window hits | "
          "head pick hit / flip | up to the axis: hit@1 enc / head, head hit@4 |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    results = {}
    for name, config in (parse_variant(v) for v in a.variant):
        axis = {int(o): ax for o, _, ax in (x.partition(":") for x in a.axis.split(",") if x)}
        results[name] = run_variant(a.dataset, config, a.cache, not a.no_masks, ids(a.objs), axis)
        print("\n".join(summary_rows(name, results[name])), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(results))


if __name__ == "__main__":
    main()
