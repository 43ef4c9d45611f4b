"""What the subcommands share: the lazy command group, option declarations, output checks, error handling.

Every option used by more than one subcommand is declared here once (``--templates``, ``--selector``,
``--mesh-units``, ``--cache``, the estimator options) and every output location is checked by the
callbacks here when the command line is parsed, before any work. Importing this module is cheap
(click and the standard library only): ``refpose --help`` must stay fast and torch-free.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
import sys
from dataclasses import fields
from importlib import import_module

import click

from refpose_cv.errors import RefPoseError

__all__ = [
    "LazyGroup", "setup_logging", "fail_on_input_error", "estimator_options", "make_config", "apply_settings",
    "refiner_option",
    "selector_option", "templates_option", "mesh_units_option", "cache_option", "split_option", "targets_option",
    "max_images_option",
    "output_dir_option", "output_file_option", "output_dir_argument", "check_output_dir", "check_output_file",
]

MESH_UNITS = click.Choice(["mm", "cm", "m"])
SELECTORS = click.Choice(["classical", "onnx", "encoder", "combined", "encoder_head"])
N_TEMPLATES = click.IntRange(8, 2048)


# -- subcommands ---------------------------------------------------------------------------------
class LazyGroup(click.Group):
    """A click group whose subcommands live in modules of the ``cli`` package, imported on first use.

    ``lazy_subcommands`` maps a subcommand name to ``(module, attribute)`` or
    ``(module, attribute, required_packages)``: ``refpose NAME`` is the click command ``attribute`` of
    ``cli/<module>.py``. A subcommand whose module is not part of the build, or whose required
    packages (optional extras such as torch) are not installed, is absent from the listing; invoking
    the latter says which package is missing. Required packages are looked up, never imported.
    """

    def __init__(self, *args, lazy_subcommands=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.lazy_subcommands = lazy_subcommands if lazy_subcommands is not None else {}

    def _entry(self, name: str) -> tuple:
        module, attr, *rest = self.lazy_subcommands[name]
        return module, attr, tuple(rest[0]) if rest else ()

    def _missing_packages(self, name: str) -> list:
        return [p for p in self._entry(name)[2] if importlib.util.find_spec(p) is None]

    def _load(self, name: str):
        module, attr, _ = self._entry(name)
        qualified = f"{__package__}.{module}"
        try:
            mod = import_module(qualified)
        except ModuleNotFoundError as exc:
            if exc.name == qualified:
                return None  # subcommand not part of this build
            raise
        return getattr(mod, attr)

    def list_commands(self, ctx):
        names = set(super().list_commands(ctx))
        names.update(n for n in self.lazy_subcommands
                     if n not in names and not self._missing_packages(n) and self._load(n) is not None)
        return sorted(names)

    def get_command(self, ctx, name):
        cmd = super().get_command(ctx, name)
        if cmd is not None or name not in self.lazy_subcommands:
            return cmd
        missing = self._missing_packages(name)
        if missing:
            ctx.fail(f"'{name}' needs the optional package(s) {', '.join(missing)}: pip install 'refpose-cv[{name}]'")
        return self._load(name)


# -- logging and errors --------------------------------------------------------------------------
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


# -- outputs: checked while parsing, before any work ----------------------------------------------
def check_output_dir(path, option: str = "--out"):
    """:func:`refpose_cv.outputs.check_output_dir` as a click error naming ``option`` (for command bodies)."""
    from refpose_cv.outputs import check_output_dir as check

    return _as_click_error(check, path, option)


def check_output_file(path, option: str = "--out"):
    """:func:`refpose_cv.outputs.check_output_file` as a click error naming ``option`` (for command bodies)."""
    from refpose_cv.outputs import check_output_file as check

    return _as_click_error(check, path, option)


def _as_click_error(check, path, option: str):
    """``check(path, argname=option)``, its :class:`~refpose_cv.outputs.OutputPathError` as a click error."""
    from refpose_cv.outputs import OutputPathError

    try:
        return check(path, argname=option)
    except OutputPathError as exc:
        raise click.BadParameter(exc.problem, param_hint=f"'{option}'") from exc


def _output_callback(kind: str):
    def callback(ctx, param, value):
        if value is None or ctx.resilient_parsing:
            return value
        from refpose_cv import outputs

        check = outputs.check_output_dir if kind == "dir" else outputs.check_output_file
        try:
            check(value, argname="/".join(param.opts) or param.name)
        except outputs.OutputPathError as exc:
            raise click.BadParameter(exc.problem, ctx=ctx, param=param) from exc
        return value

    return callback


def output_dir_option(*param_decls, path_type=None, **kwargs):
    """An output-folder option (default ``--out out_dir``), checked writable and of the right kind at parse time."""
    return click.option(*(param_decls or ("--out", "out_dir")),
                        type=click.Path(file_okay=False, path_type=path_type), callback=_output_callback("dir"),
                        **kwargs)


def output_file_option(*param_decls, path_type=None, **kwargs):
    """An output-file option (default ``--out out_file``), checked: not a folder, in a writable folder."""
    return click.option(*(param_decls or ("--out", "out_file")),
                        type=click.Path(dir_okay=False, path_type=path_type), callback=_output_callback("file"),
                        **kwargs)


def output_dir_argument(name: str = "out_dir", path_type=None, **kwargs):
    """An output-folder argument, checked like :func:`output_dir_option`."""
    return click.argument(name, type=click.Path(file_okay=False, path_type=path_type),
                          callback=_output_callback("dir"), **kwargs)


# -- options shared by several subcommands --------------------------------------------------------
def selector_option(*, default=None, help="Template selector (default: the configured default)."):
    return click.option("--selector", type=SELECTORS, default=default, show_default=default is not None, help=help)


def refiner_option(*, default=None, help="Refiner: classical (DIS flow + PnP), learned (geometry + relative-pose "
                                                "networks) or hybrid (geometry network + PnP) (default: classical)."):
    return click.option("--refiner", type=click.Choice(["classical", "learned", "hybrid"]), default=default,
                        show_default=default is not None, help=help)


def templates_option(*, default=None, help="Templates per object N (default: the estimator's, 192)."):
    return click.option("--templates", "n_templates", type=N_TEMPLATES, default=default,
                        show_default=default is not None, help=help)


def mesh_units_option(*, help="Units of the mesh files."):
    return click.option("--mesh-units", type=MESH_UNITS, default="mm", show_default=True, help=help)


def cache_option(*, help="Template cache folder (default: ~/.cache/refpose-cv/templates)."):
    """``--cache``: a read-only cache does not stop estimation (templates are then rebuilt), so it is not checked."""
    return click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None, help=help)


def split_option(*, help="Split folder of the dataset (test, val, ...)."):
    return click.option("--split", default="test", show_default=True, help=help)


def targets_option(*, path_type=None, help="Targets JSON (default: DATASET_DIR/test_targets_bop19.json)."):
    return click.option("--targets", "targets_file", type=click.Path(exists=True, dir_okay=False, path_type=path_type),
                        default=None, help=help)


def max_images_option(*, help="Only the first N images."):
    return click.option("--max-images", type=click.IntRange(1), default=None, help=help)


def estimator_options(fn):
    """Options that configure the pose estimator, shared by estimate / bop estimate / demo."""
    opts = [
        selector_option(),
        click.option("--hypotheses", type=click.IntRange(1, 32), default=None,
                     help="Coarse hypotheses refined and compared (default 4)."),
        click.option("--iterations", "refine_iterations", type=click.IntRange(0, 50), default=None,
                     help="Refinement iterations M (default 5)."),
        refiner_option(),
        templates_option(),
        cache_option(),
        mesh_units_option(),
        click.option("--preset", type=click.Choice(["default", "fast", "fast_masks", "fast_masks_recheck",
                                                        "fast_masks_recheck64", "fast_masks_spin",
                                                        "fast_masks_spin6r", "fast_masks_spin_cheap",
                                                        "fast_masks_spin_cheap64"]), default="default",
                     show_default=True,
                     help="Speed preset: 'fast' trades some accuracy for ~20 % less CPU per object "
                          "(benchmarks/RESULTS.md, 'A fast preset'); 'fast_masks' is its subset meant for "
                          "--set mask_preset=fast_masks (queries with a mask only), 'fast_masks_recheck(64)' that with "
                          "the flip recheck kept (on a 64 px crop), 'fast_masks_spin(6r)' with flip_spin=12 (6, recheck "
                          "only), 'fast_masks_spin_cheap(64)' that with flip_spin_top=2 (ranked on a 64 px crop); "
                          "--set and the "
                          "options above apply on top."),
        click.option("--set", "settings", multiple=True, metavar="FIELD=VALUE",
                     help="Override an EstimatorConfig field (repeatable), e.g. --set box_mask=none."),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


def make_config(selector=None, hypotheses=None, refine_iterations=None, n_templates=None, refiner=None,
                settings: tuple = (), preset: str = "default"):
    """EstimatorConfig of the ``--preset``, then the CLI values (None keeps the preset's), then the
    ``--set FIELD=VALUE`` settings."""
    from refpose_cv.presets import preset_config

    changes = {k: v for k, v in dict(selector=selector, hypotheses=hypotheses, refine_iterations=refine_iterations,
                                     n_templates=n_templates, refiner=refiner).items() if v is not None}
    return apply_settings(preset_config(preset).with_(**changes), settings)


def apply_settings(config, settings: tuple):
    """``config`` with ``KEY=VALUE`` settings applied (values parsed by the field's current type)."""
    changes = {}
    types = {f.name: type(getattr(config, f.name)) for f in fields(config)}
    for item in settings:
        key, sep, value = item.partition("=")
        if not sep or key not in types:
            raise click.BadParameter(f"expected FIELD=VALUE with a configuration field, got {item!r}",
                                     param_hint="--set")
        kind = types[key]
        try:
            changes[key] = (value.lower() in ("1", "true", "yes")) if kind is bool else kind(value)
        except ValueError as exc:
            raise click.BadParameter(f"{key}: expected a {kind.__name__}, got {value!r}", param_hint="--set") from exc
    return config.with_(**changes)
