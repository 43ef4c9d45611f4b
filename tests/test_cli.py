"""The command line through click's CliRunner: demo, estimate, templates, bop estimate/eval, errors."""

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli

from helpers import SHARED

BBQ = SHARED / "data/examples/barbecue-sauce"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("tplcache"))


def test_help_lists_subcommands():
    res = CliRunner().invoke(cli, ["--help"])
    assert res.exit_code == 0
    for name in ("demo", "estimate", "templates", "synth", "bop"):
        assert name in res.output


def test_demo_runs_on_the_shipped_sample(tmp_path, cache):
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path), "--max-images", "1", "--cache", cache])
    assert res.exit_code == 0, res.output
    assert "rotation error" in res.output and "AR: " in res.output
    overlays = list((tmp_path / "overlays").glob("*.png"))
    assert len(overlays) == 1 and cv2.imread(str(overlays[0])).shape == (480, 640, 3)
    scores = json.loads((tmp_path / "scores.json").read_text())
    assert 0.0 <= scores["AR"] <= 1.0 and len(scores["per_object"]) == 3
    assert (tmp_path / "results.csv").read_text().startswith("scene_id,im_id,obj_id,score,R,t,time")


@pytest.mark.skipif(not BBQ.is_dir(), reason="shared MegaPose example not present")
def test_estimate_megapose_example(tmp_path, cache):
    res = CliRunner().invoke(cli, ["estimate", str(BBQ), "--out", str(tmp_path), "--cache", cache])
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "poses.json").read_text())
    obj = out["results"][0]["objects"][0]
    assert obj["success"] and obj["label"] == "hope-obj_000002"
    # The bottle stands about half a metre away; its centre must project inside the detection box.
    K = np.array(out["results"][0]["K"])
    t = np.array(obj["t_mm"])
    u, v, w = K @ t
    x0, y0, bw, bh = obj["bbox"]
    assert 300 < t[2] < 700 and x0 <= u / w <= x0 + bw and y0 <= v / w <= y0 + bh
    assert (tmp_path / "overlays" / "image_rgb.png").is_file()


def test_estimate_generic_layout_logs_bad_image_and_goes_on(tmp_path, cache):
    src = tmp_path / "job"
    (src / "images").mkdir(parents=True)
    (src / "meshes").mkdir()
    from refpose_cv.samples import demo_dataset_dir

    demo = demo_dataset_dir()
    import shutil

    shutil.copy(demo / "models" / "obj_000003.ply", src / "meshes" / "block.ply")
    shutil.copy(demo / "models" / "obj_000003.png", src / "meshes" / "obj_000003.png")
    shutil.copy(demo / "test/000000/rgb/000000.png", src / "images" / "good.png")
    (src / "images" / "broken.png").write_bytes(b"not an image")
    gt = json.loads((demo / "test/000000/scene_gt_info.json").read_text())["0"]
    objs = json.loads((demo / "test/000000/scene_gt.json").read_text())["0"]
    bbox = next(i["bbox_visib"] for i, o in zip(gt, objs) if o["obj_id"] == 3)
    cam = json.loads((demo / "test/000000/scene_camera.json").read_text())["0"]["cam_K"]
    (src / "camera.json").write_text(json.dumps({"K": cam}))
    dets = [{"label": "block", "bbox": bbox}]
    (src / "detections.json").write_text(json.dumps({"good.png": dets, "broken.png": dets}))
    res = CliRunner().invoke(cli, ["estimate", str(src), "--out", str(tmp_path / "out"), "--cache", cache])
    assert res.exit_code == 0, res.output
    recs = {r["image"].split("/")[-1]: r for r in json.loads((tmp_path / "out/poses.json").read_text())["results"]}
    assert "could not decode" in recs["broken.png"]["error"]
    assert recs["good.png"]["objects"][0]["success"]


