"""`refpose estimate`'s input files: clear errors naming the file, the key and the expected form; per-image failures."""

from __future__ import annotations

import json
import shutil

import pytest
from click.testing import CliRunner

from cli.main import cli
from refpose_cv.errors import DatasetError
from refpose_cv.inputs import read_folder
from refpose_cv.samples import demo_dataset_dir

DEMO = demo_dataset_dir()
K = json.loads((DEMO / "test/000000/scene_camera.json").read_text())["0"]["cam_K"]
GOOD = {"label": "block", "bbox": [100, 100, 80, 60]}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("tplcache"))


def _folder(root, detections, camera=None, images=("a.png", "b.png")):
    """A generic-layout folder: images/ (copies of a demo image), camera.json, detections.json, meshes/block.ply."""
    (root / "images").mkdir(parents=True)
    (root / "meshes").mkdir()
    for name in images:
        shutil.copy(DEMO / "test/000000/rgb/000000.png", root / "images" / name)
    shutil.copy(DEMO / "models" / "obj_000003.ply", root / "meshes" / "block.ply")
    shutil.copy(DEMO / "models" / "obj_000003.png", root / "meshes" / "obj_000003.png")
    (root / "camera.json").write_text(json.dumps({"K": K} if camera is None else camera))
    (root / "detections.json").write_text(json.dumps(detections))
    return root


# (detections.json content, words the message must contain: the key and the expected form)
BAD_DETECTIONS = {
    "bbox_modal of 3 numbers": ({"a.png": [{"label": "block", "bbox_modal": [1, 2, 3]}]},
                                ["'bbox_modal'", "[xmin, ymin, xmax, ymax]", "[1, 2, 3]"]),
    "bbox_modal of strings": ({"a.png": [{"label": "block", "bbox_modal": ["1", "2", "30", "40"]}]},
                              ["'bbox_modal'", "[xmin, ymin, xmax, ymax]", "4 numbers"]),
    "bbox_modal null": ({"a.png": [{"label": "block", "bbox_modal": None}]},
                        ["'bbox_modal'", "[xmin, ymin, xmax, ymax]", "got null"]),
    "bbox_modal inverted": ({"a.png": [{"label": "block", "bbox_modal": [50, 50, 10, 90]}]},
                            ["'bbox_modal'", "xmax > xmin"]),
    "generic bbox of strings": ({"a.png": [{"label": "block", "bbox": ["a", "b", "c", "d"]}]},
                                ["'bbox'", "[x, y, w, h]", "4 numbers"]),
    "bbox with zero width": ({"a.png": [{"label": "block", "bbox": [1, 2, 0, 4]}]}, ["'bbox'", "w > 0"]),
    "non-numeric score": ({"a.png": [dict(GOOD, score="high")]}, ["'score'", "finite number", '"high"']),
    "null score": ({"a.png": [dict(GOOD, score=None)]}, ["'score'", "finite number"]),
    "detections that are numbers": ({"a.png": [1, 2]}, ["[0]", "expected a detection object", "got 1"]),
    "detection list that is a string": ({"a.png": "block"}, ["expected a list of detections"]),
    "list layout of numbers": ([1, 2], ["[0]", "'image'"]),
    "label missing": ({"a.png": [{"bbox": [1, 2, 3, 4]}]}, ["'label'", "mesh name"]),
}


@pytest.mark.parametrize("case", sorted(BAD_DETECTIONS))
def test_malformed_detections_name_file_key_and_form(case, tmp_path):
    detections, words = BAD_DETECTIONS[case]
    src = _folder(tmp_path / "job", detections)
    res = CliRunner().invoke(cli, ["estimate", str(src), "--out", str(tmp_path / "out")])
    assert res.exit_code == 1, res.output
    assert f"{src / 'detections.json'}" in res.output and "Traceback" not in res.output
    for w in words:
        assert w in res.output, (w, res.output)
    assert res.exception is None or isinstance(res.exception, SystemExit)  # a click error, not a crash


@pytest.mark.parametrize("detections, message", [
    ({}, "no detections at all (the file holds an empty object)"),
    ([], "no detections at all (the file holds an empty list)"),
    ({"a.png": [], "b.png": []}, "no detections at all (the file holds an empty list for every image)"),
    ({"c.png": [GOOD], "d.png": [GOOD]}, "its image names 'c.png', 'd.png' match no image in"),
    ([dict(GOOD, image="c.png")], "its image names 'c.png' match no image in"),
])
def test_no_detection_to_run_says_so(detections, message, tmp_path):
    src = _folder(tmp_path / "job", detections)
    res = CliRunner().invoke(cli, ["estimate", str(src), "--out", str(tmp_path / "out")])
    assert res.exit_code == 1
    assert message in res.output and "at least one mesh" not in res.output, res.output


