"""Translation errors of pose estimates split into depth (along the viewing ray) and image-plane parts.

For every target of a BOP set, each estimate is matched to its ground-truth instance as the evaluation
matches them (:func:`refpose_cv.bop.evaluate.per_instance_errors`, symmetry-aware MSSD), and the error of the
object's centre (the centre of its model points' bounding box, so that the split does not depend on where
the mesh's origin lies or on the object's symmetries) is split along the unit ray ``u`` from the camera
through the true centre ``c``:

- depth: ``(c_est - c) . u``, signed (positive: the estimate lies too far away), as a fraction of the
  diameter and relative to the true distance ``|c|``;
- across: the norm of the rest (the image-plane part), as a fraction of the diameter.

``mssd_recall`` is the mean over BOP's MSSD thresholds (0.05-0.5 of the diameter) of the share of matched
targets within them (AR_MSSD over the matched targets; unmatched targets are not rows), and
``mssd_recall_depth_fixed`` the same with each estimate moved along the true ray so that its depth error is
zero: what a perfect depth would be worth.

Rows: all targets, split by whether the rotation is right (symmetry-aware error < 15 degrees) and by the
visible fraction of the instance (``visib_fract`` of ``scene_gt_info.json``). Cells are medians (and the
share of targets whose depth part is the larger one).

Estimates are read from a BOP19 results CSV, or from a ``bop diagnose`` ``diagnosis.json`` (its final poses;
``--pose coarse`` the winning hypothesis' P0 where the records hold ``coarse_cam_from_obj``).

Usage::

    python benchmarks/translation_errors.py DATASET RESULTS.csv|diagnosis.json [--pose final|coarse] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset, targets_from_gt
from refpose_cv.bop.evaluate import _load_points, _sym_errors, per_instance_errors
from refpose_cv.bop.results import PoseEstimate, read_bop_results
from refpose_cv.bop.symmetry import get_symmetry_transformations

VISIB_BINS = ((0.0, 0.5), (0.5, 0.8), (0.8, 0.95), (0.95, 1.01))
ROT_OK_DEG = 15.0
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # BOP's MSSD thresholds, x diameter


def read_estimates(path, pose: str = "final") -> list:
    """PoseEstimate rows of a results CSV or of a diagnosis.json (``pose``: "final" or "coarse")."""
    path = Path(path)
    if path.suffix == ".csv":
        if pose != "final":
            raise SystemExit("--pose coarse needs a diagnosis.json (a results CSV holds final poses only)")
        return read_bop_results(path, check_times=False)
    key = "cam_from_obj" if pose == "final" else "coarse_cam_from_obj"
    out = []
    for r in json.loads(path.read_text())["targets"]:
        T = r.get(key)
        if T is None:
            continue
        T = np.asarray(T, dtype=np.float64)
        out.append(PoseEstimate(r["scene_id"], r["im_id"], r["obj_id"], r["score"], T[:3, :3], T[:3, 3]))
    if not out:
        raise SystemExit(f"{path}: no record holds {key!r}")
    return out


def split_error(c_est: np.ndarray, c_gt: np.ndarray, diameter: float) -> tuple:
    """(depth / diameter signed, depth relative to |c_gt| signed, across / diameter) of a centre error (mm)."""
    u = c_gt / np.linalg.norm(c_gt)
    d = c_est - c_gt
    along = float(d @ u)
    return along / diameter, along / float(np.linalg.norm(c_gt)), float(np.linalg.norm(d - along * u)) / diameter


def target_rows(dataset_dir, estimates: list) -> list:
    """One dict per evaluated GT instance that has an estimate: obj_id, visib, re_deg, depth, depth_rel, across."""
    ds = read_bop_dataset(dataset_dir, split="test")
    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    by_key: dict = {}
    for e in estimates:
        by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    models, rows, scenes = {}, [], {}
    for t in targets:
        if t.obj_id not in models:
            pts = _load_points(ds.model_path(t.obj_id, for_eval=True))
            info = ds.models_info[t.obj_id]
            models[t.obj_id] = (pts, get_symmetry_transformations(info, 0.01), info.diameter,
                                0.5 * (pts.min(0) + pts.max(0)))
        pts, syms, diameter, centre = models[t.obj_id]
        if t.scene_id not in scenes:
            scenes = {t.scene_id: ds.load_scene(t.scene_id)}
        image = scenes[t.scene_id].images[t.im_id]
        ests = by_key.get((t.scene_id, t.im_id, t.obj_id), [])
        for ie in per_instance_errors(image.gt, ests, obj_id=t.obj_id, diameter=diameter, pts=pts, syms=syms,
                                      inst_count=t.inst_count):
            if ie.estimate < 0:
                continue
            e, g = ests[ie.estimate], ie.gt
            c_gt = g.R @ centre + g.t
            depth, rel, across = split_error(e.R @ centre + e.t, c_gt, diameter)
            # The same estimate with its depth error removed: moved along the true ray by -depth.
            u = c_gt / np.linalg.norm(c_gt)
            mssd_depth_fixed = _sym_errors(e.R, e.t - depth * diameter * u, g, pts, syms)[0] / diameter
            rows.append(dict(scene_id=t.scene_id, im_id=t.im_id, obj_id=t.obj_id, visib=g.visib_fract,
                             re_deg=ie.re_deg, depth=depth, depth_rel=rel, across=across,
                             total=float(np.hypot(depth, across)), mssd=ie.mssd_rel,
                             mssd_depth_fixed=float(mssd_depth_fixed)))
    return rows


def summary(rows: list) -> dict:
    """Medians over ``rows``: |depth|, signed depth, |depth| relative, across, total (all / diameter but
    the relative one), and the share whose depth part exceeds the across part."""
    if not rows:
        return {"n": 0}
    d = np.array([r["depth"] for r in rows])
    def recall(key):
        return float(np.mean([[r[key] < th for th in MSSD_THRESHOLDS] for r in rows]))

    return {"mssd_recall": recall("mssd"), "mssd_recall_depth_fixed": recall("mssd_depth_fixed"),
            "n": len(rows), "abs_depth": float(np.median(np.abs(d))), "signed_depth": float(np.median(d)),
            "abs_depth_rel": float(np.median(np.abs([r["depth_rel"] for r in rows]))),
            "across": float(np.median([r["across"] for r in rows])),
            "total": float(np.median([r["total"] for r in rows])),
            "depth_larger": float(np.mean(np.abs(d) > np.array([r["across"] for r in rows])))}


def groups(rows: list) -> list:
    """(name, rows) of the table's lines."""
    out = [("all", rows),
           (f"rotation < {ROT_OK_DEG:g} deg", [r for r in rows if r["re_deg"] < ROT_OK_DEG]),
           (f"rotation >= {ROT_OK_DEG:g} deg", [r for r in rows if r["re_deg"] >= ROT_OK_DEG])]
    for lo, hi in VISIB_BINS:
        sel = [r for r in rows if r["visib"] is not None and lo <= r["visib"] < hi]
        out.append((f"visib {lo:.2f}-{min(hi, 1.0):.2f}", sel))
        out.append((f"visib {lo:.2f}-{min(hi, 1.0):.2f}, rot ok", [r for r in sel if r["re_deg"] < ROT_OK_DEG]))
    return out


def markdown(rows: list) -> str:
    cols = ("n", "abs_depth", "signed_depth", "abs_depth_rel", "across", "total", "depth_larger", "mssd_recall",
            "mssd_recall_depth_fixed")
    lines = ["| targets | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for name, sel in groups(rows):
        s = summary(sel)
        cells = [str(s["n"])] + [f"{s[c]:.3f}" if s["n"] else "-" for c in cols[1:]]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("results", help="BOP19 results CSV or bop diagnose's diagnosis.json")
    ap.add_argument("--pose", choices=("final", "coarse"), default="final")
    ap.add_argument("--json", help="write the per-target rows here")
    args = ap.parse_args()
    rows = target_rows(args.dataset, read_estimates(args.results, args.pose))
    print(markdown(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
