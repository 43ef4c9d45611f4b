"""``refpose bop estimate``: a BOP19 results CSV for a BOP-format dataset."""

from __future__ import annotations

import contextlib
import functools
import logging
import shlex
import signal
import sys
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
              help="'gt' (ground-truth boxes and visible masks), 'none' (search each target's object in the whole image "
                   "with LINE-2D, keep the best of a few by render-and-compare) or a CNOS / BOP default-detections "
                   "JSON file.")
@output_file_option("--out", "out_csv", required=True, help="Results CSV (BOP19).")
@targets_option(help="Targets file (default: DATASET_DIR/test_targets_bop19.json, else every GT instance).")
@max_images_option(help="Stop after this many images.")
@click.option("--resume", is_flag=True,
              help="Continue an interrupted run from OUT.partial (or keep the images already in OUT) instead of "
                   "starting over; the other options must be the same.")
@click.option("--scheduler", default=None, metavar="local|tcp://HOST:PORT",
              help="Run the images as tasks on dask.distributed: 'local' starts a cluster on this machine, an "
                   "address uses a running scheduler (default: this process). Needs the dask extra.")
@click.option("--workers", type=click.IntRange(1), default=None,
              help="Worker processes of --scheduler local, one thread each (default: the CPU count).")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
@estimator_options
@fail_on_input_error
def estimate(dataset_dir, split, detections, out_csv, targets_file, max_images, resume, scheduler, workers, no_progress,
             selector, hypotheses, refine_iterations, n_templates, refiner, cache_dir, mesh_units, preset, settings):
    """Estimate every target of DATASET_DIR and write a BOP19 CSV (scene_id,im_id,obj_id,score,R,t,time).

    A per-object timing and failure report is written beside it (OUT.report.json, "complete": true). While
    running, finished images are kept in OUT.partial; OUT is written when every image is done, so an
    interrupted run never replaces a complete file (its report is OUT.partial.report.json, "complete":
    false). After an interruption, run again with --resume.
    """
    from refpose_cv.bop.run import BopRunOptions, RunInterrupted, run_bop_estimation
    from refpose_cv.estimator import PoseEstimator

    if detections not in ("gt", "none") and not Path(detections).is_file():
        raise click.BadParameter(f"expected 'gt', 'none' or an existing JSON file, got {detections!r}",
                                 param_hint="--detections")
    on_dask = _dask_scheduler(scheduler, workers)
    if on_dask is not None:  # the workers may run elsewhere, in other folders: absolute paths
        dataset_dir, cache_dir = str(Path(dataset_dir).resolve()), cache_dir and str(Path(cache_dir).resolve())
    config = make_config(selector, hypotheses, refine_iterations, n_templates, refiner, settings, preset)
    factory = functools.partial(PoseEstimator.from_bop_models, config=config, cache_dir=cache_dir, mesh_units=mesh_units)
    options = BopRunOptions(split=split, detections=detections, targets_file=targets_file, max_images=max_images,
                            resume=resume, report_extra={"config": config.__dict__},
                            progress=not no_progress)
    try:
        with _sigterm_as_interrupt() as caught:
            report = run_bop_estimation(dataset_dir, out_csv, estimator_factory=factory, options=options,
                                        scheduler=on_dask)
    except RunInterrupted as exc:
        r = exc.report
        again = " ".join(shlex.quote(a) for a in ["refpose", *sys.argv[1:]] + ([] if resume else ["--resume"]))
        click.echo(f"interrupted after {r.n_images_done} of {r.n_images} images; the finished ones are kept in "
                   f"{exc.partial} (report: {exc.partial}.report.json). Resume with:\n  {again}", err=True)
        raise click.exceptions.Exit(143 if caught else 130) from None
    click.echo(f"{len(report.estimates)} estimates for {report.n_targets} targets in {report.n_images} images, "
               f"{len(report.failures)} failures -> {out_csv}"
               + (f" ({report.n_images_resumed} images kept from the earlier run)" if resume else ""))
    stages = report.stage_means()
    if stages:
        click.echo("seconds per object: " + ", ".join(f"{k} {v:.3f}" for k, v in stages.items()))


def _dask_scheduler(address, workers):
    """The DaskScheduler of --scheduler / --workers, or None (this process)."""
    if address is None:
        if workers is not None:
            raise click.BadParameter("needs --scheduler local", param_hint="--workers")
        return None
    from refpose_cv.bop.cluster import DaskScheduler, require_distributed

    try:
        require_distributed()
        scheduler = DaskScheduler(address, workers)
    except ValueError as exc:
        hint = "--workers" if str(exc).startswith("workers:") else "--scheduler"
        raise click.BadParameter(str(exc), param_hint=hint) from exc
    # dask logs its cluster's comings and goings at INFO on its own handler: only as verbose as the rest
    logging.getLogger("distributed").setLevel(max(logging.WARNING, logging.getLogger().getEffectiveLevel()))
    return scheduler


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """While inside, SIGTERM interrupts like SIGINT (the run keeps what it finished); yields a list that is
    non-empty when SIGTERM was received."""
    caught: list = []

    def handler(signum, frame):
        caught.append(signum)
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield caught
        return
    try:
        yield caught
    finally:
        signal.signal(signal.SIGTERM, previous)
