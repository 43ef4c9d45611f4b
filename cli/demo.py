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
def demo(out_dir, max_images, selector, hypotheses, refine_iterations, n_templates, refiner, cache_dir, mesh_units,
         preset, settings):
    """Estimate the poses in the shipped demo set and compare them with the ground truth.

    Prints, per object, the rotation error (deg), the translation error (mm), the score and the
    time; writes OUT/overlays/*.png (green: estimate, blue: ground truth), OUT/results.csv (BOP19)
    and OUT/scores.json (BOP19 recalls; AR_VSD uses the shipped depth).
    """
    import numpy as np

    from refpose_cv.atomic import write_image_atomic, write_json_atomic
    from refpose_cv.bop.dataset import read_bop_dataset
    from refpose_cv.bop.evaluate import evaluate_bop19
    from refpose_cv.bop.results import PoseEstimate, write_bop_results
    from refpose_cv.bop.run import bop_image_tasks, iter_images
    from refpose_cv.estimator import PoseEstimator
    from refpose_cv.samples import demo_dataset_dir
    from refpose_cv.viz import overlay

    out = Path(out_dir)
    ds = read_bop_dataset(demo_dataset_dir())
    targets = ds.load_targets()
    config = make_config(selector, hypotheses, refine_iterations, n_templates, refiner, settings, preset)
    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    images = sorted(by_image)[:max_images]
    estimates, rows, stage_sum = [], [], {}
    click.echo(f"demo set: {len(images)} images, objects {list(ds.obj_ids)}, from {ds.root}")
    with PoseEstimator.from_bop_models(ds.models_dir, config=config, cache_dir=cache_dir) as est:
        tasks = bop_image_tasks(ds, by_image, images)
        for res in iter_images(tasks, est, keep_image=True, progress=True, total=len(images)):
            scene_id, im_id = res.key
            image = ds.load_scene(scene_id).images[im_id]
            errors = _errors_by_record(ds, est, image, by_image[res.key], res.records)
            items, captions = [], []
            for rec in res.records:
                if not rec.success:
                    click.echo(f"image {im_id} obj {rec.obj_id}: failed ({rec.reason})")
                    continue
                r, m = rec.result, errors.get(id(rec))
                estimates.append(PoseEstimate.from_pose(scene_id, im_id, rec.obj_id, r.score, r.cam_from_obj,
                                                        res.seconds))
                for k, v in r.timings.items():
                    stage_sum[k] = stage_sum.get(k, 0.0) + v
                items.append((est.mesh(rec.obj_id), r.cam_from_obj, None if m is None else m.gt.cam_from_obj))
                if m is None:
                    click.echo(f"image {im_id} obj {rec.obj_id}: no ground-truth instance left to compare with")
                    captions.append(f"obj {rec.obj_id}")
                    continue
                diam = ds.models_info[rec.obj_id].diameter
                rows.append(dict(im_id=im_id, obj_id=rec.obj_id, re_deg=m.re_deg, te_mm=m.te_mm,
                                 te_rel=m.te_mm / diam, score=r.score, seconds=r.timings["total"]))
                captions.append(f"obj {rec.obj_id}: {m.re_deg:.1f} deg")
                click.echo(f"image {im_id} obj {rec.obj_id}: rotation error {m.re_deg:6.2f} deg, translation error "
                           f"{m.te_mm:6.1f} mm ({100 * m.te_mm / diam:4.1f} % of diameter), score {r.score:.2f}, "
                           f"{1000 * r.timings['total']:.0f} ms")
            if res.image is not None:
                write_image_atomic(out / "overlays" / f"{scene_id:06d}_{im_id:06d}.png",
                                   overlay(res.image, est.renderer, items, image.K, labels=captions))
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


def _errors_by_record(ds, est, image, targets, records) -> dict:
    """{id(record): InstanceError} for the successful records of one image, matched to its GT instances as the
    BOP evaluation matches them (per object, greedy by symmetry-aware MSSD)."""
    import numpy as np

    from refpose_cv.bop.evaluate import Bop19Config, per_instance_errors
    from refpose_cv.bop.symmetry import get_symmetry_transformations

    out = {}
    for t in targets:
        ok = [r for r in records if r.success and r.obj_id == t.obj_id]
        if not ok:
            continue
        poses = [r.result for r in ok]
        info = ds.models_info[t.obj_id]
        errs = per_instance_errors(image.gt, poses, obj_id=t.obj_id, diameter=info.diameter,
                                   pts=np.asarray(est.mesh(t.obj_id).vertices, dtype=np.float64),
                                   syms=get_symmetry_transformations(info, Bop19Config().max_sym_disc_step),
                                   inst_count=t.inst_count)
        out.update({id(ok[m.estimate]): m for m in errs if m.estimate >= 0})
    return out
