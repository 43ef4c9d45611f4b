"""Where the mask estimated from a box is too narrow or too wide: boundary errors against the GT visible mask.

For every target of a BOP set (the GT ``bbox_visib`` and ``mask_visib``, as ``bop diagnose`` picks them), the
``box_mask="learned_grabcut"`` estimate, without and with ``box_mask_snap``
(:func:`refpose_cv.boxsnap.snap_mask_to_edges`), is compared with the GT visible mask:

- IoU (mean / median), the missed and the extra area as shares of the GT area;
- width / height: the estimate's column / row extent over the GT's;
- the GT edge's offset along the estimate's outward normal at its boundary points, px (> 0: the estimate is too
  narrow there), mean by the normal's direction (left, right, top, bottom) and the share within 1 px;
- the share of the IoU loss (1 - IoU) carried by targets under IoU 0.7 (gross errors, not the boundary);
- the oracle: the IoU if every pixel within 1 / 2 / 3 crop pixels (of the 128-pixel box crop) of the estimate's
  boundary were right (what any boundary refinement could reach at most).

Usage::

    python benchmarks/box_mask_boundary.py DATASET [--max-images N]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from box_mask_iou import box_filled, iou, targets_of
from refpose_cv.boxseg import BoxSegmenter, estimate_box_mask
from refpose_cv.boxsnap import SnapParams, _contour_normals


def gt_offsets(est: np.ndarray, gt: np.ndarray) -> tuple:
    """(offsets (N,) px of the GT edge along the estimate's outward normals, normals (N, 2)) at the estimate's
    boundary points; |offset| capped at 4 px by leaving out the farther ones (gross errors)."""
    dt_out = cv2.distanceTransform((~gt).astype(np.uint8), cv2.DIST_L2, 5)
    dt_in = cv2.distanceTransform(gt.astype(np.uint8), cv2.DIST_L2, 5)
    signed = np.where(gt, dt_in - 0.5, -(dt_out - 0.5)).astype(np.float32)  # > 0 inside the GT
    offs, nors = [], []
    for p, n in zip(*_contour_normals(est, 1.0)):
        b = (p + 0.5 * n).astype(np.float32)
        offs.append(cv2.remap(signed, b[:, :1], b[:, 1:], cv2.INTER_LINEAR)[:, 0])
        nors.append(n)
    if not offs:
        return np.zeros(0), np.zeros((0, 2))
    o, n = np.concatenate(offs), np.concatenate(nors)
    keep = np.abs(o) <= 4.0
    return o[keep], n[keep]


def oracle_iou(est: np.ndarray, gt: np.ndarray, bbox, crop_px: float) -> float:
    """IoU when every pixel within ``crop_px`` box-crop pixels of the estimate's boundary is set right."""
    rad = max(crop_px * 1.4 * max(bbox[2], bbox[3]) / 128.0, crop_px)
    k = int(np.ceil(rad))
    el = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1,) * 2)
    m = est.astype(np.uint8)
    ring = (cv2.dilate(m, el) > 0) & ~(cv2.erode(m, el) > 0)
    return iou(np.where(ring, gt, est), gt)


def target_stats(est: np.ndarray, gt: np.ndarray, bbox) -> dict:
    """The numbers of one target (see the module docstring)."""
    o, n = gt_offsets(est, gt)
    area = max(int(gt.sum()), 1)
    return dict(iou=iou(est, gt), miss=(gt & ~est).sum() / area, extra=(est & ~gt).sum() / area,
                width=est.any(0).sum() / max(gt.any(0).sum(), 1), height=est.any(1).sum() / max(gt.any(1).sum(), 1),
                offsets=o, normals=n, oracle=[oracle_iou(est, gt, bbox, c) for c in (1, 2, 3)])


def summarise(rows: list) -> str:
    """One line of the set's numbers over ``rows`` of :func:`target_stats`."""
    ious = np.array([r["iou"] for r in rows])
    o = np.concatenate([r["offsets"] for r in rows])
    n = np.concatenate([r["normals"] for r in rows])
    sides = {"L": n[:, 0] < -0.8, "R": n[:, 0] > 0.8, "T": n[:, 1] < -0.8, "B": n[:, 1] > 0.8}
    low = ious < 0.7
    loss = (1 - ious[low]).sum() / max((1 - ious).sum(), 1e-9)
    mean = lambda k: np.mean([r[k] for r in rows])  # noqa: E731
    side = " ".join(f"{k} {o[s].mean():+.2f}" for k, s in sides.items())
    oracle = " / ".join(f"{v:.3f}" for v in np.mean([r["oracle"] for r in rows], axis=0))
    return (f"IoU {ious.mean():.4f} / {np.median(ious):.4f}, miss {mean('miss'):.3f} extra {mean('extra'):.3f}, "
            f"width {mean('width'):.3f} height {mean('height'):.3f}, GT edge offset px {side}, within 1 px "
            f"{np.mean(np.abs(o) <= 1):.2f}; IoU<0.7: {low.mean():.2f} of targets, {loss:.2f} of the loss; "
            f"oracle 1/2/3 crop px {oracle}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--max-images", type=int, default=None)
    args = ap.parse_args(argv)
    items = targets_of(args.dataset, args.max_images)
    rows: dict = {"learned_grabcut": [], "+ box_mask_snap": []}
    with BoxSegmenter() as seg:
        for rgb, bbox, gt in items:
            for name, snap in (("learned_grabcut", None), ("+ box_mask_snap", SnapParams())):
                est = estimate_box_mask("learned_grabcut", rgb, bbox, seg, snap=snap)
                rows[name].append(target_stats(est if est is not None else box_filled(rgb.shape[:2], bbox), gt, bbox))
    print(f"{args.dataset}: {len(items)} targets")
    for name, r in rows.items():
        print(f"  {name:16s} {summarise(r)}")


if __name__ == "__main__":
    main()
