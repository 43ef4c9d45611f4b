"""Options and helpers shared by the subcommands."""

from __future__ import annotations

import logging
import sys

import click

from refpose_cv.errors import RefPoseError


def setup_logging(verbose: int) -> None:
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def fail_on_input_error(fn):
    """Turn refpose-cv's input errors into a clean click error (exit 2) instead of a traceback."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except RefPoseError as exc:
            raise click.ClickException(str(exc)) from exc

    return wrapper
