"""Options and helpers shared by the subcommands."""

from __future__ import annotations

import functools
import logging
import sys

import click

from refpose_cv.errors import RefPoseError


def setup_logging(verbose: int) -> None:
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def fail_on_input_error(fn):
    """Turn refpose-cv's input errors into a clean click error (exit 1, message, no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except RefPoseError as exc:
            raise click.ClickException(str(exc)) from exc

    return wrapper


def estimator_options(fn):
    """Options that configure the pose estimator, shared by estimate / bop estimate / demo."""
    opts = [
        click.option("--selector", type=click.Choice(["classical", "onnx"]), default=None,
                     help="Template selector (default: the configured default)."),
        click.option("--hypotheses", type=click.IntRange(1, 32), default=None,
                     help="Coarse hypotheses refined and compared (default 4)."),
        click.option("--iterations", "refine_iterations", type=click.IntRange(0, 50), default=None,
                     help="Refinement iterations M (default 5)."),
        click.option("--templates", "n_templates", type=click.IntRange(8, 2048), default=None,
                     help="Templates per object N (default 128)."),
        click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None,
                     help="Template cache folder (default: ~/.cache/refpose-cv/templates)."),
        click.option("--mesh-units", type=click.Choice(["mm", "cm", "m"]), default="mm", show_default=True,
                     help="Units of the mesh files."),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


def make_config(selector=None, hypotheses=None, refine_iterations=None, n_templates=None):
    """EstimatorConfig from CLI values (None keeps the default)."""
    from refpose_cv.config import EstimatorConfig

    changes = {k: v for k, v in dict(selector=selector, hypotheses=hypotheses, refine_iterations=refine_iterations,
                                     n_templates=n_templates).items() if v is not None}
    return EstimatorConfig().with_(**changes)
