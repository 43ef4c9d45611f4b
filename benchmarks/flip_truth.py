"""Which measure would turn the pipeline's flips back, and which final poses are clean flips? (issue 9, flips)

Reads a ``bop diagnose`` run and, for its *flipped* targets (final 150-180 degrees off) and its *correct* ones
(final < 15 degrees), renders on one crop around the final pose (the crop the recheck rates on):

* flipped target: the final pose and the truth turned ``--noise-deg`` degrees (a refined truth-side candidate,
  what a perfect recheck would have to rate above the final): does each measure rate the truth above the
  final pose?
* correct target: the final pose and its outline-keeping flips (:func:`refpose_cv.flips.flip_candidates`,
  IoU >= 0.85): does each measure keep rating the final pose above every flip (no false flip)?

Measures: :data:`refpose_cv.flips.MEASURES`, the frozen encoder's dense-feature similarity
(:func:`refpose_cv.box_evidence.encoder_similarity`, ``feat8`` and ``feat16`` maps; ``*_black``: the query blacked
out away from its mask), and ``orient``: the polarity-free correlation of gradient orientations (doubled
angle, weighted by magnitude) inside the render's silhouette eroded 5 px (the print's edges, not the outline).
For every target it also records the outline agreement a gate could use without the truth: the IoU of the final
pose's silhouette with the query mask (``mask_iou``) and the diagnosis' final score.

Usage::

    python benchmarks/flip_truth.py DATASET RUN [--masks/--no-masks] [--out rows.json]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import cv2
import numpy as np

from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.box_evidence import encoder_similarity
from refpose_cv.crop import crop_image, make_crop
from refpose_cv.diagnose import symmetric_rotation_errors_deg
from refpose_cv.flips import MEASURES, appearance_measure, compared_region, flip_candidates, render_on_crop
from refpose_cv.photometric import to_gray
from refpose_cv.refine import projected_bbox
from refpose_cv.render import Renderer

from flip_scores import perturb
from flip_sources import _gt_instance, iter_targets


def _orient_field(gray: np.ndarray, sigma: float) -> np.ndarray:
    """(S, S, 2) float32: |g| (cos 2t, sin 2t) of the blurred gray image's gradient (polarity-free)."""
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), sigma)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    m = np.sqrt(gx * gx + gy * gy) + 1e-6
    return np.stack([(gx * gx - gy * gy) / m, 2.0 * gx * gy / m], axis=-1)


