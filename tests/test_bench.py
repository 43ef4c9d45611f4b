"""The LINE-2D peer (refpose_cv.peers) and ``refpose bench`` (benchmarks/bench.py) on tiny configurations."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import (CameraError, ClosedError, DetectionError, FailedEstimateError, ImageError, InputError,
                               InputTypeError)
from refpose_cv.geometry import make_pose, rotation_angle_deg
from refpose_cv.mesh import mesh_from_arrays
from refpose_cv.peers import Line2DConfig, Line2DEstimator
from refpose_cv.peers.line2d import _ray_rotation

from cli.bench import load_bench_module

from helpers import synthetic_query

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def _l_block():
    """An L-shaped block with a knob (mm): its silhouette has no symmetry from most viewpoints, which a
    silhouette-only method like LINE-2D needs to be tested on rotation."""
    import trimesh

    parts = [trimesh.creation.box(extents=(90.0, 30.0, 30.0)),
             trimesh.creation.box(extents=(30.0, 60.0, 30.0), transform=trimesh.transformations.translation_matrix((-30.0, 45.0, 0.0))),
             trimesh.creation.box(extents=(20.0, 20.0, 35.0), transform=trimesh.transformations.translation_matrix((30.0, 0.0, 32.0)))]
    m = trimesh.util.concatenate(parts)
    v = np.asarray(m.vertices) - 0.5 * (m.bounds[0] + m.bounds[1])
    colors = np.clip(0.4 + 0.5 * np.sin(v / 17.0), 0.0, 1.0)
    return mesh_from_arrays(v, np.asarray(m.faces), vertex_colors=colors, name="lblock")


@pytest.fixture(scope="module")
def lblock():
    return _l_block()


@pytest.fixture(scope="module")
def line2d(renderer, lblock):
    """The peer with its default configuration (N = 128 viewpoints x 30 in-plane steps), built once."""
    est = Line2DEstimator(lblock, renderer=renderer)
    est.template_bank()
    yield est
    est.close()


def test_line2d_templates_cover_views_and_inplane_steps(line2d):
    tpl = line2d.template_bank()
    c = line2d.config
    assert c.n_inplane == 30 and tpl.n > 0.95 * c.n_templates * c.n_inplane
    assert tpl.cam_from_obj.shape == (tpl.n, 4, 4) and tpl.focal.shape == (tpl.n,)
    # Each template shows the object's centre on its optical axis, at the template distance.
    centre_cam = tpl.cam_from_obj[:, :3, :3] @ line2d.mesh().center + tpl.cam_from_obj[:, :3, 3]
    np.testing.assert_allclose(centre_cam[:, :2], 0.0, atol=1e-6)
    np.testing.assert_allclose(centre_cam[:, 2], tpl.distance, rtol=1e-9)
    assert tpl.build_seconds < 30.0  # a few seconds on 2 cores; generous for a loaded machine


def test_line2d_exact_template_view_off_axis(line2d, renderer, lblock):
    """A query showing a template's view away from the optical axis: rotation within 2 degrees (the ray
    correction), translation within 3 % of the diameter (scale from the matched size)."""
    tpl = line2d.template_bank()
    rng = np.random.default_rng(3)
    for tid in rng.choice(tpl.n, 3, replace=False):
        ray = np.linalg.solve(K, [rng.uniform(200, 440), rng.uniform(150, 330), 1.0])
        ray /= np.linalg.norm(ray)
        R = _ray_rotation(ray) @ tpl.cam_from_obj[tid, :3, :3]
        pose = make_pose(R, rng.uniform(450, 650) * ray - R @ lblock.center)
        out = renderer.render(lblock, pose, K, (480, 640))
        res = line2d.estimate(out.rgb, K, mask=out.mask)
        assert res.success, res.reason
        assert rotation_angle_deg(res.R, pose[:3, :3]) < 2.0
        assert np.linalg.norm(res.t - pose[:3, 3]) < 0.03 * lblock.diameter


def test_line2d_recovers_random_poses(line2d, renderer, lblock):
    """Random poses over a textured background with GT box and mask. LINE-2D sees only the silhouette, so a
    few views flip to a look-alike: the test asks that 2/3 of 12 poses are within 20 degrees and 15 % of the
    diameter, and that the median errors are under 10 degrees and 10 % of the diameter."""
    rng = np.random.default_rng(11)
    rot, trans = [], []
    for _ in range(12):
        img, K_, pose, mask = synthetic_query(renderer, lblock, rng)
        res = line2d.estimate(img, K_, bbox=bbox_from_mask(mask), mask=mask)
        assert res.success, res.reason
        rot.append(rotation_angle_deg(res.R, pose[:3, :3]))
        trans.append(np.linalg.norm(res.t - pose[:3, 3]) / lblock.diameter)
        assert 0.3 <= res.score <= 1.0
        assert set(res.timings) == {"templates", "selection", "refinement", "total"}
        assert res.timings["total"] >= res.timings["selection"] > 0.0
        np.testing.assert_allclose(cv2.Rodrigues(res.rvec)[0], res.R, atol=1e-9)
    rot, trans = np.array(rot), np.array(trans)
    assert np.mean((rot < 20.0) & (trans < 0.15)) >= 2.0 / 3.0, (rot.round(1), trans.round(3))
    assert np.median(rot) < 10.0 and np.median(trans) < 0.10, (rot.round(1), trans.round(3))


def test_line2d_box_only(line2d, renderer, lblock):
    """Without a mask LINE-2D matches the raw image: it still answers with a valid pose in the box."""
    rng = np.random.default_rng(5)
    img, K_, pose, mask = synthetic_query(renderer, lblock, rng)
    x, y, w, h = bbox_from_mask(mask)
    res = line2d.estimate(img, K_, bbox=[x, y, w, h])
    assert res.success, res.reason
    u, v, s = K_ @ res.t
    assert x - 0.25 * w <= u / s <= x + 1.25 * w and y - 0.25 * h <= v / s <= y + 1.25 * h


def test_line2d_failure_is_a_value(line2d):
    """A blank image has no gradients: no template matches, and that is a result, not an exception."""
    res = line2d.estimate(np.zeros((480, 640, 3), np.uint8), K, bbox=[250, 180, 120, 100])
    assert not res.success and not res and "no template matched" in res.reason
    with pytest.raises(FailedEstimateError, match="no template matched"):
        res.R
    assert "total" in res.timings


def test_line2d_rejects_bad_input(renderer, lblock):
    est = Line2DEstimator({1: lblock}, renderer=renderer)
    img = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(ImageError, match="image_bgr"):
        est.estimate(img.astype(np.float32), K, bbox=[10, 10, 50, 50], obj_id=1)
    with pytest.raises(CameraError, match="K"):
        est.estimate(img, np.eye(2), bbox=[10, 10, 50, 50], obj_id=1)
    with pytest.raises(DetectionError, match="bbox"):
        est.estimate(img, K, bbox=[10, 10, 0, 50], obj_id=1)
    with pytest.raises(DetectionError, match="bbox"):
        est.estimate(img, K, obj_id=1)
    with pytest.raises(DetectionError, match="mask"):
        est.estimate(img, K, mask=np.ones((10, 10), bool), obj_id=1)
    with pytest.raises(DetectionError, match="mask"):
        est.estimate(img, K, mask=np.zeros((480, 640), bool), obj_id=1)
    with pytest.raises(InputError, match="obj_id"):
        est.estimate(img, K, bbox=[10, 10, 50, 50], obj_id=7)
    est.close()
    with pytest.raises(ClosedError, match="close"):
        est.estimate(img, K, bbox=[10, 10, 50, 50], obj_id=1)
    with pytest.raises(InputTypeError, match="config"):
        Line2DEstimator(lblock, config={"n_templates": 8}, renderer=renderer)
    with pytest.raises(InputError, match="region_px"):
        Line2DConfig(region_px=240)  # LINE-2D needs multiples of 160
    with pytest.raises(InputError, match="thresholds"):
        Line2DConfig(thresholds=(120.0,))
    with pytest.raises(InputError, match="models_dir"):
        Line2DEstimator.from_bop_models("/nonexistent")


# -- refpose bench -----------------------------------------------------------------------------------------
def test_available_variants():
    available_variants, DEFAULT_VARIANTS = load_bench_module().available_variants, load_bench_module().DEFAULT_VARIANTS
    v = available_variants(include_onnx=False)
    assert {"default-h4-m5", "classical-h4-m5", "classical-h1-m5", "classical-h4-m0", "classical-h1-m0", "line2d",
            "default-w2", "default-own-w2", "default-r50", "default-pw", "default-k2", "default-k2fast",
            "default-w1", "default-fm", "default-rc", "default-spin", "default-s6r", "default-lp2", "default-r0"} == set(v)
    assert v["classical-h1-m0"].config().hypotheses == 1 and v["classical-h1-m0"].config().refine_iterations == 0
    assert v["line2d"].config(n_templates=16).n_templates == 16
    assert v["default-w2"].config().workers == 2 and v["default-w2"].config().hypothesis_rng == "shared"
    assert v["default-own-w2"].config().hypothesis_rng == "own"
    assert v["default-w1"].config().workers == 1 and "default-w1" not in DEFAULT_VARIANTS
    assert [v[n].config().mask_preset for n in ("default-fm", "default-rc", "default-spin", "default-s6r")] == [
        "fast_masks", "fast_masks_recheck", "fast_masks_spin", "fast_masks_spin6r"]
    assert v["default-r50"].config().refine_ransac_iterations == 50 and "default-r50" not in DEFAULT_VARIANTS
    assert v["default-pw"].config().refine_pnp_weighted and "default-pw" not in DEFAULT_VARIANTS
    k2, fast = v["default-k2"].config(), v["default-k2fast"].config()
    assert (k2.hypothesis_keep, k2.hypothesis_keep_score, k2.hypothesis_refine_size) == (2, "verifier", 0)
    assert (fast.hypothesis_keep, fast.hypothesis_refine_size, fast.refine_pnp_weighted, fast.max_pnp_points,
            fast.flip_recheck) == (2, 160, True, 750, False)
    assert "default-k2" not in DEFAULT_VARIANTS and "default-k2fast" not in DEFAULT_VARIANTS
    assert "onnx-h4-m5" in available_variants(include_onnx=True)
    lp2 = v["default-lp2"]
    assert lp2.env == (("LP_NUM_THREADS", "2"),) and lp2.params == v["default-h4-m5"].params
    assert "default-lp2" not in DEFAULT_VARIANTS and v["default-h4-m5"].env == ()
    assert v["default-r0"].config().flip_refine_top == 0 and v["default-h4-m5"].config().flip_refine_top == 1
    assert "default-r0" not in DEFAULT_VARIANTS


def test_a_variants_environment_reaches_its_worker(tmp_path, monkeypatch):
    bench = load_bench_module()
    seen = {}

    def run(cmd, *, env, **kwargs):  # the worker process, replaced: it records its environment, writes run.json
        seen.update(env)
        spec = json.loads(open(cmd[-1]).read())
        (tmp_path / "out" / "run.json").write_text(json.dumps({"env": spec["env"]}))
        return bench.subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(bench.subprocess, "run", run)
    monkeypatch.setenv("LP_NUM_THREADS", "0")
    variant = bench.available_variants(include_onnx=False)["default-lp2"]
    out = bench._run_variant_process(variant, tmp_path, tmp_path / "out", max_images=1, overrides={})
    assert seen["LP_NUM_THREADS"] == "2" and out == {"env": {"LP_NUM_THREADS": "2"}}


def test_bench_quick_writes_the_table(tmp_path):
    from cli.main import cli
    TABLE_COLUMNS = load_bench_module().TABLE_COLUMNS

    out = tmp_path / "bench"
    res = CliRunner().invoke(cli, ["bench", "--quick", "--out", str(out)])
    assert res.exit_code == 0, res.output
    md = (out / "bench.md").read_text()
    header = md.splitlines()[0]
    for col in ("variant", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "templates s/obj", "selection s/obj",
                "warping_pnp s/obj", "refinement s/obj", "total s/obj", "peak RSS MiB"):
        assert f" {col} " in header
    data = json.loads((out / "bench.json").read_text())
    assert data["columns"] == list(TABLE_COLUMNS)
    assert [r["variant"] for r in data["rows"]] == ["classical-h1-m0", "line2d"]
    for row, v in zip(data["rows"], data["variants"]):
        assert 0.0 <= row["AR"] <= 1.0 and row["AR_VSD"] is not None
        assert row["peak RSS MiB"] > 50 and row["total s/obj"] > 0
        assert v["n_estimates"] + v["n_failures"] == data["dataset"]["n_targets_evaluated"]
        pic = cv2.imread(v["montage"])
        assert pic is not None and pic.shape[1] >= 240
    assert data["rows"][1]["warping_pnp s/obj"] is None  # LINE-2D has no such stage
    assert "classical-h1-m0" in res.output and "line2d" in res.output
    for v in data["variants"]:  # every variant's run finished: complete report, no journal left behind
        folder = tmp_path / "bench" / v["name"]
        assert json.loads((folder / "results.csv.report.json").read_text())["complete"] is True
        assert not (folder / "results.csv.partial").exists()

    # Reusing the dataset just made, on one image and one variant.
    again = CliRunner().invoke(cli, ["bench", "--quick", "--out", str(tmp_path / "b2"), "--dataset",
                                     str(out / "dataset"), "--images", "1", "--variants", "line2d"])
    assert again.exit_code == 0, again.output
    d2 = json.loads((tmp_path / "b2" / "bench.json").read_text())
    assert d2["dataset"]["n_images_evaluated"] == 1 and [r["variant"] for r in d2["rows"]] == ["line2d"]


def test_bench_unknown_variant_is_a_usage_error(tmp_path):
    from cli.main import cli

    res = CliRunner().invoke(cli, ["bench", "--quick", "--out", str(tmp_path), "--variants", "nope"])
    assert res.exit_code != 0 and "unknown" in res.output
