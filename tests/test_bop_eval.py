"""BOP19 evaluation on a tiny rendered BOP dataset with known poses.

The dataset (built once per module): scene 1 of split ``test``, 320x240 images, f = 400 px.

* image 0: box obj 1 (60 x 40 x 20 mm, no symmetry) at R = I, t = (0, 0, 300): only its front face
  (z = 290 mm, fronto-parallel) is visible, so errors of shifted or in-plane rotated estimates are analytic;
* image 1: cylinder obj 2 (continuous symmetry about z), tilted;
* image 2: two instances of obj 1 side by side (a target with inst_count 2).
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from refpose_cv.bop.dataset import BopTarget, GtInstance, read_bop_dataset
from refpose_cv.bop.evaluate import (
    MSPD_THRESHOLDS, MSSD_THRESHOLDS, VSD_THETAS, evaluate_bop19, match_greedy, valid_gt_mask,
)
from refpose_cv.bop.results import PoseEstimate, read_bop_results, write_bop_results
from refpose_cv.errors import DatasetError

W, H = 320, 240
K = np.array([[400.0, 0.0, 159.5], [0.0, 400.0, 119.5], [0.0, 0.0, 1.0]])
BOX = (60.0, 40.0, 20.0)
BOX_DIAMETER = float(np.linalg.norm(BOX))
Z0 = 300.0  # box centre depth in image 0; its front face is at Z0 - 10


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


SCENE_GT = {  # im_id -> [(obj_id, R, t)]
    0: [(1, np.eye(3), np.array([0.0, 0.0, Z0]))],
    1: [(2, _rot("x", 60) @ _rot("z", 20), np.array([5.0, -8.0, 320.0]))],
    2: [(1, _rot("x", 30), np.array([-50.0, 0.0, 350.0])), (1, _rot("y", -25), np.array([50.0, 5.0, 350.0]))],
}
CYL_SECTIONS = 32


@pytest.fixture(scope="module")
def renderer():
    from refpose_cv.render import Renderer

    try:
        r = Renderer()
    except Exception as exc:  # no EGL here
        pytest.skip(f"no off-screen renderer: {exc}")
    yield r
    r.close()


def _build_dataset(root: Path, renderer) -> Path:
    import trimesh

    from refpose_cv.mesh import load_mesh

    models = root / "models"
    models.mkdir(parents=True)
    trimesh.creation.box(extents=BOX).export(models / "obj_000001.ply")
    trimesh.creation.cylinder(radius=25.0, height=50.0, sections=CYL_SECTIONS).export(models / "obj_000002.ply")
    meshes = {o: load_mesh(models / f"obj_{o:06d}.ply") for o in (1, 2)}
    info = {
        "1": {"diameter": BOX_DIAMETER},
        "2": {"diameter": meshes[2].diameter, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
    }
    (models / "models_info.json").write_text(json.dumps(info))
    (root / "camera.json").write_text(json.dumps(
        {"width": W, "height": H, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "depth_scale": 0.1}))
    sdir = root / "test" / "000001"
    for sub in ("rgb", "depth", "mask_visib"):
        (sdir / sub).mkdir(parents=True)
    scene_camera, scene_gt, scene_gt_info, targets = {}, {}, {}, []
    for im_id, insts in SCENE_GT.items():
        renders = [renderer.render(meshes[o], _pose(R, t), K, (H, W)) for o, R, t in insts]
        depth = np.full((H, W), np.inf, np.float32)
        rgb = np.zeros((H, W, 3), np.uint8)
        for r in renders:
            closer = r.mask & (r.depth < depth)
            depth[closer] = r.depth[closer]
            rgb[closer] = r.rgb[closer]
        depth[~np.isfinite(depth)] = 0
        cv2.imwrite(str(sdir / "rgb" / f"{im_id:06d}.png"), rgb)
        cv2.imwrite(str(sdir / "depth" / f"{im_id:06d}.png"), np.round(depth / 0.1).astype(np.uint16))
        infos = []
        for gt_id, r in enumerate(renders):
            visib = r.mask & (r.depth <= depth + 1e-3)
            cv2.imwrite(str(sdir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png"), visib.astype(np.uint8) * 255)
            ys, xs = np.nonzero(visib)
            bbox = [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
            infos.append({"bbox_obj": bbox, "bbox_visib": bbox, "px_count_all": int(r.mask.sum()),
                          "px_count_visib": int(visib.sum()), "visib_fract": float(visib.sum() / r.mask.sum())})
        scene_camera[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}
        scene_gt[str(im_id)] = [{"obj_id": o, "cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist()}
                                for o, R, t in insts]
        scene_gt_info[str(im_id)] = infos
        counts: dict = {}
        for o, _, _ in insts:
            counts[o] = counts.get(o, 0) + 1
        targets += [{"scene_id": 1, "im_id": im_id, "obj_id": o, "inst_count": n} for o, n in counts.items()]
    for name, obj in (("scene_camera", scene_camera), ("scene_gt", scene_gt), ("scene_gt_info", scene_gt_info)):
        (sdir / f"{name}.json").write_text(json.dumps(obj))
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    return root


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory, renderer):
    return _build_dataset(tmp_path_factory.mktemp("bop") / "tiny", renderer)


@pytest.fixture(scope="module")
def dataset(dataset_dir):
    return read_bop_dataset(dataset_dir)


def _gt_estimates(times=(0.5, 1.0, 1.5)):
    """The ground truth as estimates; the cylinder is given as its symmetric twin (a 1/32 turn about z)."""
    ests = []
    for im_id, insts in SCENE_GT.items():
        for k, (o, R, t) in enumerate(insts):
            if o == 2:
                R = R @ _rot("z", 360.0 / CYL_SECTIONS)
            ests.append(PoseEstimate(1, im_id, o, 1.0 - 0.1 * k, R, t, times[im_id]))
    return ests


def _replace_image0(ests, R, t, score=1.0):
    return [PoseEstimate(1, 0, 1, score, R, t, e.time) if e.im_id == 0 else e for e in ests]


def _recall(err: float, thresholds) -> float:
    return float(np.mean(np.asarray(err) < np.asarray(thresholds)))


def _front_face_px(R, t):
    corners = np.array([[-30, -20, -10], [30, -20, -10], [30, 20, -10], [-30, 20, -10]], dtype=float)
    x = corners @ R.T + t
    uv = (x / x[:, 2:]) @ K.T
    return uv[:, :2].astype(np.float32)


def _analytic_vsd(R_est, t_est):
    """1 - IoU of the front faces: the only visible surface, at one depth in both poses."""
    a, b = _front_face_px(np.eye(3), np.array([0, 0, Z0])), _front_face_px(R_est, t_est)
    inter, _ = cv2.intersectConvexConvex(a, b)
    union = cv2.contourArea(a) + cv2.contourArea(b) - inter
    return 1.0 - inter / union


def _assert_not_near(value, thresholds, margin):
    assert np.min(np.abs(np.asarray(thresholds) - value)) > margin, "test pose too close to a threshold"


# -- evaluation ----------------------------------------------------------------------------------
def test_ground_truth_scores_one(dataset, renderer):
    s = evaluate_bop19(dataset, _gt_estimates(), renderer=renderer, progress=False)
    assert s.ar == 1.0 and s.ar_vsd == 1.0 and s.ar_mssd == 1.0 and s.ar_mspd == 1.0
    assert s.recall_vsd.shape == (10, 10) and s.recall_mssd.shape == (10,)
    assert s.n_targets == 4 and s.n_images == 3 and s.n_estimates == 4
    assert s.obj_target_counts == {1: 3, 2: 1}
    assert all(r["ar"] == 1.0 for r in s.obj_recalls.values())
    assert s.mean_time_per_image == pytest.approx(1.0)
    assert s.notes == ()


@pytest.mark.parametrize("kind", ["shift", "rotation"])
def test_perturbed_estimate_gives_analytic_recalls(dataset, renderer, kind):
    R_gt, t_gt = np.eye(3), np.array([0.0, 0.0, Z0])
    if kind == "shift":
        # A lateral shift d: MSSD = d; the projections move by f d / Z, most at the front face (Z = 290).
        d = 9.565
        R_est, t_est = R_gt, t_gt + [d, 0.0, 0.0]
        e_mssd, e_mspd = d, K[0, 0] * d / (Z0 - 10)
    else:
        # An in-plane rotation by a about the optical axis through the centre: corner (30, 20) moves most.
        a = 8.0
        R_est, t_est = _rot("z", a), t_gt
        e_mssd = 2 * np.sin(np.radians(a) / 2) * np.hypot(30, 20)
        e_mspd = K[0, 0] / (Z0 - 10) * e_mssd
    e_mssd /= BOX_DIAMETER
    e_mspd *= 640.0 / W
    e_vsd = _analytic_vsd(R_est, t_est)  # the same for every tau: equal depths where the faces overlap
    _assert_not_near(e_mssd, MSSD_THRESHOLDS, 0.01)
    _assert_not_near(e_mspd, MSPD_THRESHOLDS, 1.0)
    _assert_not_near(e_vsd, VSD_THETAS, 0.015)
    ests = _replace_image0(_gt_estimates(), R_est, t_est)
    s = evaluate_bop19(dataset, ests, renderer=renderer, progress=False)
    # Three other targets are perfect; the perturbed one passes the thresholds its error is below.
    exp = {"mssd": _recall(e_mssd, MSSD_THRESHOLDS), "mspd": _recall(e_mspd, MSPD_THRESHOLDS),
           "vsd": _recall(e_vsd, VSD_THETAS)}
    assert 0 < exp["mssd"] < 1 and 0 < exp["mspd"] < 1 and 0 < exp["vsd"] < 1
    assert s.ar_mssd == pytest.approx((3 + exp["mssd"]) / 4)
    assert s.ar_mspd == pytest.approx((3 + exp["mspd"]) / 4)
    assert s.ar_vsd == pytest.approx((3 + exp["vsd"]) / 4)
    assert s.ar == pytest.approx((s.ar_vsd + s.ar_mssd + s.ar_mspd) / 3)
    np.testing.assert_allclose(s.recall_mssd, (3 + (e_mssd < np.array(MSSD_THRESHOLDS))) / 4)
    np.testing.assert_allclose(s.recall_vsd, np.tile((3 + (e_vsd < np.array(VSD_THETAS))) / 4, (10, 1)))
    # Per object: obj 1 has 3 targets, one of them perturbed; obj 2 stays perfect.
    assert s.obj_recalls[1]["mssd"] == pytest.approx((2 + exp["mssd"]) / 3)
    assert s.obj_recalls[2]["ar"] == 1.0


def test_missing_and_outscored_estimates_fail(dataset, renderer):
    ests = [e for e in _gt_estimates() if e.im_id != 0]
    s = evaluate_bop19(dataset, ests, renderer=renderer, progress=False)
    assert s.ar == pytest.approx(0.75) and s.n_estimates == 3
    # A wrong estimate with a higher score takes the single slot (inst_count = 1) of image 0.
    wrong = PoseEstimate(1, 0, 1, 2.0, np.eye(3), [100.0, 0.0, 300.0], 0.5)
    s = evaluate_bop19(dataset, _gt_estimates() + [wrong], renderer=renderer, progress=False)
    assert s.ar == pytest.approx(0.75)
    # The same wrong estimate with a lower score is never evaluated.
    low = PoseEstimate(1, 0, 1, 0.01, np.eye(3), [100.0, 0.0, 300.0], 0.5)
    assert evaluate_bop19(dataset, _gt_estimates() + [low], renderer=renderer, progress=False).ar == 1.0


def test_instances_are_matched_whatever_the_order(dataset, renderer):
    ests = _gt_estimates()
    im2 = [e for e in ests if e.im_id == 2]
    swapped = [e for e in ests if e.im_id != 2] + [
        PoseEstimate(1, 2, 1, 0.2, im2[0].R, im2[0].t, im2[0].time),
        PoseEstimate(1, 2, 1, 0.9, im2[1].R, im2[1].t, im2[1].time),
    ]
    assert evaluate_bop19(dataset, swapped, renderer=renderer, progress=False).ar == 1.0


def test_targets_argument_and_unknown_image(dataset, renderer):
    s = evaluate_bop19(dataset, _gt_estimates(), targets=[BopTarget(1, 1, 2, 1)], renderer=renderer,
                       progress=False)
    assert s.n_targets == 1 and s.ar == 1.0 and list(s.obj_recalls) == [2]
    with pytest.raises(DatasetError, match="image 9"):
        evaluate_bop19(dataset, [], targets=[BopTarget(1, 9, 1, 1)], progress=False)


def test_dataset_without_depth(dataset_dir, tmp_path):
    root = tmp_path / "rgb_only"
    shutil.copytree(dataset_dir, root)
    shutil.rmtree(root / "test" / "000001" / "depth")
    ds = read_bop_dataset(root)
    ests = _replace_image0(_gt_estimates(), np.eye(3), [9.565, 0.0, Z0])
    s = evaluate_bop19(ds, ests, progress=False)
    assert s.ar_vsd is None and s.recall_vsd is None and not s.vsd_available
    assert s.ar == pytest.approx((s.ar_mssd + s.ar_mspd) / 2)
    assert s.ar_mssd == pytest.approx((3 + 0.8) / 4)
    assert any("AR_VSD unavailable" in n for n in s.notes)
    assert s.obj_recalls[1]["vsd"] is None
    with pytest.raises(DatasetError, match="depth"):
        evaluate_bop19(ds, ests, with_vsd=True, progress=False)


# -- matching kernels ----------------------------------------------------------------------------
def test_match_greedy_follows_score_order():
    valid = np.array([True, True])
    # Each estimate takes the lowest error among the free GT below the threshold.
    np.testing.assert_array_equal(match_greedy([[0.10, 0.05], [0.04, 0.30]], valid, 0.2), [1, 0])
    # Greedy, not optimal: the first estimate takes GT 0 and leaves the second with nothing.
    np.testing.assert_array_equal(match_greedy([[0.05, 0.06], [0.07, 1.0]], valid, 0.1), [0, -1])
    # Strictly below the threshold; invalid GT are never matched.
    np.testing.assert_array_equal(match_greedy([[0.1, 0.1]], valid, 0.1), [-1])
    np.testing.assert_array_equal(match_greedy([[0.01, 0.02]], np.array([False, True]), 0.1), [1])
    np.testing.assert_array_equal(match_greedy([[np.inf, np.nan]], valid, 0.1), [-1])


def test_valid_gt_mask_keeps_most_visible():
    def g(i, o, v):
        return GtInstance(i, o, np.eye(3), np.zeros(3), visib_fract=v)

    gt = [g(0, 1, 0.2), g(1, 1, 0.9), g(2, 2, 0.5), g(3, 1, 0.9), g(4, 3, 1.0)]
    # Two of obj 1 (the two 0.9s, file order on ties), one of obj 2, none of obj 3 (not a target).
    np.testing.assert_array_equal(valid_gt_mask(gt, {1: 2, 2: 1}), [False, True, True, True, False])
    with pytest.raises(DatasetError, match="visib_fract"):
        valid_gt_mask([GtInstance(0, 1, np.eye(3), np.zeros(3))], {1: 1})


# -- command line --------------------------------------------------------------------------------
def test_cli_bop_eval(dataset_dir, tmp_path):
    from click.testing import CliRunner

    from cli.main import cli

    results = write_bop_results(tmp_path / "gt_tiny-test.csv", _gt_estimates())
    out = tmp_path / "scores.json"
    res = CliRunner().invoke(cli, ["bop", "eval", str(dataset_dir), str(results), "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0] == "AR: 1.0000"
    assert re.fullmatch(r"AR: \d+\.\d+", lines[0])
    assert "AR_VSD: 1.0000" in lines and "AR_MSSD: 1.0000" in lines and "AR_MSPD: 1.0000" in lines
    assert "mean time per image: 1.000 s" in lines
    assert any(re.match(r"\s+1\s+3\s+1\.0000", ln) for ln in lines)  # per-object row of obj 1
    data = json.loads(out.read_text())
    assert data["AR"] == 1.0 and data["AR_VSD"] == 1.0 and data["per_object"]["2"]["targets"] == 1
    assert len(read_bop_results(results)) == 4


def test_cli_bop_eval_rgb_only_and_errors(dataset_dir, tmp_path):
    from click.testing import CliRunner

    from cli.main import cli

    root = tmp_path / "rgb_only"
    shutil.copytree(dataset_dir, root)
    shutil.rmtree(root / "test" / "000001" / "depth")
    results = write_bop_results(tmp_path / "r.csv", _gt_estimates())
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1}]))
    runner = CliRunner()
    res = runner.invoke(cli, ["bop", "eval", str(root), str(results), "--targets", str(targets), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines()[0] == "AR: 1.0000"
    assert "AR_VSD: unavailable" in res.stdout and "mean(AR_MSSD, AR_MSPD)" in res.stdout
    res = runner.invoke(cli, ["bop", "eval", str(root), str(results), "--split", "val"])
    assert res.exit_code != 0 and "split folder not found" in res.output
    assert "Traceback" not in res.output


def test_cli_bop_group_lists_eval():
    from click.testing import CliRunner

    from cli.main import cli

    res = CliRunner().invoke(cli, ["bop", "--help"])
    assert res.exit_code == 0 and "eval" in res.output


def test_cli_bop_group_adds_lazy_subcommands(monkeypatch):
    import sys
    import types

    import click
    from click.testing import CliRunner

    import cli.bop as bop_cli
    from cli.main import cli

    fake = types.ModuleType("cli.bop_fake")

    @click.command("fake")
    def _fake():
        click.echo("fake ran")

    fake.fake = _fake
    monkeypatch.setitem(sys.modules, "cli.bop_fake", fake)
    monkeypatch.setitem(bop_cli._LAZY_SUBCOMMANDS, "fake", ("bop_fake", "fake"))
    monkeypatch.setitem(bop_cli._LAZY_SUBCOMMANDS, "absent", ("bop_absent_module", "absent"))
    runner = CliRunner()
    res = runner.invoke(cli, ["bop", "--help"])
    assert res.exit_code == 0 and "fake" in res.output and "absent" not in res.output
    res = runner.invoke(cli, ["bop", "fake"])
    assert res.exit_code == 0 and "fake ran" in res.output


def test_cli_bop_eval_targets_from_gt(dataset_dir, tmp_path):
    from click.testing import CliRunner

    from cli.main import cli

    root = tmp_path / "no_targets"
    shutil.copytree(dataset_dir, root)
    (root / "test_targets_bop19.json").unlink()
    results = write_bop_results(tmp_path / "r.csv", _gt_estimates())
    runner = CliRunner()
    res = runner.invoke(cli, ["bop", "eval", str(root), str(results), "--no-progress"])
    assert res.exit_code != 0 and "--targets-from-gt" in res.output
    res = runner.invoke(cli, ["bop", "eval", str(root), str(results), "--targets-from-gt", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines()[0] == "AR: 1.0000"