def orient(q_gray, r_gray, region, sigmas=(1.0, 2.5)) -> float:
    """Mean over ``sigmas`` of the correlation in [-1, 1] of two orientation fields inside ``region``."""
    inner = cv2.erode(region.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    if inner.sum() < 50:
        return 0.0
    out = []
    for s in sigmas:
        a, b = _orient_field(q_gray, s)[inner], _orient_field(r_gray, s)[inner]
        den = float(np.sqrt((a * a).sum() * (b * b).sum()))
        out.append(float((a * b).sum() / den) if den > 1e-9 else 0.0)
    return float(np.mean(out))


def rate(rgb, K, mask, mesh, renderer, poses, bbox, encoder) -> dict:
    """Every measure's rating (n,) of ``poses`` on one crop, and each silhouette's IoU with the first's."""
    r = render_on_crop(rgb, K, mask, mesh, renderer, poses, bbox, 128)
    regions = [compared_region(o.mask, r.mask) for o in r.renders]
    out = {m: [appearance_measure(r.query, o.rgb, g, m, min_pixels=200) for o, g in zip(r.renders, regions)]
           for m in MEASURES}
    qg = to_gray(r.query)
    out["orient"] = [orient(qg, to_gray(o.rgb), g) for o, g in zip(r.renders, regions)]
    if encoder is not None:  # the frozen encoder (refpose_cv.box_evidence.encoder_similarity), both maps
        for name in ("feat8", "feat16"):
            out[name] = encoder_similarity(encoder, rgb, K, mesh, renderer, poses, bbox, output=name).tolist()
            if mask is not None:
                out[name + "_black"] = encoder_similarity(encoder, rgb, K, mesh, renderer, poses, bbox, mask=mask,
                                                          output=name).tolist()
                out[name + "_in"] = encoder_similarity(encoder, rgb, K, mesh, renderer, poses, bbox, mask=mask,
                                                       output=name, black=False, within_mask=True).tolist()
    first = r.renders[0].mask
    out["iou"] = [float((first & o.mask).sum() / max((first | o.mask).sum(), 1)) for o in r.renders]
    return out


def target_row(rec, image, mesh, sym, renderer, use_masks, encoder, rng) -> dict:
    g = _gt_instance(image, rec)
    final = np.asarray(rec["cam_from_obj"], np.float64)
    rgb = image.load_rgb()
    mask = image.load_mask_visib(g.gt_id) if use_masks else None
    bbox = projected_bbox(mesh, final, image.K)
    fam = flip_candidates(final, mesh)
    err = symmetric_rotation_errors_deg(fam[:, :3, :3], g.R, sym)
    poses = [final, perturb(g.cam_from_obj, 4.0, 0.0, rng)] + list(fam[1:])
    s = rate(rgb, image.K, mask, mesh, renderer, poses, bbox, encoder)
    crop = make_crop(bbox, image.K, size=128, enlarge=1.1)
    vis = crop_image(image.load_mask_visib(g.gt_id), crop, interpolation=cv2.INTER_NEAREST)
    fr = renderer.render(mesh, final, crop.K, (128, 128)).mask
    return {"obj": rec["obj_id"], "im": rec["im_id"], "final_err": rec["final_err"], "flip": bool(rec["flip"]),
            "score": rec.get("score"), "best_hyp_err": rec["best_hyp_err"], "fam_err": err.tolist(),
            "mask_iou": float((fr & vis).sum() / max((fr | vis).sum(), 1)), "s": s}


#: Sums of two measures also tried: (truth wins over flipped targets, finals kept over correct ones).
PAIRS = (("chroma", "orient"), ("chroma", "census"), ("chroma", "feat8"), ("chroma", "feat8_in"),
         ("feat8", "orient"), ("feat8_in", "orient"), ("feat16_in", "orient"), ("feat8_in", "census"))


def summarize(rows) -> dict:
    ms = [m for m in rows[0]["s"] if m != "iou"] if rows else []
    flipped = [r for r in rows if r["flip"]]
    good = [r for r in rows if r["final_err"] < 15]
    out = {"flipped": len(flipped), "correct": len(good), "truth_beats_final": {}, "final_beats_flips": {},
           "both": {}}
    for m in ms:
        tb = [r["s"][m][1] > r["s"][m][0] + 0.05 for r in flipped]
        fb = []
        for r in good:
            fl = [v for v, i in zip(r["s"][m][2:], r["s"]["iou"][2:]) if i >= 0.85]
            fb.append(not fl or r["s"][m][0] + 0.05 >= max(fl))
        out["truth_beats_final"][m] = int(sum(tb))
        out["final_beats_flips"][m] = int(sum(fb))
    for a, b in PAIRS:
        if a not in ms or b not in ms:
            continue
        tb = sum((r["s"][a][1] + r["s"][b][1]) > (r["s"][a][0] + r["s"][b][0]) + 0.05 for r in flipped)
        fb = 0
        for r in good:
            fl = [r["s"][a][k] + r["s"][b][k] for k in range(2, len(r["s"][a])) if r["s"]["iou"][k] >= 0.85]
            fb += int(not fl or r["s"][a][0] + r["s"][b][0] + 0.05 >= max(fl))
        out["both"][f"{a}+{b}"] = [int(tb), int(fb)]
    return out


def gate_table(rows) -> list:
    """mask IoU and final score of flipped-clean (>=165), flipped-loose (150-165), wrong (15-150), correct."""
    groups = defaultdict(list)
    for r in rows:
        e = r["final_err"]
        k = "correct" if e < 15 else "flip>=165" if e >= 165 else "flip150-165" if e >= 150 else "wrong15-150"
        groups[k].append((r["mask_iou"], r["score"] or 0.0))
    return [(k, len(v), np.percentile([a for a, _ in v], [10, 50, 90]).round(3).tolist(),
             np.percentile([b for _, b in v], [10, 50, 90]).round(3).tolist()) for k, v in sorted(groups.items())]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("run")
    p.add_argument("--masks", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--encoder", action="store_true", help="also rate with the frozen encoder's feat8 maps")
    p.add_argument("--correct", type=int, default=60, help="at most this many correct targets (the first)")
    p.add_argument("--rows", help="summarize a saved --out file instead")
    p.add_argument("--out")
    args = p.parse_args()
    if args.rows:
        rows = json.load(open(args.rows))["rows"]
    else:
        rows = _rows(args)
    print(json.dumps(summarize(rows), indent=1))
    for line in gate_table(rows):
        print(line)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"rows": rows}, f)


def _rows(args) -> list:
    encoder = None
    if args.encoder:
        from refpose_cv.encoder import AppearanceEncoder

        encoder = AppearanceEncoder(input_size=128)
    ds = read_bop_dataset(args.dataset)
    recs = [r for r in json.load(open(f"{args.run}/diagnosis.json"))["targets"] if r["cam_from_obj"] is not None]
    good = [r for r in recs if r["final_err"] < 15][: args.correct]
    recs = [r for r in recs if r["flip"] or (15 <= r["final_err"] < 150)] + good
    rng = np.random.default_rng(0)
    with Renderer() as renderer:
        rows = [target_row(rec, image, mesh, sym, renderer, args.masks, encoder, rng)
                for rec, image, mesh, sym in iter_targets(ds, recs)]
    return rows


if __name__ == "__main__":
    main()
