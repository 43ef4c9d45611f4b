"""``refpose bop diagnose``: where each target of a BOP set is lost (hit@k, flips, stages)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .options import (
    estimator_options, fail_on_input_error, make_config, max_images_option, output_dir_option, split_option,
)


@click.command("diagnose")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
@output_dir_option(required=True, help="Folder for diagnosis.json (per target), diagnosis.md (tables) and "
                                       "results.csv (BOP19, for bop eval).")
@split_option()
@click.option("--masks/--no-masks", default=True, show_default=True,
              help="Give the estimator the GT visible masks (where the dataset has mask_visib) or boxes only.")
@max_images_option(help="Stop after this many images.")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
@estimator_options
@fail_on_input_error
def diagnose(dataset_dir, out_dir, split, masks, max_images, no_progress, selector, hypotheses,
             refine_iterations, n_templates, refiner, cache_dir, mesh_units, preset, settings):
    """Diagnose every target of DATASET_DIR with GT detections: hit@1/4/16 of the ranked candidates
    (within 15 degrees, counting declared symmetries), flips, the stage where a target is lost, and the
    translation error of the coarse vs the refined pose, per object. Prints the table."""
    from refpose_cv.atomic import write_json_atomic, write_text_atomic
    from refpose_cv.bop.results import write_bop_results
    from refpose_cv.diagnose import bop_estimates, diagnose_bop, markdown_table, records_to_dicts, summarize
    from refpose_cv.estimator import PoseEstimator

    config = make_config(selector, hypotheses, refine_iterations, n_templates, refiner, settings, preset)
    with PoseEstimator.from_bop_models(Path(dataset_dir) / "models", config=config, cache_dir=cache_dir,
                                       mesh_units=mesh_units) as est:
        records = diagnose_bop(dataset_dir, est, split=split, use_masks=masks, max_images=max_images,
                               progress=not no_progress)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n_masked = sum(r.masked for r in records)
    head = (f"{Path(dataset_dir).name}: {len(records)} targets, {n_masked} with masks; "
            f"preset {preset}, settings {list(settings) or 'default'}")
    table = markdown_table(records)
    write_json_atomic(out / "diagnosis.json", {"dataset": str(dataset_dir), "masks": masks, "preset": preset,
                                               "settings": list(settings),
                                               "summary": summarize(records), "targets": records_to_dicts(records)})
    write_text_atomic(out / "diagnosis.md", head + "\n\n" + table + "\n")
    write_bop_results(out / "results.csv", bop_estimates(records))
    click.echo(head)
    click.echo(table)
    click.echo(json.dumps(summarize(records)), err=True)
