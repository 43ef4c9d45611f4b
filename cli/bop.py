"""``refpose bop``: the BOP benchmark commands.

``bop eval`` is defined here. Further subcommands live in their own modules and are found lazily
(:class:`cli.options.LazyGroup`, the mechanism of the top-level group too): a module ``cli/bop_<name>.py``
listed in ``_LAZY_SUBCOMMANDS`` that exposes a click command named ``<name>`` (e.g. ``cli/bop_estimate.py``
with ``estimate``) appears as ``refpose bop <name>``; when the module does not exist the subcommand is
simply absent.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import click

from .options import LazyGroup, fail_on_input_error, output_file_option, split_option, targets_option

# subcommand name -> (module inside the cli package, attribute holding the click command)
_LAZY_SUBCOMMANDS = {"estimate": ("bop_estimate", "estimate"), "diagnose": ("bop_diagnose", "diagnose"),
                     "symmetries": ("bop_symmetries", "symmetries")}


@click.group("bop", cls=LazyGroup, lazy_subcommands=_LAZY_SUBCOMMANDS)
def bop() -> None:
    """BOP benchmark: evaluate BOP19 results files (AR = mean of VSD, MSSD and MSPD recalls)."""


def _fmt(value) -> str:
    return "unavailable" if value is None else f"{value:.4f}"


def _report(scores) -> list:
    """The lines ``bop eval`` prints; the first reads exactly ``AR: <number>``."""
    lines = [f"AR: {scores.ar:.4f}"]
    if scores.ar_vsd is None:
        lines.append("AR_VSD: unavailable (no depth images) - AR above is mean(AR_MSSD, AR_MSPD), not BOP19's AR")
    else:
        lines.append(f"AR_VSD: {scores.ar_vsd:.4f}")
    lines.append(f"AR_MSSD: {scores.ar_mssd:.4f}")
    lines.append(f"AR_MSPD: {scores.ar_mspd:.4f}")
    t = scores.mean_time_per_image
    time_text = "unavailable (negative times in the results)" if t is None else f"{t:.3f} s"
    lines.append(f"mean time per image: {time_text}")
    lines.append(f"targets: {scores.n_targets} GT instances in {scores.n_images} images, "
                 f"{scores.n_estimates} estimates evaluated")
    lines.append("per-object recalls:")
    lines.append(f"  {'obj_id':>6} {'targets':>7} {'AR':>7} {'VSD':>11} {'MSSD':>7} {'MSPD':>7}")
    for o, r in scores.obj_recalls.items():
        lines.append(
            f"  {o:>6} {scores.obj_target_counts[o]:>7} {r['ar']:>7.4f} {_fmt(r['vsd']):>11} "
            f"{r['mssd']:>7.4f} {r['mspd']:>7.4f}"
        )
    for note in scores.notes:
        lines.append(f"note: {note}")
    return lines


def _json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


@bop.command("eval")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("results_csv", metavar="RESULTS.csv", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@split_option()
@targets_option(path_type=Path)
@click.option("--targets-from-gt", is_flag=True,
              help="Make the targets from the ground truth (instances at least 10 % visible), "
                   "for splits without a targets file.")
@output_file_option("--out", "out_json", path_type=Path, help="Write the scores as JSON here (atomically).")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
@fail_on_input_error
def eval_cmd(dataset_dir: Path, results_csv: Path, split: str, targets_file, targets_from_gt: bool, out_json,
             no_progress: bool) -> None:
    """BOP19 evaluation of RESULTS.csv on DATASET_DIR (a BOP dataset folder such as .../lmo).

    Prints AR, AR_VSD, AR_MSSD, AR_MSPD, per-object recalls and the mean time per image. Without
    depth images in the dataset, AR_VSD is reported unavailable and AR is the mean of MSSD and MSPD.
    """
    from refpose_cv.bop import dataset as bop_dataset
    from refpose_cv.bop.evaluate import evaluate_bop19
    from refpose_cv.atomic import write_text_atomic
    from refpose_cv.bop.results import read_bop_results

    if targets_file is not None and targets_from_gt:
        raise click.UsageError("give either --targets or --targets-from-gt, not both")
    dataset = bop_dataset.read_bop_dataset(dataset_dir, split=split)
    if targets_from_gt:
        targets = bop_dataset.targets_from_gt(dataset)
    elif targets_file is None and not dataset.targets_path.is_file():
        raise click.ClickException(
            f"missing targets file {dataset.targets_path}; pass --targets FILE or --targets-from-gt"
        )
    else:
        targets = dataset.load_targets(targets_file)
    estimates = read_bop_results(results_csv)
    scores = evaluate_bop19(dataset, estimates, targets=targets, progress=not no_progress)
    for line in _report(scores):
        click.echo(line)
    if out_json is not None:
        data = dict(scores.to_dict(), dataset=str(dataset_dir), split=split, results=str(results_csv))
        write_text_atomic(out_json, json.dumps(_json_safe(data), indent=2) + "\n")
        click.echo(f"scores written to {out_json}", err=True)
