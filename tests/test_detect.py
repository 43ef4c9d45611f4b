"""Estimation without a detection: LINE-2D box proposals over the whole image (real renders)."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli
from helpers import synthetic_query
from refpose_cv.crop import bbox_from_mask
from refpose_cv.detect import BoxCandidate, DetectConfig, box_iou, nms
from refpose_cv.errors import InputError, InputTypeError
from refpose_cv.estimator import PoseEstimator
from refpose_cv.geometry import rotation_angle_deg


def test_box_iou_and_nms():
    assert box_iou([0, 0, 10, 10], [0, 0, 10, 10]) == pytest.approx(1.0)
    assert box_iou([0, 0, 10, 10], [5, 0, 10, 10]) == pytest.approx(50 / 150)
    assert box_iou([0, 0, 10, 10], [20, 20, 5, 5]) == 0.0
    c = [BoxCandidate(np.array(b, float), s, 0, 1.0) for b, s in
         [([0, 0, 10, 10], 80), ([1, 0, 10, 10], 90), ([50, 50, 10, 10], 70), ([51, 50, 10, 10], 60)]]
    kept = nms(c, 0.4)
    assert [k.similarity for k in kept] == [90, 70]
    assert [k.similarity for k in nms(c, 0.4, limit=1)] == [90]
    assert nms([], 0.5) == []


def test_detect_config_errors():
    with pytest.raises(InputError, match="min_size"):
        DetectConfig(min_size=0.5, max_size=0.2)
    with pytest.raises(InputError, match="candidates"):
        DetectConfig(candidates=0)
    with pytest.raises(InputTypeError, match="line2d"):
        DetectConfig(line2d=3)


def test_object_found_without_a_box(renderer, box_mesh, tmp_path):
    """The textured box over a photograph, no box and no mask: the kept LINE-2D box overlaps the true one
    (IoU >= 0.5) and the pose is within 5 degrees and 10 mm."""
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(4))
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path) as est:
        found = est.detect(img, K)  # what estimate(img, K) returns the result of (the CLI test below goes that way)
    assert found.result.success and found.chosen is not None
    assert box_iou(found.chosen.bbox, bbox_from_mask(mask)) >= 0.5
    assert rotation_angle_deg(found.result.R, T[:3, :3]) < 5.0
    assert np.linalg.norm(found.result.t - T[:3, 3]) < 10.0
    assert 1 <= len(found.scores) <= DetectConfig().candidates and max(found.scores) == found.result.score
    assert {"detection", "detection_templates", "total"} <= set(found.result.timings)


def test_bop_estimate_without_detections(tmp_path):
    """``refpose bop estimate --detections none`` on a one-image synthetic BOP set writes a CSV that bop eval reads."""
    ds = tmp_path / "ds"
    r = CliRunner().invoke(cli, ["synth", str(ds), "--procedural", "1", "--images", "1", "--objects-per-image", "1",
                                 "--width", "320", "--height", "240", "--seed", "3"])
    assert r.exit_code == 0, r.output
    csv = tmp_path / "none.csv"
    r = CliRunner().invoke(cli, ["bop", "estimate", str(ds), "--detections", "none", "--out", str(csv),
                                 "--cache", str(tmp_path / "cache"), "--hypotheses", "2"])
    assert r.exit_code == 0, r.output
    assert "1 estimates for 1 targets" in r.output
    ev = CliRunner().invoke(cli, ["bop", "eval", str(ds), str(csv), "--no-progress"])
    assert ev.exit_code == 0 and ev.output.startswith("AR: "), ev.output
    bad = CliRunner().invoke(cli, ["bop", "estimate", str(ds), "--detections", "nothing", "--out", str(csv)])
    assert bad.exit_code != 0 and "'none'" in bad.output


def test_estimate_folder_without_detections(renderer, box_mesh, tmp_path):
    """``refpose estimate FOLDER --detections none``: no detections.json, every mesh searched in every image."""
    import cv2
    import json

    from refpose_cv.synth.writer import write_ply

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(2))
    (tmp_path / "f" / "images").mkdir(parents=True)
    (tmp_path / "f" / "meshes").mkdir()
    cv2.imwrite(str(tmp_path / "f" / "images" / "a.png"), img)
    (tmp_path / "f" / "camera.json").write_text(json.dumps({"K": K.tolist()}))
    write_ply(tmp_path / "f" / "meshes" / "box.ply", box_mesh)
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["estimate", str(tmp_path / "f"), "--detections", "none", "--out", str(out),
                                 "--cache", str(tmp_path / "cache"), "--hypotheses", "2", "--no-overlay"])
    assert r.exit_code == 0, r.output
    obj = json.loads((out / "poses.json").read_text())["results"][0]["objects"][0]
    assert obj["label"] == "box" and obj["bbox"] is None and obj["success"]
    assert np.linalg.norm(np.array(obj["t_mm"]) - T[:3, 3]) < 0.1 * np.linalg.norm(T[:3, 3])
