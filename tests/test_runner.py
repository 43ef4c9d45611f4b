"""The batch runner (refpose_cv.bop.run) through ``refpose bop estimate``: a bad file fails its own image or
detection and the run goes on; an interrupted run keeps what it finished and resumes to the same CSV."""

from __future__ import annotations

import json
import math
import shutil
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli
from refpose_cv.bop.detections import read_cnos_detections, rle_to_mask
from refpose_cv.errors import DatasetError

from helpers import spawn_bop_estimate, wait_for_journal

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


def test_sigkill_then_resume_gives_the_uninterrupted_csv(dataset, tmp_path, cache):
    ref = tmp_path / "ref.csv"
    assert _estimate(dataset, ref, cache).exit_code == 0
    out = tmp_path / "res.csv"
    proc = spawn_bop_estimate(dataset, out, cache, *FAST)
    wait_for_journal(proc, Path(str(out) + ".partial.jsonl"), 1)
    proc.kill()
    proc.wait()
    assert not out.exists() and Path(str(out) + ".partial").is_file()  # never a partial file under the final name
    res = _estimate(dataset, out, cache, "--resume")
    assert res.exit_code == 0, res.output
    assert _rows(out) == _rows(ref)  # every row once, the same poses and scores
    report = json.loads((tmp_path / "res.csv.report.json").read_text())
    assert report["complete"] is True and report["n_images_resumed"] >= 1 and report["n_images_done"] == 3
    assert not Path(str(out) + ".partial").exists() and not Path(str(out) + ".partial.jsonl").exists()
    res = _estimate(dataset, out, cache, "--resume")  # resuming a complete CSV keeps its images: nothing to do
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "res.csv.report.json").read_text())
    assert report["n_images_resumed"] == 3 and report["complete"] is True and _rows(out) == _rows(ref)


