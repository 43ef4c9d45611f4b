"""``refpose demo``: the whole pipeline on the sample shipped in the package, with overlays and errors."""

from __future__ import annotations

from pathlib import Path

import click

from .options import estimator_options, fail_on_input_error, make_config, max_images_option, output_dir_option


@click.command("demo")
@output_dir_option(default="refpose_demo", show_default=True,
                   help="Folder for overlays, the results CSV and the scores.")
@max_images_option()
@estimator_options
@fail_on_input_error
def demo(out_dir, max_images, selector, hypotheses, refine_iterations, n_templates, refiner, cache_dir, mesh_units):
    """Estimate the poses in the shipped demo set and compare them with the ground truth.

    Prints, per object, the rotation error (deg), the translation error (mm), the score and the
    time; writes OUT/overlays/*.png (green: estimate, blue: ground truth), OUT/results.csv (BOP19)
    and OUT/scores.json (BOP19 recalls; AR_VSD uses the shipped depth).
    """
    import numpy as np
    from tqdm import tqdm

    from refpose_cv.atomic import write_image_atomic, write_json_atomic
    from refpose_cv.bop.dataset import read_bop_dataset
    from refpose_cv.bop.detections import gt_detections
    from refpose_cv.bop.evaluate import evaluate_bop19
    from refpose_cv.bop.results import PoseEstimate, write_bop_results
    from refpose_cv.estimator import PoseEstimator
    from refpose_cv.geometry import rotation_angle_deg
    from refpose_cv.samples import demo_dataset_dir
    from refpose_cv.viz import overlay

    out = Path(out_dir)
    ds = read_bop_dataset(demo_dataset_dir())
    targets = ds.load_targets()
    config = make_config(selector, hypotheses, refine_iterations, n_templates, refiner)
    images = sorted({(t.scene_id, t.im_id) for t in targets})[:max_images]
    estimates, rows, stage_sum = [], [], {}
    click.echo(f"demo set: {len(images)} images, objects {list(ds.obj_ids)}, from {ds.root}")
    with PoseEstimator.from_bop_models(ds.models_dir, config=config, cache_dir=cache_dir) as est:
        for scene_id, im_id in tqdm(images, desc="images", unit="img"):
            image = ds.load_scene(scene_id).images[im_id]
            rgb = image.load_rgb()
            items, captions, per_image = [], [], []
            for t in [t for t in targets if (t.scene_id, t.im_id) == (scene_id, im_id)]:
                for det in gt_detections(image, t.obj_id, t.inst_count):
                    res = est.estimate(rgb, image.K, bbox=det.bbox, mask=det.mask, obj_id=t.obj_id)
                    gt = min((g for g in image.gt if g.obj_id == t.obj_id),
                             key=lambda g: np.linalg.norm(g.t - (res.t if res.success else g.t)))
                    if not res.success:
                        click.echo(f"image {im_id} obj {t.obj_id}: failed ({res.reason})")
                        continue
                    re = rotation_angle_deg(gt.R, res.R)
                    te = float(np.linalg.norm(gt.t - res.t))
                    diam = ds.models_info[t.obj_id].diameter
                    rows.append(dict(im_id=im_id, obj_id=t.obj_id, re_deg=re, te_mm=te, te_rel=te / diam,
                                     score=res.score, seconds=res.timings["total"]))
                    for k, v in res.timings.items():
                        stage_sum[k] = stage_sum.get(k, 0.0) + v
                    per_image.append((t.obj_id, res.score, res.cam_from_obj))
                    items.append((est.mesh(t.obj_id), res.cam_from_obj, gt.cam_from_obj))
                    captions.append(f"obj {t.obj_id}: {re:.1f} deg")
                    click.echo(f"image {im_id} obj {t.obj_id}: rotation error {re:6.2f} deg, translation error "
                               f"{te:6.1f} mm ({100 * te / diam:4.1f} % of diameter), score {res.score:.2f}, "
                               f"{1000 * res.timings['total']:.0f} ms")
            seconds = sum(r["seconds"] for r in rows if r["im_id"] == im_id)
            estimates += [PoseEstimate.from_pose(scene_id, im_id, o, s, T, seconds) for o, s, T in per_image]
            write_image_atomic(out / "overlays" / f"{scene_id:06d}_{im_id:06d}.png",
                               overlay(rgb, est.renderer, items, image.K, labels=captions))
        write_bop_results(out / "results.csv", estimates)
        scores = evaluate_bop19(ds, estimates, renderer=est.renderer, progress=False)
    n = len(rows)
    ok = sum(1 for r in rows if r["re_deg"] < 5 and r["te_rel"] < 0.05)
    write_json_atomic(out / "scores.json", {**scores.to_dict(), "per_object": rows})
    click.echo("")
    click.echo(f"{ok}/{n} objects within 5 deg and 5 % of the diameter; median rotation error "
               f"{np.median([r['re_deg'] for r in rows]):.2f} deg, median translation error "
               f"{np.median([r['te_mm'] for r in rows]):.1f} mm")
    click.echo("mean seconds per object: " + ", ".join(f"{k} {v / max(n, 1):.3f}" for k, v in stage_sum.items()))
    vsd = "n/a" if scores.ar_vsd is None else f"{scores.ar_vsd:.4f}"
    click.echo(f"AR: {scores.ar:.4f}  (VSD {vsd}, MSSD {scores.ar_mssd:.4f}, MSPD {scores.ar_mspd:.4f})")
    click.echo(f"overlays in {out / 'overlays'}, results in {out / 'results.csv'}, scores in {out / 'scores.json'}")
