"""The batch runner (refpose_cv.bop.run) through ``refpose bop estimate``: a bad file fails its own image or
detection and the run goes on; an interrupted run keeps what it finished and resumes to the same CSV."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli
from refpose_cv.bop.detections import read_cnos_detections, rle_to_mask
from refpose_cv.errors import DatasetError

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--templates", "8", "--hypotheses", "1", "--iterations", "0"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("runner_cache"))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """3 images of 2 procedural objects, 2 per image (6 targets)."""
    ds = tmp_path_factory.mktemp("runner") / "ds"
    res = CliRunner().invoke(cli, ["synth", str(ds), "--procedural", "2", "--images", "3", "--objects-per-image", "2",
                                   "--width", "320", "--height", "240", "--seed", "5"])
    assert res.exit_code == 0, res.output
    return ds


def _copy(dataset, tmp_path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(dataset, dst)
    return dst


def _estimate(ds, out, cache, *extra):
    return CliRunner().invoke(cli, ["bop", "estimate", str(ds), "--out", str(out), "--cache", cache, *FAST, *extra])


def _rows(csv: Path) -> list:
    """(scene, image, object, score, R, t) of each row, without the time column."""
    return [tuple(line.split(",")[:6]) for line in csv.read_text().splitlines()[1:]]


def _scene_json(ds: Path, name: str) -> tuple:
    path = ds / "test" / "000000" / name
    return path, json.loads(path.read_text())


# -- per-image problems are failures of that image -------------------------------------------------
def _missing_scene(ds):
    path = ds / "test_targets_bop19.json"
    targets = json.loads(path.read_text())
    path.write_text(json.dumps(targets + [{"scene_id": 7, "im_id": 0, "obj_id": 1, "inst_count": 1}]))
    return (7, 0), "scene 7", 6


def _empty_mask(ds):
    (ds / "test/000000/mask_visib/000001_000000.png").write_bytes(b"")
    return (0, 1), "mask", 5


def _corrupt_mask(ds):
    (ds / "test/000000/mask_visib/000001_000001.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(200)))
    return (0, 1), "mask", 5


def _bad_box(ds):
    path, info = _scene_json(ds, "scene_gt_info.json")
    info["2"][0]["bbox_visib"] = ["left", 10, 20, 30]
    path.write_text(json.dumps(info))
    return (0, 2), "bbox_visib", 4


@pytest.mark.parametrize("damage", [_missing_scene, _empty_mask, _corrupt_mask, _bad_box],
                         ids=["missing-scene", "empty-mask", "corrupt-mask", "non-numeric-box"])
def test_a_bad_file_fails_its_image_and_the_run_goes_on(dataset, tmp_path, cache, damage):
    ds = _copy(dataset, tmp_path)
    (bad_scene, bad_im), what, n_rows = damage(ds)
    out = tmp_path / "res.csv"
    res = _estimate(ds, out, cache)
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "res.csv.report.json").read_text())
    assert report["complete"] is True
    failed = [f for f in report["failures"] if (f["scene_id"], f["im_id"]) == (bad_scene, bad_im)]
    assert failed and all(what in f["reason"] for f in failed), report["failures"]
    assert len(_rows(out)) == n_rows  # every target of the other images (and the other object) estimated


# -- CNOS detections ---------------------------------------------------------------------------------
def _rle(mask: np.ndarray) -> dict:
    """COCO RLE (column-major, list counts) of a bool mask."""
    counts, value, run = [], False, 0
    for v in mask.T.reshape(-1):
        if bool(v) != value:
            counts.append(run)
            value, run = not value, 0
        run += 1
    counts.append(run)
    return {"size": list(mask.shape), "counts": counts}


def _cnos_file(ds: Path, path: Path, edit=None) -> Path:
    """Detections of every GT instance (visible box and mask), with ``edit(entries)`` applied."""
    _, gt = _scene_json(ds, "scene_gt.json")
    _, info = _scene_json(ds, "scene_gt_info.json")
    entries = []
    for im, insts in gt.items():
        for k, g in enumerate(insts):
            mask = cv2.imread(str(ds / f"test/000000/mask_visib/{int(im):06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            entries.append({"scene_id": 0, "image_id": int(im), "category_id": g["obj_id"],
                            "bbox": info[im][k]["bbox_visib"], "score": 0.9, "segmentation": _rle(mask)})
    if edit is not None:
        edit(entries)
    path.write_text(json.dumps(entries))
    return path


def test_rle_helper_round_trips(dataset):
    m = cv2.imread(str(dataset / "test/000000/mask_visib/000000_000000.png"), cv2.IMREAD_UNCHANGED) > 0
    np.testing.assert_array_equal(rle_to_mask(_rle(m)), m)


def _float_counts(entries):
    entries[0]["segmentation"]["counts"][0] += 0.5


def _garbage_string(entries):
    entries[0]["segmentation"]["counts"] = "abc"  # the last character asks for more characters


def _nan_score(entries):
    entries[0]["score"] = float("nan")


@pytest.mark.parametrize("edit", [_float_counts, _garbage_string, _nan_score],
                         ids=["float-counts", "garbage-rle-string", "nan-score"])
def test_a_bad_cnos_detection_fails_alone(dataset, tmp_path, cache, edit):
    dets = _cnos_file(dataset, tmp_path / "dets.json", edit)
    out = tmp_path / "res.csv"
    res = _estimate(dataset, out, cache, "--detections", str(dets))
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "res.csv.report.json").read_text())
    first = json.loads(dets.read_text())[0]
    failed = [f for f in report["failures"] if (f["im_id"], f["obj_id"]) == (first["image_id"], first["category_id"])]
    assert len(failed) == 1 and ("segmentation" in failed[0]["reason"] or "score" in failed[0]["reason"]), failed
    assert len(_rows(out)) == 5  # every other detection gave its row
    assert all(math.isfinite(float(r[3])) for r in _rows(out))


def test_nan_score_and_float_counts_are_rejected_when_read(dataset, tmp_path):
    for edit, what in ((_nan_score, "score"), (_float_counts, "segmentation")):
        path = _cnos_file(dataset, tmp_path / "d.json", edit)
        with pytest.raises(DatasetError, match=what):
            read_cnos_detections(path)
        rejected = []
        dets = read_cnos_detections(path, rejected=rejected)
        assert len(rejected) == 1 and rejected[0]["index"] == 0 and what in rejected[0]["reason"]
        assert sum(len(v) for v in dets.values()) == 5


def test_garbage_rle_string_is_a_dataset_error():
    with pytest.raises(DatasetError, match="segmentation"):
        rle_to_mask({"size": [4, 4], "counts": "abc"})
    with pytest.raises(DatasetError, match="segmentation"):
        rle_to_mask({"size": [4, 4], "counts": "\x01\x02"})


# -- interruption and resume ------------------------------------------------------------------------
def _spawn(ds, out, cache, *extra) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "cli", "bop", "estimate", str(ds), "--out", str(out), "--cache",
                             cache, *FAST, *extra], cwd=str(ROOT), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for_images(proc, journal: Path, n: int, timeout: float = 240.0) -> None:
    """Wait until ``n`` images are journalled (the journal's first line holds the settings)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if journal.is_file() and len(journal.read_text().splitlines()) >= n + 1:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError("the run did not journal its images in time")


def test_sigkill_then_resume_gives_the_uninterrupted_csv(dataset, tmp_path, cache):
    ref = tmp_path / "ref.csv"
    assert _estimate(dataset, ref, cache).exit_code == 0
    out = tmp_path / "res.csv"
    proc = _spawn(dataset, out, cache)
    _wait_for_images(proc, Path(str(out) + ".partial.jsonl"), 1)
    proc.kill()
    proc.wait()
    assert not out.exists() and Path(str(out) + ".partial").is_file()  # never a partial file under the final name
    res = _estimate(dataset, out, cache, "--resume")
    assert res.exit_code == 0, res.output
    assert _rows(out) == _rows(ref)  # every row once, the same poses and scores
    report = json.loads((tmp_path / "res.csv.report.json").read_text())
    assert report["complete"] is True and report["n_images_resumed"] >= 1 and report["n_images_done"] == 3
    assert not Path(str(out) + ".partial").exists() and not Path(str(out) + ".partial.jsonl").exists()


def test_sigterm_keeps_the_complete_file_and_says_how_to_resume(dataset, tmp_path, cache):
    out = tmp_path / "res.csv"
    assert _estimate(dataset, out, cache).exit_code == 0
    before = out.read_bytes()
    proc = _spawn(dataset, out, cache)
    _wait_for_images(proc, Path(str(out) + ".partial.jsonl"), 1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode not in (0, None) and proc.returncode > 0, err  # exited non-zero, not killed
    assert "--resume" in err
    assert out.read_bytes() == before  # the interrupted run did not replace the complete file
    report = json.loads((tmp_path / "res.csv.report.json").read_text())
    assert report["complete"] is False and 1 <= report["n_images_done"] < 3


def test_resume_refuses_a_journal_of_other_settings(dataset, tmp_path, cache):
    out = tmp_path / "res.csv"
    proc = _spawn(dataset, out, cache)
    _wait_for_images(proc, Path(str(out) + ".partial.jsonl"), 1)
    proc.kill()
    proc.wait()
    res = CliRunner().invoke(cli, ["bop", "estimate", str(dataset), "--out", str(out), "--cache", cache,
                                   "--templates", "16", "--hypotheses", "1", "--iterations", "0", "--resume"])
    assert res.exit_code != 0 and "other settings" in res.output