def test_megapose_layout_with_empty_object_list(tmp_path):
    src = tmp_path / "mp"
    (src / "inputs").mkdir(parents=True)
    shutil.copy(DEMO / "test/000000/rgb/000000.png", src / "image_rgb.png")
    (src / "camera_data.json").write_text(json.dumps({"K": K, "resolution": [480, 640]}))
    (src / "inputs" / "object_data.json").write_text("[]")
    res = CliRunner().invoke(cli, ["estimate", str(src), "--out", str(tmp_path / "out")])
    assert res.exit_code == 1 and "object_data.json: the detection list is empty" in res.output, res.output


def test_read_folder_carries_per_image_problems(tmp_path):
    src = _folder(tmp_path / "job", {"a.png": [GOOD], "b.png": [GOOD], "ghost.png": [GOOD]},
                  camera={"a.png": {"K": K}, "b.png": {"f": 500}})
    jobs = {j.image_path.name: j for j in read_folder(src)}
    assert set(jobs) == {"a.png", "b.png", "ghost.png"}
    assert jobs["a.png"].error is None and jobs["a.png"].K.shape == (3, 3)
    assert jobs["b.png"].K is None and "no 'K' for image 'b.png'" in jobs["b.png"].error
    assert jobs["ghost.png"].K is None and "names image 'ghost.png', which is not in" in jobs["ghost.png"].error
    with pytest.raises(DatasetError, match="no 'K' for image 'b.png'"):
        jobs["b.png"].load_image()
    assert jobs["a.png"].load_image().shape == (480, 640, 3)


def test_read_folder_without_any_k_fails_as_a_whole(tmp_path):
    src = _folder(tmp_path / "job", {"a.png": [GOOD]}, camera={"x.png": {"K": K}})
    with pytest.raises(DatasetError, match="no usable 'K' for any of the 2 images"):
        read_folder(src)


def test_estimate_fails_only_the_image_without_k_and_reports_missing_images(tmp_path, cache):
    gt = json.loads((DEMO / "test/000000/scene_gt_info.json").read_text())["0"]
    objs = json.loads((DEMO / "test/000000/scene_gt.json").read_text())["0"]
    bbox = next(i["bbox_visib"] for i, o in zip(gt, objs) if o["obj_id"] == 3)
    dets = [{"label": "block", "bbox": bbox}]
    src = _folder(tmp_path / "job", {"a.png": dets, "b.png": dets, "ghost.png": dets},
                  camera={"a.png": {"K": K}})
    res = CliRunner().invoke(cli, ["estimate", str(src), "--out", str(tmp_path / "out"), "--cache", cache,
                                   "--no-overlay"])
    assert res.exit_code == 0, res.output
    recs = {r["image"].split("/")[-1]: r for r in json.loads((tmp_path / "out/poses.json").read_text())["results"]}
    assert set(recs) == {"a.png", "b.png", "ghost.png"}
    assert "error" not in recs["a.png"] and recs["a.png"]["objects"][0]["success"]
    assert "no 'K' for image 'b.png'" in recs["b.png"]["error"] and recs["b.png"]["K"] is None
    assert "names image 'ghost.png', which is not in" in recs["ghost.png"]["error"]
    assert "1 poses, 2 failures" in res.output


def test_undecodable_json_and_huge_numbers_are_clear_errors(tmp_path):
    src = _folder(tmp_path / "job", {"a.png": [{"label": "block", "bbox": [10**400, 1, 2, 3]}]})
    res = CliRunner().invoke(cli, ["estimate", str(src), "--out", str(tmp_path / "out")])
    assert res.exit_code == 1 and "'bbox' must be [x, y, w, h] (4 numbers" in res.output, res.output
    (src / "camera.json").write_bytes(b"\xff\xfe\x00garbage")
    res = CliRunner().invoke(cli, ["estimate", str(src), "--out", str(tmp_path / "out")])
    assert res.exit_code == 1 and "camera.json" in res.output and "is not valid JSON" in res.output, res.output
