"""``refpose bench``: RefPose variants against the LINE-2D peer on a synthetic BOP set (one table)."""

from __future__ import annotations

import shlex
import sys

import click

from .options import fail_on_input_error, output_dir_option, refiner_option, templates_option


@click.command("bench")
@output_dir_option(default="bench_out", show_default=True,
                   help="Output folder: bench.md, bench.json, one folder per variant (results CSV, scores, montage).")
@click.option("--dataset", "dataset_dir", type=click.Path(exists=True, file_okay=False), default=None,
              help="Reuse this BOP dataset (default: make the synthetic one in OUT/dataset, or reuse it there).")
@click.option("--images", type=click.IntRange(1), default=None,
              help="Images made (default 50, quick 2); with --dataset, estimate only the first N.")
@click.option("--objects", type=click.IntRange(1), default=None, help="Objects in the made dataset (default 6, quick 2).")
@click.option("--objects-per-image", type=click.IntRange(1), default=3, show_default=True)
@click.option("--seed", type=int, default=50, show_default=True, help="Seed of the made dataset.")
@click.option("--variants", default=None,
              help="Comma-separated variant names (default: all available; quick: classical-h1-m0,line2d). "
                   "Names: classical-h{4,1}-m{5,0}, onnx-h4-m5 (when models_onnx/template_classifier.onnx exists), "
                   "line2d.")
@templates_option(help="Override N (templates / viewpoints) of every variant (quick: 32).")
@refiner_option(help="Override the refiner of every RefPose variant: classical | learned | hybrid.")
@click.option("--quick", is_flag=True,
              help="A tiny run (2 procedural objects, 2 images of 320x240, N=32, LINE-2D in-plane step 30 degrees) "
                   "to check that everything works.")
@fail_on_input_error
def bench(out_dir, dataset_dir, images, objects, objects_per_image, seed, variants, n_templates, refiner, quick):
    """Benchmark RefPose variants and the LINE-2D peer with GT detections; print and write one table."""
    from refpose_cv.bench import QUICK_VARIANTS, BenchDatasetSpec, run_benchmark

    names = [v.strip() for v in variants.split(",") if v.strip()] if variants else None
    if quick:
        spec = BenchDatasetSpec(images=images or 2, objects=objects or 2, objects_per_image=min(objects_per_image, 2),
                                seed=seed, width=320, height=240, pybullet=False)
        names = names or list(QUICK_VARIANTS)
        n_templates = n_templates or 32
        step = 30.0
    else:
        spec = BenchDatasetSpec(images=images or 50, objects=objects or 6, objects_per_image=objects_per_image,
                                seed=seed)
        step = None
    max_images = images if dataset_dir is not None else None
    command = "refpose " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else ""

    def done(res):
        s = res.scores
        click.echo(f"{res.variant.name}: AR {s['AR']:.3f}, {res.stage_seconds.get('total', float('nan')):.3f} s/object, "
                   f"peak {res.peak_rss_mib:.0f} MiB", err=True)

    report = run_benchmark(out_dir, dataset_dir=dataset_dir, spec=spec, variants=names, max_images=max_images,
                           n_templates=n_templates, inplane_step_deg=step, refiner=refiner, command=command, on_variant=done)
    click.echo(report.to_markdown())
    click.echo(f"wrote {out_dir}/bench.md, {out_dir}/bench.json and a montage.png per variant")
