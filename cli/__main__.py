"""``python -m cli``: the same as the ``refpose`` command."""

from .main import cli

cli(prog_name="refpose")