def test_templates_command_builds_then_reuses(tmp_path):
    from refpose_cv.samples import demo_dataset_dir

    mesh = str(demo_dataset_dir() / "models" / "obj_000001.ply")
    args = ["templates", mesh, "--out", str(tmp_path), "--templates", "32", "--preview", str(tmp_path / "p.png")]
    first = CliRunner().invoke(cli, args)
    assert first.exit_code == 0, first.output
    assert "built in" in first.output and (tmp_path / "p.png").is_file()
    second = CliRunner().invoke(cli, args)
    assert "already cached" in second.output


def test_templates_command_prebuilds_what_the_estimator_reads(tmp_path):
    """With its defaults, ``refpose templates`` caches the bank and the keypoints of the estimator's defaults
    (selector, N): an estimator of that configuration then reads both from the cache and writes nothing."""
    from refpose_cv.config import EstimatorConfig
    from refpose_cv.estimator import PoseEstimator
    from refpose_cv.mesh import load_mesh
    from refpose_cv.samples import demo_dataset_dir

    mesh = str(demo_dataset_dir() / "models" / "obj_000001.ply")
    res = CliRunner().invoke(cli, ["templates", mesh, "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    config = EstimatorConfig()
    assert f" {config.n_templates} templates built" in res.output
    written = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")}
    assert any("-kp-" in name for name in written), "the keypoints were not cached"
    with PoseEstimator(load_mesh(mesh), config=config, cache_dir=tmp_path) as est:
        assert est.template_bank().from_cache
        est.prepare()
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")} == written


def test_templates_option_help_names_the_default_n():
    from refpose_cv.config import EstimatorConfig

    from cli.options import templates_option

    param = templates_option()(lambda **kwargs: None).__click_params__[0]
    assert f"{EstimatorConfig().n_templates})" in param.help


def test_bop_estimate_then_eval(tmp_path, cache):
    ds = tmp_path / "ds"
    res = CliRunner().invoke(cli, ["synth", str(ds), "--procedural", "2", "--images", "2", "--objects-per-image", "2",
                                   "--width", "320", "--height", "240", "--seed", "3"])
    assert res.exit_code == 0, res.output
    csv = tmp_path / "res.csv"
    res = CliRunner().invoke(cli, ["bop", "estimate", str(ds), "--out", str(csv), "--cache", cache, "--hypotheses", "2",
                                   "--set", "keypoint_hypotheses=1", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "images:" not in res.output, "--no-progress hides the bar"
    lines = csv.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) >= 3
    times = {}
    for row in lines[1:]:
        f = row.split(",")
        assert len(f[4].split()) == 9 and len(f[5].split()) == 3
        times.setdefault(f[1], set()).add(f[6])
    assert all(len(v) == 1 for v in times.values()), "one time per image"
    report = json.loads((tmp_path / "res.csv.report.json").read_text())
    assert report["n_images"] == 2 and "refinement" in report["stage_seconds_mean"]
    assert report["config"]["hypotheses"] == 2 and report["config"]["keypoint_hypotheses"] == 1, "--set reaches the run"
    res = CliRunner().invoke(cli, ["bop", "eval", str(ds), str(csv), "--out", str(tmp_path / "s.json"), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("AR: ")


@pytest.mark.parametrize("args, message", [
    (["estimate", "/no/such/folder"], "does not exist"),
    (["templates", "/no/such/mesh.ply"], "not found"),
    (["bop", "estimate", "{empty}", "--out", "{empty}/x.csv"], "missing"),
    (["bop", "estimate", "{empty}", "--out", "x.csv", "--detections", "nofile.json"], "--detections"),
    (["bop", "estimate", "{empty}", "--out", "{empty}/x.csv", "--set", "nonsense=1"], "--set"),
    (["estimate", "{empty}", "--set", "hypotheses=many"], "hypotheses: expected a int"),
    (["demo", "--out", "{empty}/d", "--set", "box_mask=magic"], "box_mask"),
])
def test_cli_errors_are_clear(args, message, tmp_path):
    res = CliRunner().invoke(cli, [a.format(empty=tmp_path) for a in args])
    assert res.exit_code != 0
    assert message in res.output
