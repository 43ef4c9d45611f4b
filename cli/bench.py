"""``refpose bench``: RefPose variants against the LINE-2D peer on a synthetic BOP set (one table)."""

from __future__ import annotations

import importlib.util
import shlex
import sys
from pathlib import Path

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
                   "Names: default-h4-m5 (the defaults), default-w2 and default-own-w2 (the defaults on 2 threads), "
                   "default-r50 (refinement's RANSAC at 50 iterations), default-pw (refinement's PnP on weighted unique "
                   "correspondences), default-k2 (the best 2 hypotheses after one iteration go on), default-k2fast "
                   "(default-k2 with every speed lever measured; these six only when named), "
                   "classical-h{4,1}-m{5,0}, onnx-h4-m5 (when models_onnx/template_classifier.onnx exists), line2d.")
@templates_option(help="Override N (templates / viewpoints) of every variant (quick: 32).")
@refiner_option(help="Override the refiner of every RefPose variant: classical | learned | hybrid.")
@click.option("--quick", is_flag=True,
              help="A tiny run (2 procedural objects, 2 images of 320x240, N=32, LINE-2D in-plane step 30 degrees) "
                   "to check that everything works.")
@fail_on_input_error
def bench(out_dir, dataset_dir, images, objects, objects_per_image, seed, variants, n_templates, refiner, quick):
    """Benchmark RefPose variants and the LINE-2D peer with GT detections; print and write one table."""
    b = load_bench_module()
    names = [v.strip() for v in variants.split(",") if v.strip()] if variants else None
    if quick:
        spec = b.BenchDatasetSpec(images=images or 2, objects=objects or 2, objects_per_image=min(objects_per_image, 2),
                                  seed=seed, width=320, height=240, pybullet=False)
        names = names or list(b.QUICK_VARIANTS)
        n_templates = n_templates or 32
        step = 30.0
    else:
        spec = b.BenchDatasetSpec(images=images or 50, objects=objects or 6, objects_per_image=objects_per_image,
                                  seed=seed)
        step = None
    max_images = images if dataset_dir is not None else None
    command = "refpose " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else ""

    def done(res):
        s = res.scores
        click.echo(f"{res.variant.name}: AR {s['AR']:.3f}, {res.stage_seconds.get('total', float('nan')):.3f} s/object, "
                   f"peak {res.peak_rss_mib:.0f} MiB", err=True)

    options = b.BenchOptions(dataset_dir=dataset_dir, spec=spec, variants=None if names is None else tuple(names),
                             max_images=max_images, n_templates=n_templates, inplane_step_deg=step, refiner=refiner,
                             command=command)
    report = b.run_benchmark(out_dir, options, on_variant=done)
    click.echo(report.to_markdown())
    click.echo(f"wrote {out_dir}/bench.md, {out_dir}/bench.json and a montage.png per variant")


_BENCH_MODULE = "refpose_bench"


def load_bench_module():
    """``benchmarks/bench.py`` of the checkout this command runs from (benchmarks are not part of the package).

    Loaded once under the name ``refpose_bench``; ClickException when the folder is not there
    (an installed wheel rather than a source checkout).
    """
    if _BENCH_MODULE in sys.modules:
        return sys.modules[_BENCH_MODULE]
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench.py"
    if not path.is_file():
        raise click.ClickException(f"refpose bench needs a source checkout: {path} not found")
    spec = importlib.util.spec_from_file_location(_BENCH_MODULE, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[_BENCH_MODULE] = module  # dataclasses look their module up while the file runs
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[_BENCH_MODULE]
        raise
    return module
