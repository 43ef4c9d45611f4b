"""`refpose bop eval` on bad results files: non-rotations, empty files, rows of scenes the dataset does not have."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli
from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.bop.evaluate import evaluate_bop19
from refpose_cv.bop.results import PoseEstimate, ResultsError, read_bop_results, write_bop_results
from refpose_cv.samples import demo_dataset_dir

DEMO = demo_dataset_dir()


def _gt_estimates(time=1.0):
    """The ground truth of the shipped demo set as estimates (AR 1)."""
    ds = read_bop_dataset(DEMO)
    scene = ds.load_scene(0)
    return [PoseEstimate(0, im.im_id, g.obj_id, 1.0, g.R, g.t, time)
            for im in scene.images.values() for g in im.gt]


def _row(R, t=(0.0, 0.0, 500.0)):
    return "0,0,1,0.9," + " ".join(repr(float(v)) for v in np.ravel(R)) + "," + " ".join(map(str, t)) + ",1.0"


@pytest.mark.parametrize("R, message", [
    (1.01 * np.eye(3), "not orthonormal"),
    (np.diag([1.0, 1.0, 0.5]), "not orthonormal"),
    (np.ones((3, 3)), "not orthonormal"),
    (np.diag([1.0, 1.0, -1.0]), "a reflection"),
])
def test_results_reader_rejects_non_rotations_with_file_and_line(R, message, tmp_path):
    f = tmp_path / "r.csv"
    f.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + _row(np.eye(3)) + "\n" + _row(R) + "\n")
    with pytest.raises(ResultsError, match=rf"r.csv line 3: .*{message}"):
        read_bop_results(f)


def test_results_reader_accepts_rounded_rotations(tmp_path):
    a = np.radians(33.0)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    f = tmp_path / "r.csv"
    f.write_text(_row(np.round(R, 4)) + "\n")  # 4 decimals: ||R^T R - I|| ~ 1e-4
    (est,) = read_bop_results(f)
    np.testing.assert_allclose(est.R, np.round(R, 4))


def test_empty_results_file(tmp_path):
    f = tmp_path / "empty.csv"
    f.write_bytes(b"")
    with pytest.raises(ResultsError, match=r"empty.csv: empty results file"):
        read_bop_results(f)
    f.write_text("\n  \n")
    with pytest.raises(ResultsError, match="empty results file"):
        read_bop_results(f)
    header_only = write_bop_results(tmp_path / "none.csv", [])
    assert read_bop_results(header_only) == []  # a run with no estimate is a valid file


def test_cli_bop_eval_says_empty_and_names_the_bad_line(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    runner = CliRunner()
    res = runner.invoke(cli, ["bop", "eval", str(DEMO), str(empty), "--no-progress"])
    assert res.exit_code == 1 and "empty results file" in res.output, res.output
    bad = tmp_path / "bad.csv"
    bad.write_text(_row(2.0 * np.eye(3)) + "\n")
    res = runner.invoke(cli, ["bop", "eval", str(DEMO), str(bad), "--no-progress"])
    assert res.exit_code == 1 and "bad.csv line 1: R is not orthonormal" in res.output, res.output


def test_rows_of_unknown_scenes_are_ignored_with_a_warning_and_left_out_of_the_timing(tmp_path, caplog):
    ds = read_bop_dataset(DEMO)
    good = _gt_estimates(time=1.0)
    stray = [PoseEstimate(99, 0, 1, 1.0, np.eye(3), [0.0, 0.0, 500.0], 50.0),
             PoseEstimate(99, 1, 2, 1.0, np.eye(3), [0.0, 0.0, 500.0], 30.0)]
    with caplog.at_level(logging.WARNING, logger="refpose_cv.bop.evaluate"):
        scores = evaluate_bop19(ds, good + stray, with_vsd=False, progress=False)
    assert scores.ar == pytest.approx(1.0)
    assert scores.mean_time_per_image == pytest.approx(1.0)  # not (4 * 1 + 50 + 30) / 6
    assert any("2 estimates of scenes [99]" in r.getMessage() for r in caplog.records)
    assert any("scenes [99]" in n for n in scores.notes)
    csv = write_bop_results(tmp_path / "r.csv", good + stray)
    res = CliRunner().invoke(cli, ["bop", "eval", str(DEMO), str(csv), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "mean time per image: 1.000 s" in res.output and "scenes [99]" in res.output


def test_results_file_that_is_not_text(tmp_path):
    f = tmp_path / "r.csv"
    f.write_bytes(b"scene_id,im_id,obj_id,score,R,t,time\n\xff\xfe\x00\x81garbage\n")
    with pytest.raises(ResultsError, match=r"r.csv line 2: not UTF-8 text"):
        read_bop_results(f)
