"""Can an appearance measure tell the true pose from its silhouette-keeping flips? (issue 9, flip score)

For every annotated instance of a BOP split (visible masks used when ``--masks``), the ground-truth pose and its
180-degree flips about the object's principal axes (:func:`refpose_cv.flips.flip_transforms`) are rendered on
one crop. A flip counts when its silhouette keeps the truth's (IoU >= ``--min-iou``) and it is not a declared
symmetry of the object. Each pose gets an independent small perturbation (``--noise-deg`` degrees about a
random axis, ``--noise-rel`` of its distance in translation) standing in for a refined pose's error. For each
measure of :data:`refpose_cv.flips.MEASURES` it reports how often the truth scores above every such flip and
the median margin (truth minus best flip), over instances, and the seconds per rating.

Usage::

    python benchmarks/flip_scores.py DATASET [DATASET ...] [--masks/--no-masks] [--out scores.json]
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.bop.symmetry import get_symmetry_transformations
from refpose_cv.crop import bbox_from_mask
from refpose_cv.diagnose import symmetric_rotation_errors_deg
from refpose_cv.flips import MEASURES, FlipParams, flip_transforms, rate_poses, render_on_crop
from refpose_cv.mesh import load_mesh
from refpose_cv.refine import projected_bbox
from refpose_cv.render import Renderer


def perturb(pose: np.ndarray, deg: float, rel: float, rng) -> np.ndarray:
    """``pose`` (4, 4) rotated by ``deg`` about a random axis (object centre fixed), shifted by ``rel`` of its distance."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dR, _ = cv2.Rodrigues(axis * np.radians(deg))
    out = pose.copy()
    out[:3, :3] = dR @ pose[:3, :3]
    out[:3, 3] = pose[:3, 3] + rng.normal(size=3) * rel * np.linalg.norm(pose[:3, 3]) / np.sqrt(3)
    return out


def instance_rows(ds_dir: str, use_masks: bool, args, renderer, rng) -> list:
    ds = read_bop_dataset(ds_dir)
    meshes, flips, syms, rows = {}, {}, {}, []
    for scene in ds.iter_scenes():
        for image in scene.images.values():
            rgb = None
            for g in image.gt:
                if g.obj_id not in meshes:
                    meshes[g.obj_id] = load_mesh(ds.model_path(g.obj_id))
                    flips[g.obj_id] = flip_transforms(meshes[g.obj_id])
                    syms[g.obj_id] = get_symmetry_transformations(ds.models_info[g.obj_id], 0.01)[0]
                mask = None
                if image.mask_visib_dir is not None and image.mask_visib_path(g.gt_id).is_file():
                    mask = image.load_mask_visib(g.gt_id)
                    if mask.sum() < 400:
                        continue
                elif use_masks:
                    continue
                visible = bbox_from_mask(mask) if mask is not None else g.bbox_visib
                if visible is None or visible[2] < 20 or visible[3] < 20:
                    continue
                rgb = image.load_rgb() if rgb is None else rgb
                gt = g.cam_from_obj
                cand = gt[None] @ flips[g.obj_id]
                err = symmetric_rotation_errors_deg(cand[:, :3, :3], gt[:3, :3], syms[g.obj_id])
                exact = np.concatenate([gt[None], cand])
                # Which flips keep the outline: decided on the exact poses, before the perturbation.
                _, iou, _ = rate_poses(rgb, image.K, None, meshes[g.obj_id], renderer, exact,
                                       projected_bbox(meshes[g.obj_id], gt, image.K), FlipParams(measure="mi"))
                poses = [perturb(p, args.noise_deg, args.noise_rel, rng) for p in exact]
                bbox = projected_bbox(meshes[g.obj_id], poses[0], image.K)  # the crop the estimator would rate on
                row = {"ds": ds.name, "obj": g.obj_id, "im": image.im_id, "scores": {}, "seconds": {}}
                for m in MEASURES:
                    t0 = time.perf_counter()
                    s, _, _ = rate_poses(rgb, image.K, mask if use_masks else None, meshes[g.obj_id], renderer,
                                            poses, bbox, FlipParams(measure=m, size=args.size))
                    row["seconds"][m] = time.perf_counter() - t0
                    row["scores"][m] = s.tolist()
                if args.encoder is not None:
                    t0 = time.perf_counter()
                    row["scores"]["encoder"] = encoder_scores(args.encoder, (rgb, image.K, mask if use_masks else None),
                                                              meshes[g.obj_id], renderer, poses, bbox, args.size)
                    row["seconds"]["encoder"] = time.perf_counter() - t0
                row["flip_ok"] = [bool(i >= args.min_iou and e > 15.0) for i, e in zip(iou[1:], err)]
                if any(row["flip_ok"]):
                    rows.append(row)
    return rows


def encoder_scores(encoder, query: tuple, mesh, renderer, poses, bbox, size) -> list:
    """Mean cosine similarity of the frozen encoder's feature cells (query crop vs each render), weighted by how
    much of each cell the render's silhouette (and the query mask) covers."""
    rgb, K, mask = query  # (H, W, 3) uint8, (3, 3), (H, W) bool or None
    r = render_on_crop(rgb, K, mask, mesh, renderer, poses, bbox, size)
    feats = encoder.encode(np.stack([r.query] + [o.rgb for o in r.renders]))
    feats /= np.linalg.norm(feats, axis=1, keepdims=True) + 1e-6
    h = feats.shape[-1]
    out = []
    for i, o in enumerate(r.renders):
        region = o.mask if r.mask is None else o.mask & r.mask
        w = cv2.resize(region.astype(np.float32), (h, h), interpolation=cv2.INTER_AREA)
        cos = (feats[0] * feats[1 + i]).sum(axis=0)
        out.append(float((cos * w).sum() / max(w.sum(), 1e-6)))
    return out


def summarize(rows: list) -> dict:
    out = {}
    for m in list(MEASURES) + (["encoder"] if rows and "encoder" in rows[0]["scores"] else []):
        margins = [r["scores"][m][0] - max(s for s, ok in zip(r["scores"][m][1:], r["flip_ok"]) if ok) for r in rows]
        out[m] = {"n": len(rows), "gt_wins": float(np.mean(np.array(margins) > 0)) if rows else float("nan"),
                  "median_margin": float(np.median(margins)) if rows else float("nan"),
                  "s_per_rating": float(np.mean([r["seconds"][m] for r in rows])) if rows else float("nan")}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("datasets", nargs="+")
    p.add_argument("--masks", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--noise-deg", type=float, default=4.0)
    p.add_argument("--noise-rel", type=float, default=0.01)
    p.add_argument("--min-iou", type=float, default=0.85)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--encoder", choices=["feat8", "feat16"], default=None,
                   help="Also rate with the frozen encoder's feature maps (refpose_cv.encoder).")
    p.add_argument("--out")
    args = p.parse_args()
    if args.encoder is not None:
        from refpose_cv.encoder import AppearanceEncoder

        args.encoder = AppearanceEncoder(output=args.encoder, input_size=args.size)
    rng = np.random.default_rng(args.seed)
    report = {}
    with Renderer() as renderer:
        for d in args.datasets:
            rows = instance_rows(d, args.masks, args, renderer, rng)
            report[d] = {"summary": summarize(rows), "per_object": {
                str(o): summarize([r for r in rows if r["obj"] == o]) for o in sorted({r["obj"] for r in rows})}}
            print(d, "masks" if args.masks else "boxes", json.dumps(report[d]["summary"], indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
