"""Entry point of the ``refpose`` command: a click group with one module per subcommand."""

from __future__ import annotations

import click

from .options import setup_logging


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
@click.version_option(package_name="refpose-cv")
def cli(verbose: int) -> None:
    """refpose-cv: 6D pose of unseen objects from one RGB image, K, a detection and a mesh (CPU only)."""
    setup_logging(verbose)


def _register() -> None:
    from importlib import import_module

    for module, name in [
        ("demo", "demo"),
        ("estimate", "estimate"),
        ("templates", "templates"),
        ("synth", "synth"),
        ("bop", "bop"),
        ("track", "track"),
        ("bench", "bench"),
        ("train", "train"),
    ]:
        try:
            mod = import_module(f".{module}", __package__)
        except ModuleNotFoundError as exc:
            if exc.name == f"{__package__}.{module}":
                continue  # subcommand not part of this build
            raise
        cli.add_command(getattr(mod, name))


_register()


if __name__ == "__main__":
    cli(prog_name="refpose")
