"""The command line's shape (one lazy group mechanism, shared options) and its output checks made before any work."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from cli.main import cli
from refpose_cv.samples import demo_dataset_dir

ROOT = Path(__file__).resolve().parents[1]


def _sys_is_read_only() -> bool:
    try:
        fd, p = tempfile.mkstemp(dir="/sys")
    except OSError:
        return True
    os.close(fd)
    os.unlink(p)
    return False


# A folder that even root cannot write into: /sys is mounted read-only in containers and CI runners.
READ_ONLY = Path("/sys")
needs_read_only = pytest.mark.skipif(not READ_ONLY.is_dir() or not _sys_is_read_only(),
                                     reason="no read-only folder to test with")


@pytest.fixture
def a_file(tmp_path):
    f = tmp_path / "plain.txt"
    f.write_text("x")
    return f


# -- refpose_cv.outputs ----------------------------------------------------------------------------
def test_output_checks_accept_and_create_nothing(tmp_path):
    from refpose_cv.outputs import check_output_dir, check_output_file

    assert check_output_dir(tmp_path) == tmp_path
    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert check_output_file(tmp_path / "new" / "r.csv") == tmp_path / "new" / "r.csv"
    (tmp_path / "old.csv").write_text("old")
    assert check_output_file(tmp_path / "old.csv") == tmp_path / "old.csv"  # replaced later, atomically
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.csv"]  # no folder made, no probe file left


def test_output_checks_reject_the_wrong_kind(tmp_path, a_file):
    from refpose_cv.outputs import OutputPathError, check_output_dir, check_output_file

    with pytest.raises(OutputPathError, match=r"--out: .*plain.txt is a file, expected a folder"):
        check_output_dir(a_file)
    with pytest.raises(OutputPathError, match=r"cannot be created: .*plain.txt is a file"):
        check_output_dir(a_file / "sub")
    with pytest.raises(OutputPathError, match=r"--scores: .* is a folder, expected a file path") as info:
        check_output_file(tmp_path, argname="--scores")
    assert info.value.argname == "--scores" and isinstance(info.value, ValueError)
    with pytest.raises(OutputPathError, match=r"plain.txt is a file"):
        check_output_file(a_file / "r.csv")


@needs_read_only
def test_output_checks_reject_unwritable_folders():
    from refpose_cv.outputs import OutputPathError, check_output_dir, check_output_file

    with pytest.raises(OutputPathError, match=r"folder /sys .*is not writable"):
        check_output_dir(READ_ONLY / "refpose-out")
    with pytest.raises(OutputPathError, match=r"folder /sys is not writable"):
        check_output_file(READ_ONLY / "r.csv")


# -- fail fast: each command checks its outputs while parsing, before reading any input -------------
def _bad_outputs(tmp_path, a_file):
    """(command line, option named in the error) pairs whose output location is wrong; inputs are valid folders."""
    ds = str(tmp_path)  # an existing folder: the command would fail on it later, but must fail on --out first
    results = str(a_file)
    cases = [
        (["estimate", ds, "--out", f"{a_file}/out"], "--out"),
        (["bop", "estimate", ds, "--out", f"{a_file}/r.csv"], "--out"),
        (["bop", "eval", ds, results, "--out", f"{a_file}/s.json"], "--out"),
        (["templates", "mesh.ply", "--out", str(a_file)], "--out"),
        (["templates", "mesh.ply", "--preview", f"{a_file}/p.png"], "--preview"),
        (["synth", f"{a_file}/ds", "--procedural", "1"], "OUT_DIR"),
    ]
    if READ_ONLY.is_dir() and _sys_is_read_only():
        cases += [
            (["estimate", ds, "--out", "/sys/refpose-out"], "--out"),
            (["bop", "estimate", ds, "--out", "/sys/r.csv"], "--out"),
            (["bop", "eval", ds, results, "--out", "/sys/s.json"], "--out"),
            (["templates", "mesh.ply", "--out", "/sys/cache"], "--out"),
            (["synth", "/sys/ds", "--procedural", "1"], "OUT_DIR"),
        ]
    return cases


def test_bad_output_locations_fail_before_any_work(tmp_path, a_file):
    runner = CliRunner()
    for args, option in _bad_outputs(tmp_path, a_file):
        res = runner.invoke(cli, args)
        assert res.exit_code == 2, (args, res.output)  # a usage error, raised while parsing
        assert f"Invalid value for '{option}'" in res.output, (args, res.output)
        assert re.search(r"is a file|is a folder|is not writable", res.output), (args, res.output)
        assert "Traceback" not in res.output


@needs_read_only
def test_templates_with_an_unwritable_default_cache_fails(tmp_path):
    mesh = str(demo_dataset_dir() / "models" / "obj_000001.ply")
    res = CliRunner(env={"XDG_CACHE_HOME": "/sys/refpose-cache"}).invoke(cli, ["templates", mesh, "--templates", "8"])
    assert res.exit_code == 2, res.output
    assert "Invalid value for '--out'" in res.output and "not writable" in res.output
    assert "built in" not in res.output


def test_templates_exits_non_zero_when_the_cache_file_cannot_be_written(tmp_path):
    mesh = str(demo_dataset_dir() / "models" / "obj_000001.ply")
    args = ["templates", mesh, "--out", str(tmp_path), "--templates", "8"]
    first = CliRunner().invoke(cli, args)
    assert first.exit_code == 0 and "built in" in first.output, first.output
    (cached,) = [p for p in tmp_path.glob("*.npz") if "-kp-" not in p.name]  # the bank (beside its keypoints)
    # A folder where the cache file must go: the folder is writable, but the file cannot replace it.
    cached.unlink()
    cached.mkdir()
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 1, res.output
    assert "could not be written to the cache folder" in res.output and "built in" not in res.output


# -- one lazy group mechanism for `refpose` and `refpose bop` --------------------------------------
def test_help_is_fast_and_imports_no_heavy_package():
    code = ("import sys\nfrom cli.main import cli\n"
            "try:\n    cli(['--help'], prog_name='refpose')\nexcept SystemExit:\n    pass\n"
            "heavy = {'torch', 'cv2', 'numpy', 'onnxruntime', 'moderngl', 'trimesh'}\n"
            "print('HEAVY', sorted(m for m in sys.modules if m.split('.')[0] in heavy))\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60,
                         check=True).stdout
    assert "HEAVY []" in out
    for name in ("demo", "estimate", "templates", "synth", "bop", "bench"):
        assert re.search(rf"^  {name}\s", out, re.M), name


def test_both_groups_use_the_one_lazy_mechanism():
    from cli.bop import bop
    from cli.options import LazyGroup

    assert isinstance(cli, LazyGroup) and isinstance(bop, LazyGroup)
    assert "estimate" in bop.list_commands(click.Context(bop))


def test_lazy_group_leaves_out_missing_modules_and_packages():
    from cli.options import LazyGroup

    @click.group(cls=LazyGroup, lazy_subcommands={
        "bench": ("bench", "bench"),
        "ghost": ("no_such_cli_module", "ghost"),
        "heavy": ("bench", "bench", ("no_such_package_refpose_test",)),
    })
    def group():
        """A test group."""

    runner = CliRunner()
    res = runner.invoke(group, ["--help"])
    assert res.exit_code == 0
    assert "bench" in res.output and "ghost" not in res.output and "heavy" not in res.output
    res = runner.invoke(group, ["ghost"])
    assert res.exit_code == 2 and "No such command 'ghost'" in res.output
    res = runner.invoke(group, ["heavy"])
    assert res.exit_code == 2 and "needs the optional package(s) no_such_package_refpose_test" in res.output


def test_train_is_absent_without_torch():
    import importlib.util

    if importlib.util.find_spec("torch") is not None and importlib.util.find_spec("onnx") is not None:
        pytest.skip("torch and onnx are installed: train is present")
    res = CliRunner().invoke(cli, ["--help"])
    assert res.exit_code == 0 and not re.search(r"^  train\s", res.output, re.M)
    res = CliRunner().invoke(cli, ["train", "classifier", "--smoke", "--out", "x"])
    assert res.exit_code == 2 and "pip install 'refpose-cv[train]'" in res.output


def test_shared_options_are_declared_once():
    """--templates, --selector, --mesh-units, --cache, --split, --targets, --max-images: in cli/options.py only."""
    for source in sorted((ROOT / "cli").glob("*.py")):
        if source.name == "options.py":
            continue
        text = source.read_text()
        for flag in ("--templates", "--selector", "--mesh-units", "--cache", "--split", "--targets", "--max-images"):
            assert f'option("{flag}"' not in text, f"{source.name} declares {flag} itself"
    # and every command that has one of them gets the same type
    types = {}

    def walk(cmd):
        for p in cmd.params:
            if p.opts and p.opts[0] in ("--templates", "--selector", "--mesh-units"):
                types.setdefault(p.opts[0], set()).add(repr(p.type))
        if isinstance(cmd, click.Group):
            for name in cmd.list_commands(click.Context(cmd)):
                walk(cmd.get_command(click.Context(cmd), name))

    walk(cli)
    assert set(types) == {"--templates", "--selector", "--mesh-units"}
    assert all(len(v) == 1 for v in types.values()), types


def test_templates_creates_a_missing_cache_folder(tmp_path):
    """A cache folder that does not exist yet passes the check and is then created by the writer."""
    mesh = str(demo_dataset_dir() / "models" / "obj_000001.ply")
    cache = tmp_path / "not" / "yet"
    res = CliRunner().invoke(cli, ["templates", mesh, "--out", str(cache), "--templates", "8"])
    assert res.exit_code == 0, res.output
    assert len(list(cache.glob("*-kp-*.npz"))) == 1 and len(list(cache.glob("*.npz"))) == 2  # keypoints, bank
