"""BOP19 results files and BOP dataset reading."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from refpose_cv.bop.dataset import (
    BopTarget, read_bop_dataset, read_targets, targets_from_gt,
)
from refpose_cv.bop.results import (
    RESULTS_HEADER, PoseEstimate, ResultsError, image_times, mean_time_per_image, read_bop_results,
    write_bop_results,
)
from refpose_cv.errors import DatasetError, InputError

VECTORS = Path(__file__).resolve().parents[1] / ".." / "shared" / "testvectors"
MEGAPOSE_CSV = VECTORS / "megapose_lmo-test.csv"


def _random_estimates(rng, n_images=3, per_image=4):
    out = []
    for i in range(n_images):
        run_time = float(rng.uniform(0.1, 5.0))
        for _ in range(per_image):
            R, _ = cv2.Rodrigues(rng.normal(size=3))
            out.append(PoseEstimate(1, i, int(rng.integers(1, 10)), float(rng.random()), R,
                                    rng.normal(size=3) * 100 + [0, 0, 800], run_time))
    return out


# -- results -----------------------------------------------------------------------------
def test_results_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    ests = _random_estimates(rng)
    path = write_bop_results(tmp_path / "m_lmo-test.csv", ests)
    text = path.read_text()
    assert text.splitlines()[0] == RESULTS_HEADER
    back = read_bop_results(path)
    assert len(back) == len(ests)
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
    # The row layout the BOP toolkit parses: 7 comma fields, 9 and 3 space-separated numbers.
    fields = text.splitlines()[1].split(",")
    assert len(fields) == 7 and len(fields[4].split()) == 9 and len(fields[5].split()) == 3


def test_results_write_is_atomic_and_replaces(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "r.csv"
    path.write_text("old content")
    write_bop_results(path, _random_estimates(rng, 1, 2))
    assert path.read_text().startswith(RESULTS_HEADER)
    assert sorted(os.listdir(tmp_path)) == ["r.csv"]  # no temporary file left behind
    # A failing write leaves the old file untouched and no temporary behind.
    bad = PoseEstimate(1, 0, 1, 0.5, np.eye(3), [0, 0, np.nan], 1.0)
    with pytest.raises(ResultsError, match="non-finite"):
        write_bop_results(path, [bad])
    assert path.read_text().startswith(RESULTS_HEADER)
    assert sorted(os.listdir(tmp_path)) == ["r.csv"]
    with pytest.raises(ResultsError, match="folder"):
        write_bop_results(tmp_path / "missing" / "r.csv", [])


def test_results_pose_helpers():
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    e = PoseEstimate.from_pose(2, 5, 7, 0.9, T, time=0.25)
    np.testing.assert_array_equal(e.cam_from_obj, T)
    assert e.t.flags.writeable is False
    with pytest.raises(ResultsError):
        PoseEstimate(1, 1, 1, 1.0, np.eye(2), np.zeros(3))
    assert isinstance(ResultsError("x"), InputError)


def test_results_inconsistent_times_rejected(tmp_path):
    a = PoseEstimate(1, 0, 1, 0.5, np.eye(3), [0, 0, 100], 1.0)
    b = PoseEstimate(1, 0, 2, 0.5, np.eye(3), [0, 0, 100], 2.0)
    with pytest.raises(ResultsError, match="different times"):
        write_bop_results(tmp_path / "x.csv", [a, b])
    p = tmp_path / "y.csv"
    row = "1,0,{},0.5,1 0 0 0 1 0 0 0 1,0 0 100,{}\n"
    p.write_text(RESULTS_HEADER + "\n" + row.format(1, 1.0) + row.format(2, 2.0))
    with pytest.raises(ResultsError, match="scene 1 image 0"):
        read_bop_results(p)
    assert len(read_bop_results(p, check_times=False)) == 2
    assert image_times([a]) == {(1, 0): 1.0}
    assert mean_time_per_image([]) is None
    assert mean_time_per_image([PoseEstimate(1, 0, 1, 0.5, np.eye(3), [0, 0, 1], -1)]) is None


@pytest.mark.parametrize("line, match", [
    ("1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 100", "7 comma-separated"),
    ("1,0,1,0.5,1 0 0 0 1 0 0 0,0 0 100,1", "R must hold 9"),
    ("1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0,1", "t must hold 3"),
    ("1,x,1,0.5,1 0 0 0 1 0 0 0 1,0 0 100,1", "line 2"),
])
def test_results_malformed_lines(tmp_path, line, match):
    p = tmp_path / "bad.csv"
    p.write_text(RESULTS_HEADER + "\n" + line + "\n")
    with pytest.raises(ResultsError, match=match):
        read_bop_results(p)


def test_results_missing_file(tmp_path):
    with pytest.raises(ResultsError, match="not found"):
        read_bop_results(tmp_path / "nope.csv")


def test_results_without_header_and_crlf(tmp_path):
    p = tmp_path / "r.csv"
    p.write_bytes(b"3,4,5,0.25,1 0 0 0 1 0 0 0 1,1.5 2.5 300,0.5\r\n\r\n")
    (e,) = read_bop_results(p)
    assert (e.scene_id, e.im_id, e.obj_id, e.score, e.time) == (3, 4, 5, 0.25, 0.5)
    np.testing.assert_array_equal(e.t, [1.5, 2.5, 300])


@pytest.mark.skipif(not MEGAPOSE_CSV.is_file(), reason=f"test vector {MEGAPOSE_CSV} not found")
def test_megapose_lmo_results_file(tmp_path):
    ests = read_bop_results(MEGAPOSE_CSV)
    assert len(ests) == 1645
    times = image_times(ests)
    assert len(times) == 200
    # One time per image: every row of an image carries exactly that image's time.
    assert all(e.time == times[(e.scene_id, e.im_id)] for e in ests)
    assert mean_time_per_image(ests) == pytest.approx(np.mean(list(times.values())))
    assert {e.scene_id for e in ests} == {2}
    for e in ests[:50]:
        np.testing.assert_allclose(e.R @ e.R.T, np.eye(3), atol=1e-5)
        assert e.t[2] > 0
    # Round trip through our writer keeps every value.
    back = read_bop_results(write_bop_results(tmp_path / "megapose_lmo-test.csv", ests))
    assert all(np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and a.score == b.score
               for a, b in zip(ests, back))


# -- dataset -----------------------------------------------------------------------------
def _write_json(path: Path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _mini_dataset(root: Path, *, depth=True, gray=False):
    """A hand-written two-image dataset (no rendering): files only, to test the reader."""
    _write_json(root / "camera.json", {"width": 8, "height": 6, "fx": 10.0, "fy": 11.0, "cx": 4.0, "cy": 3.0,
                                       "depth_scale": 0.5})
    _write_json(root / "models" / "models_info.json", {
        "1": {"diameter": 50.0, "symmetries_discrete": [np.eye(4).ravel().tolist()]},
        "3": {"diameter": 80.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
    })
    (root / "models" / "obj_000001.ply").write_text("ply\n")
    sdir = root / "test" / "000002"
    K = [20.0, 0, 4, 0, 21.0, 3, 0, 0, 1]
    _write_json(sdir / "scene_camera.json", {"0": {"cam_K": K, "depth_scale": 0.1}, "5": {"cam_K": K}})
    gt = {"obj_id": 1, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [1, 2, 300]}
    _write_json(sdir / "scene_gt.json", {"0": [gt, dict(gt, obj_id=3)], "5": [gt]})
    info = {"bbox_obj": [1, 1, 3, 3], "bbox_visib": [1, 1, 2, 3], "px_count_visib": 6, "visib_fract": 0.75}
    _write_json(sdir / "scene_gt_info.json", {"0": [info, dict(info, visib_fract=0.05)], "5": [info]})
    im_dir = sdir / ("gray" if gray else "rgb")
    im_dir.mkdir()
    cv2.imwrite(str(im_dir / "000000.png"), np.full((6, 8, 3), 100, np.uint8))
    cv2.imwrite(str(im_dir / "000005.jpg"), np.full((6, 8, 3), 50, np.uint8))
    if depth:
        (sdir / "depth").mkdir()
        cv2.imwrite(str(sdir / "depth" / "000000.png"), np.full((6, 8), 3000, np.uint16))
    (sdir / "mask_visib").mkdir()
    cv2.imwrite(str(sdir / "mask_visib" / "000000_000001.png"), np.eye(6, 8, dtype=np.uint8) * 255)
    _write_json(root / "test_targets_bop19.json", [{"scene_id": 2, "im_id": 0, "obj_id": 1, "inst_count": 1}])
    return root


def test_read_dataset(tmp_path):
    ds = read_bop_dataset(_mini_dataset(tmp_path / "mini"))
    assert ds.name == "mini" and ds.split == "test" and ds.scene_ids == (2,)
    assert ds.camera.width == 8 and ds.camera.K[1, 1] == 11.0 and ds.camera.depth_scale == 0.5
    assert ds.obj_ids == (1, 3)
    assert ds.models_info[1].diameter == 50.0 and len(ds.models_info[1].symmetries_discrete) == 1
    assert ds.models_info[3].is_symmetric and not ds.models_info[3].symmetries_discrete
    assert ds.model_path(1).name == "obj_000001.ply"
    with pytest.raises(DatasetError, match="obj_000003.ply"):
        ds.model_path(3)
    scene = ds.load_scene(2)
    assert list(scene.images) == [0, 5] and scene.has_gt and scene.has_gt_info
    im0, im5 = scene.images[0], scene.images[5]
    assert im0.K[0, 0] == 20.0 and im0.depth_scale == 0.1 and im5.depth_scale == 0.5
    assert [g.obj_id for g in im0.gt] == [1, 3] and im0.gt[1].visib_fract == 0.05
    assert im0.gt[0].bbox_visib == (1, 1, 2, 3) and im0.gt[0].px_count_visib == 6
    np.testing.assert_array_equal(im0.gt[0].cam_from_obj[:3, 3], [1, 2, 300])
    assert im0.load_rgb().shape == (6, 8, 3) and im5.rgb_path.suffix == ".jpg"
    depth = im0.load_depth()
    assert depth.dtype == np.float32 and depth[0, 0] == pytest.approx(300.0)
    assert im0.has_depth and not im5.has_depth
    with pytest.raises(DatasetError, match="RGB-only"):
        im5.load_depth()
    mask = im0.load_mask_visib(1)
    assert mask.dtype == bool and mask.sum() == 6
    with pytest.raises(DatasetError, match="000000_000000.png"):
        im0.load_mask_visib(0)
    assert ds.load_targets() == (BopTarget(2, 0, 1, 1),)
    # Targets made from the GT keep instances at least 10 % visible.
    assert targets_from_gt(ds) == (BopTarget(2, 0, 1, 1), BopTarget(2, 5, 1, 1))


def test_read_dataset_gray_without_depth(tmp_path):
    ds = read_bop_dataset(_mini_dataset(tmp_path / "g", depth=False, gray=True))
    im = ds.load_scene(2).images[0]
    assert not im.has_depth and im.rgb_path.parent.name == "gray"
    assert im.load_rgb().shape == (6, 8, 3)


def test_dataset_errors_name_the_file(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        read_bop_dataset(tmp_path / "absent")
    root = _mini_dataset(tmp_path / "d")
    with pytest.raises(DatasetError, match="split folder not found.*test"):
        read_bop_dataset(root, split="val")
    os.remove(root / "camera.json")
    with pytest.raises(DatasetError, match="camera.json"):
        read_bop_dataset(root)
    root = _mini_dataset(tmp_path / "e")
    _write_json(root / "models" / "models_info.json", {"1": {"symmetries_discrete": []}})
    with pytest.raises(DatasetError, match="obj 1: missing field 'diameter'"):
        read_bop_dataset(root)
    root = _mini_dataset(tmp_path / "f")
    os.remove(root / "models" / "models_info.json")
    with pytest.raises(DatasetError, match="models_info.json"):
        read_bop_dataset(root)
    root = _mini_dataset(tmp_path / "g")
    gt_path = root / "test" / "000002" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    del gt["0"][0]["cam_t_m2c"]
    gt_path.write_text(json.dumps(gt))
    scene = read_bop_dataset(root).load_scene(2)  # a broken record fails its own image, named with the reason
    assert 0 not in scene.images and set(scene.image_errors) == {0}
    assert re.search(r"scene_gt.json image 0 instance 0: missing field 'cam_t_m2c'", scene.image_errors[0])
    root = _mini_dataset(tmp_path / "h")
    (root / "test" / "000002" / "scene_camera.json").write_text("{not json")
    with pytest.raises(DatasetError, match="scene_camera.json"):
        read_bop_dataset(root).load_scene(2)
    with pytest.raises(DatasetError, match="target 0: missing field 'inst_count'"):
        p = tmp_path / "t.json"
        _write_json(p, [{"scene_id": 1, "im_id": 0, "obj_id": 1}])
        read_targets(p)
    with pytest.raises(DatasetError, match="test_targets_bop19.json"):
        os.remove(root / "test_targets_bop19.json")
        read_bop_dataset(root).load_targets()
