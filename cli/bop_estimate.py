"""``refpose bop estimate``: a BOP19 results CSV for a BOP-format dataset."""

from __future__ import annotations

import functools
from pathlib import Path

import click

from .options import (
    estimator_options, fail_on_input_error, make_config, max_images_option, output_file_option, split_option,
    targets_option,
)


@click.command("estimate")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
@split_option()
@click.option("--detections", default="gt", show_default=True,
              help="'gt' (ground-truth boxes and visible masks) or a CNOS / BOP default-detections JSON file.")
@output_file_option("--out", "out_csv", required=True, help="Results CSV (BOP19).")
@targets_option(help="Targets file (default: DATASET_DIR/test_targets_bop19.json, else every GT instance).")
@max_images_option(help="Stop after this many images.")
@estimator_options
@fail_on_input_error
def estimate(dataset_dir, split, detections, out_csv, targets_file, max_images, selector, hypotheses,
             refine_iterations, n_templates, refiner, cache_dir, mesh_units):
    """Estimate every target of DATASET_DIR and write a BOP19 CSV (scene_id,im_id,obj_id,score,R,t,time).

    A per-object timing and failure report is written beside it (OUT.report.json).
    """
    from refpose_cv.atomic import write_json_atomic
    from refpose_cv.bop.run import run_bop_estimation
    from refpose_cv.estimator import PoseEstimator

    if detections != "gt" and not Path(detections).is_file():
        raise click.BadParameter(f"expected 'gt' or an existing JSON file, got {detections!r}", param_hint="--detections")
    config = make_config(selector, hypotheses, refine_iterations, n_templates, refiner)
    factory = functools.partial(PoseEstimator.from_bop_models, config=config, cache_dir=cache_dir, mesh_units=mesh_units)
    report = run_bop_estimation(dataset_dir, out_csv, estimator_factory=factory, split=split, detections=detections,
                                targets_file=targets_file, max_images=max_images)
    stages = report.stage_means()
    write_json_atomic(Path(str(out_csv) + ".report.json"), {
        "n_images": report.n_images, "n_targets": report.n_targets, "n_estimates": len(report.estimates),
        "failures": report.failures, "stage_seconds_mean": stages, "per_object_timings": report.timings,
        "config": config.__dict__})
    click.echo(f"{len(report.estimates)} estimates for {report.n_targets} targets in {report.n_images} images, "
               f"{len(report.failures)} failures -> {out_csv}")
    if stages:
        click.echo("seconds per object: " + ", ".join(f"{k} {v:.3f}" for k, v in stages.items()))
