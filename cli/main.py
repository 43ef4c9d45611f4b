"""Entry point of the ``refpose`` command: a click group with one module per subcommand."""

from __future__ import annotations

import click

from .options import LazyGroup, setup_logging

# subcommand name -> (module of the cli package, attribute holding the click command[, required packages]);
# see LazyGroup: a module missing from the build, or a required package not installed, leaves it out.
_SUBCOMMANDS = {
    "demo": ("demo", "demo"),
    "estimate": ("estimate", "estimate"),
    "templates": ("templates", "templates"),
    "synth": ("synth", "synth"),
    "bop": ("bop", "bop"),
    "track": ("track", "track"),
    "bench": ("bench", "bench"),
    "train": ("train", "train", ("torch", "onnx")),
}


@click.group(cls=LazyGroup, lazy_subcommands=_SUBCOMMANDS, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
@click.version_option(package_name="refpose-cv")
def cli(verbose: int) -> None:
    """refpose-cv: 6D pose of unseen objects from one RGB image, K, a detection and a mesh (CPU only)."""
    setup_logging(verbose)


if __name__ == "__main__":
    cli(prog_name="refpose")
