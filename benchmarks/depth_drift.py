"""Where refinement puts the depth: start the classical refinement at the ground truth (and moved along the
viewing ray), refine M iterations, and split the error as ``translation_errors.py`` does.

For every target of a BOP set (as ``bop diagnose`` picks its instances: the GT ``bbox_visib`` and ``mask_visib``),
the refinement (:func:`refpose_cv.refine.refine_classical`, the estimator's parameters) runs from the true pose
with the object's centre moved to ``--starts`` times its distance, on one of these query masks (``--modes``):

- ``box``: none (box only; the silhouette is sought among the image's edges);
- ``grabcut``: :func:`refpose_cv.objmask.box_object_mask` (``box_mask="grabcut"``, the default);
- ``learned_grabcut``: the box segmenter seeding GrabCut (``box_mask="learned_grabcut"``);
- ``gt``: the ground-truth visible mask (as a given mask).

The estimated masks get ``box_mask_contour_weight``, the given one ``contour_weight``, box only
``contour_weight_box`` (as the estimator does), unless ``--contour-weight`` overrides them all (0: flow
correspondences alone). ``--background`` overrides the reference's background (``reference_background``).
A refinement whose fixed point is the truth ends near 0 from every start; a signed bias is the depth the
refinement itself prefers. Medians per mode, start and visible fraction are printed.

Usage::

    python benchmarks/depth_drift.py DATASET [--max-images N] [--modes box,grabcut,gt] [--starts 1,1.05,0.95]
        [--contour-weight W] [--background query|mean|black|query_filled] [--set FIELD=VALUE ...] [--json OUT]

``--set`` changes the estimator's configuration (``refpose --set``), e.g. ``--set silhouette_subpixel=mask``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from cli.options import apply_settings
from refpose_cv import PoseEstimator
from refpose_cv.bop.dataset import read_bop_dataset, targets_from_gt
from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import ImageQuery
from refpose_cv.diagnose import _instances
from refpose_cv.objmask import box_object_mask
from refpose_cv.refine import RefineState, refine_classical

from translation_errors import split_error

MODES = ("box", "grabcut", "learned_grabcut", "gt")
VISIB = (("all", 0.0, 2.0), ("visib < 0.8", 0.0, 0.8), ("visib 0.8-0.95", 0.8, 0.95), ("visib >= 0.95", 0.95, 2.0))


def query_mask(mode: str, rgb, bbox, gt_mask, segmenter):
    """The (H, W) bool mask (or None) the refinement sees in ``mode``."""
    if mode == "box":
        return None
    if mode == "gt":
        return gt_mask
    if mode == "grabcut":
        return box_object_mask(rgb, bbox)
    from refpose_cv.boxseg import SegmenterParams, learned_box_mask

    return learned_box_mask(rgb, bbox, segmenter, params=SegmenterParams(grabcut=True))


def refine_params(cfg: EstimatorConfig, mode: str, mask, args):
    """The estimator's refinement parameters for this query, with the command line's overrides."""
    params = cfg.refine_params(with_mask=mask is not None)
    if mode in ("grabcut", "learned_grabcut") and mask is not None:
        params = dataclasses.replace(params, contour_weight=cfg.box_mask_contour_weight)
    if args.contour_weight is not None:
        params = dataclasses.replace(params, contour_weight=args.contour_weight)
    if args.background:
        params = dataclasses.replace(params, background=args.background)
    return params


def drift_rows(args) -> list:
    ds = read_bop_dataset(args.dataset)
    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    cfg, rows, segmenter = apply_settings(EstimatorConfig(), tuple(args.set)), [], None
    if "learned_grabcut" in args.modes:
        from refpose_cv.boxseg import BoxSegmenter

        segmenter = BoxSegmenter()
    with PoseEstimator.from_bop_models(Path(args.dataset) / "models", config=cfg, use_cache=False) as est:
        for scene_id, im_id in sorted(by_image)[:args.max_images]:
            image = ds.load_scene(scene_id).images[im_id]
            rgb = image.load_rgb()
            for t in by_image[(scene_id, im_id)]:
                mesh, diameter = est.mesh(t.obj_id), ds.models_info[t.obj_id].diameter
                for g, bbox, gt_mask in _instances(image, t.obj_id, t.inst_count, True):
                    c_gt = g.R @ mesh.center + g.t
                    for mode in args.modes:
                        mask = query_mask(mode, rgb, bbox, gt_mask, segmenter)
                        params = refine_params(cfg, mode, mask, args)
                        for factor in args.starts:
                            start = g.cam_from_obj.copy()
                            start[:3, 3] += (factor - 1.0) * c_gt
                            state = refine_classical(ImageQuery(rgb, image.K, mask), RefineState(start), mesh,
                                                     est._renderer, est._flow, params,
                                                     iterations=cfg.refine_iterations, rng=np.random.default_rng(0))
                            T = state.cam_from_obj
                            depth, rel, across = split_error(T[:3, :3] @ mesh.center + T[:3, 3], c_gt, diameter)
                            rows.append(dict(scene_id=scene_id, im_id=im_id, obj_id=t.obj_id, visib=g.visib_fract,
                                             mode=mode, start=factor, depth=depth, depth_rel=rel, across=across))
    if segmenter is not None:
        segmenter.close()
    return rows


def markdown(rows: list) -> str:
    lines = ["| mask | start | targets | n | signed depth | abs depth | across | signed depth rel |",
             "|---|---:|---|---:|---:|---:|---:|---:|"]
    for mode in [m for m in MODES if any(r["mode"] == m for r in rows)]:
        for factor in sorted({r["start"] for r in rows}):
            for name, lo, hi in VISIB:
                sel = [r for r in rows if r["mode"] == mode and r["start"] == factor and lo <= r["visib"] < hi]
                if not sel:
                    continue
                d = np.array([r["depth"] for r in sel])
                lines.append(f"| {mode} | {factor:g} | {name} | {len(sel)} | {np.median(d):+.3f} | "
                             f"{np.median(np.abs(d)):.3f} | {np.median([r['across'] for r in sel]):.3f} | "
                             f"{np.median([r['depth_rel'] for r in sel]):+.4f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--modes", type=lambda s: [m for m in s.split(",") if m], default=["box", "grabcut", "gt"])
    ap.add_argument("--starts", type=lambda s: [float(v) for v in s.split(",")], default=[1.0, 1.05, 0.95])
    ap.add_argument("--contour-weight", type=float, default=None)
    ap.add_argument("--background", choices=("query", "mean", "black", "query_filled"), default=None)
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE of EstimatorConfig")
    ap.add_argument("--json", help="write the per-target rows here")
    args = ap.parse_args()
    bad = set(args.modes) - set(MODES)
    if bad:
        raise SystemExit(f"--modes: unknown {sorted(bad)}; expected some of {MODES}")
    rows = drift_rows(args)
    print(markdown(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