def test_sigterm_keeps_the_complete_file_and_says_how_to_resume(dataset, tmp_path, cache):
    out = tmp_path / "res.csv"
    assert _estimate(dataset, out, cache).exit_code == 0
    before, report_before = out.read_bytes(), (tmp_path / "res.csv.report.json").read_bytes()
    proc = spawn_bop_estimate(dataset, out, cache, *FAST)
    wait_for_journal(proc, Path(str(out) + ".partial.jsonl"), 1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode not in (0, None) and proc.returncode > 0, err  # exited non-zero, not killed
    assert "--resume" in err
    assert out.read_bytes() == before  # the interrupted run did not replace the complete file, nor its report
    assert (tmp_path / "res.csv.report.json").read_bytes() == report_before
    report = json.loads((tmp_path / "res.csv.partial.report.json").read_text())
    assert report["complete"] is False and 1 <= report["n_images_done"] < 3
    res = _estimate(dataset, out, cache, "--resume")  # resuming it finishes and cleans up
    assert res.exit_code == 0 and not list(tmp_path.glob("res.csv.partial*"))
    assert json.loads((tmp_path / "res.csv.report.json").read_text())["complete"] is True


def test_resume_refuses_a_journal_of_other_settings(dataset, tmp_path, cache):
    out = tmp_path / "res.csv"
    proc = spawn_bop_estimate(dataset, out, cache, *FAST)
    wait_for_journal(proc, Path(str(out) + ".partial.jsonl"), 1)
    proc.kill()
    proc.wait()
    res = CliRunner().invoke(cli, ["bop", "estimate", str(dataset), "--out", str(out), "--cache", cache,
                                   "--templates", "16", "--hypotheses", "1", "--iterations", "0", "--resume"])
    assert res.exit_code != 0 and "other settings" in res.output


# -- the runner's API and the one matcher -----------------------------------------------------------------
def test_tasks_and_records_pickle_for_other_schedulers(dataset):
    """Tasks built from BOP targets travel to worker processes (one estimator per worker): they pickle."""
    import functools
    import pickle

    from refpose_cv.bop.dataset import read_bop_dataset
    from refpose_cv.bop.run import DetectionRecord, ImageTask, _targets_by_image, bop_image_tasks, estimate_image

    ds = read_bop_dataset(dataset)
    by_image = _targets_by_image(ds, None)
    tasks = list(bop_image_tasks(ds, by_image, sorted(by_image)))
    back = pickle.loads(pickle.dumps(tasks))
    assert [t.key for t in back] == [(0, 0), (0, 1), (0, 2)]
    np.testing.assert_array_equal(back[0].load_image(), tasks[0].load_image())
    assert [d.bbox.tolist() for d in back[1].requests[0].load_detections()] == \
        [d.bbox.tolist() for d in tasks[1].requests[0].load_detections()]

    class Unused:  # never called: the image cannot be read
        def estimate(self, *a, **k):
            raise AssertionError("estimate must not be called without an image")

    broken = ImageTask("x.png", np.eye(3), functools.partial(_raise_image_error, "x.png"), tasks[0].requests)
    res = estimate_image(broken, Unused())
    assert res.error and len(res.records) == 2 and not any(r.success for r in res.records)
    assert all(isinstance(r, DetectionRecord) and "x.png" in r.reason and r.image_seconds >= 0 for r in res.records)
    pickle.loads(pickle.dumps(res))


def _raise_image_error(path):
    from refpose_cv.errors import ImageError

    raise ImageError(f"image: could not decode {path}")


def _gt(gt_id, obj_id, R, t, visib):
    from refpose_cv.bop.dataset import GtInstance

    return GtInstance(gt_id, obj_id, np.asarray(R, float), np.asarray(t, float), visib)


def test_per_instance_errors_matches_greedily_with_symmetries():
    from types import SimpleNamespace

    from refpose_cv.bop.evaluate import per_instance_errors
    from refpose_cv.bop.symmetry import get_symmetry_transformations
    from refpose_cv.geometry import rotation_angle_deg

    # A box 100 x 60 x 20 mm, symmetric under 180 degrees about z.
    pts = np.array([[x, y, z] for x in (-50, 50) for y in (-30, 30) for z in (-10, 10)], float)
    flip = np.diag([-1.0, -1.0, 1.0])
    syms = get_symmetry_transformations({"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]})
    a = _gt(0, 1, np.eye(3), [0, 0, 500], 0.9)
    b = _gt(1, 1, np.eye(3), [80, 0, 600], None)  # no visib_fract: counts as fully visible, so first
    other = _gt(2, 2, np.eye(3), [0, 0, 400], 1.0)
    est = [SimpleNamespace(R=flip, t=np.array([1.0, 0, 500]), score=0.5),  # a, seen upside down
           SimpleNamespace(R=np.eye(3), t=np.array([80.0, 2, 600]), score=0.9)]  # b
    out = per_instance_errors([a, b, other], est, obj_id=1, diameter=120.0, pts=pts, syms=syms)
    assert [m.gt.gt_id for m in out] == [1, 0]  # most visible first, the unknown one as fully visible
    assert [m.estimate for m in out] == [1, 0]
    assert out[1].re_deg < 1e-6 and abs(out[1].te_mm - 1.0) < 1e-9  # the symmetric twin is not an error
    assert abs(out[0].mssd_rel - 2.0 / 120.0) < 1e-9
    plain = per_instance_errors([a], est[:1], obj_id=1, diameter=120.0, pts=pts)  # without the symmetry
    assert abs(plain[0].re_deg - rotation_angle_deg(np.eye(3), flip)) < 1e-9
    # inst_count: one instance wanted, the best-scored estimate only; an instance without an estimate is inf.
    one = per_instance_errors([a, b], est, obj_id=1, diameter=120.0, pts=pts, syms=syms, inst_count=1)
    assert len(one) == 1 and one[0].gt.gt_id == 1 and one[0].estimate == 1
    none = per_instance_errors([a], [], obj_id=1, diameter=120.0, pts=pts)
    assert none[0].estimate == -1 and np.isinf(none[0].mssd_rel)


def test_journal_ignores_torn_lines_and_unjournalled_rows(tmp_path):
    from refpose_cv.bop._journal import Journal
    from refpose_cv.bop.results import PoseEstimate
    from refpose_cv.errors import InputError

    def row(im, obj):
        return PoseEstimate(0, im, obj, 0.5, np.eye(3), [1.0, 2.0, 300.0 + obj], 0.25)

    keys = [(0, 0), (0, 1), (0, 2)]
    out = tmp_path / "r.csv"
    j = Journal(out, {"a": 1})
    assert j.start(resume=False, keys=keys) == {}
    j.add((0, 0), [row(0, 1), row(0, 2)], [], [{"total": 1.0}])
    j.add((0, 1), [row(1, 1)], [{"scene_id": 0, "im_id": 1, "obj_id": 2, "reason": "no detection"}], [])
    j.close()
    partial, log = Path(str(out) + ".partial"), Path(str(out) + ".partial.jsonl")
    with open(partial, "a") as fh:  # image 2: its rows written, then killed before its journal line ...
        fh.write("0,2,1,0.5,1 0 0 0 1 0 0 0 1,1 2 3,0.1\n0,2,2,0.5,1 0 0")  # ... in the middle of a row
    with open(log, "a") as fh:
        fh.write('{"key": [0, 2], "n_ro')
    with pytest.raises(InputError, match="other settings"):
        Journal(out, {"a": 2}).start(resume=True, keys=keys)
    j2 = Journal(out, {"a": 1})
    done = j2.start(resume=True, keys=keys)
    j2.close()
    assert sorted(done) == [(0, 0), (0, 1)]
    assert [e.obj_id for e in done[(0, 0)][0]] == [1, 2] and done[(0, 1)][1][0]["reason"] == "no detection"
    lines = partial.read_text().splitlines()
    assert len(lines) == 4 and not any(ln.startswith("0,2,") for ln in lines)  # header + 3 rows, no duplicates
    assert len(log.read_text().splitlines()) == 3  # settings + 2 images


def test_rle_of_a_huge_size_is_rejected_before_allocating():
    with pytest.raises(DatasetError, match="sum to 10"):
        rle_to_mask({"size": [10**6, 10**6], "counts": [4, 6]})
    with pytest.raises(DatasetError, match="non-negative"):
        rle_to_mask({"size": [2, 2], "counts": [5, -1]})


# -- COCO RLE through pycocotools, against the hand-written decoder it replaced ----------------------------
def _reference_counts_of_string(s: str) -> list:
    """The project's former decoder of COCO's compressed RLE strings (kept here as the reference only)."""
    counts, i = [], 0
    while i < len(s):
        x, k, more = 0, 0, True
        while more:
            c = ord(s[i]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            i += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def _reference_rle_to_mask(rle: dict) -> np.ndarray:
    """The project's former run painter (column-major COCO runs, background first)."""
    h, w = rle["size"]
    counts = rle["counts"]
    if isinstance(counts, (bytes, str)):
        counts = _reference_counts_of_string(counts.decode("ascii") if isinstance(counts, bytes) else counts)
    flat = np.zeros(h * w, dtype=bool)
    pos, val = 0, False
    for c in counts:
        if val:
            flat[pos: pos + c] = True
        pos += c
        val = not val
    return flat.reshape(w, h).T


def test_rle_decoding_matches_the_former_decoder_on_random_masks():
    from pycocotools import mask as coco_mask

    rng = np.random.default_rng(11)
    for n in range(40):
        h, w = (int(v) for v in rng.integers(1, 90, size=2))
        kind = n % 4
        if kind == 0:  # salt and pepper: many short runs
            m = rng.random((h, w)) < 0.5
        elif kind == 1:  # blobs: long runs, large deltas of both signs in the string code
            m = cv2.resize((rng.random((4, 4)) < 0.5).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        else:  # empty or full, and a mask starting with foreground
            m = np.zeros((h, w), bool) if kind == 2 else np.ones((h, w), bool)
            m[0, : w // 2] = kind == 2
        as_list = _rle(m)
        as_string = coco_mask.encode(np.asfortranarray(m.astype(np.uint8)))
        for rle in (as_list, as_string, {"size": [h, w], "counts": as_string["counts"].decode("ascii")}):
            ref = _reference_rle_to_mask(rle)
            got = rle_to_mask(rle)
            assert got.dtype == bool and got.shape == (h, w)
            np.testing.assert_array_equal(got, ref)
            np.testing.assert_array_equal(got, m)


def test_rle_strings_that_pycocotools_would_misread_are_rejected():
    from pycocotools import mask as coco_mask

    m = np.zeros((2, 3), np.uint8)
    m[1, 1] = 1
    short = coco_mask.encode(np.asfortranarray(m))["counts"]
    with pytest.raises(DatasetError, match="sum to 6, expected 9"):  # runs fall short: no uninitialised pixels
        rle_to_mask({"size": [3, 3], "counts": short})
    with pytest.raises(DatasetError, match="not a COCO compressed RLE string"):  # truncated: no read past its end
        rle_to_mask({"size": [2, 3], "counts": short.decode() + "a"})
    with pytest.raises(DatasetError, match="larger than COCO RLE can hold"):
        rle_to_mask({"size": [2**17, 2**16], "counts": [2**33]})
