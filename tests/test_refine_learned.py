"""The learned refiner: positional encoding, convex upsampling, pose steps, the shipped ONNX networks, training."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from models_onnx import model_path
from refpose_cv.config import EstimatorConfig
from refpose_cv.errors import InputError
from refpose_cv.geometry import rotation_angle_deg
from refpose_cv.posenc import N_FREQ, convex_upsample, decode_posenc, normalize_coords, posenc
from refpose_cv.refine_views import apply_delta, bbox_grid, delta_from_poses, rotation_from_6d

SHIPPED = model_path("geometry_net.onnx").is_file() and model_path("relpose_net.onnx").is_file()
needs_models = pytest.mark.skipif(not SHIPPED, reason="models_onnx/geometry_net.onnx / relpose_net.onnx not shipped")


def test_posenc_shape_and_values():
    u = np.array([[0.0, 0.5, -1.0]], np.float32)
    g = posenc(u)
    assert g.shape == (1, 6 * N_FREQ) == (1, 30) and g.dtype == np.float32
    s = np.sqrt(0.5)
    # band 0: sin(pi/2 u), cos(pi/2 u); band 1: sin(pi u), cos(pi u)
    np.testing.assert_allclose(g[0, :6], [0.0, s, -1.0, 1.0, s, 0.0], atol=1e-6)
    np.testing.assert_allclose(g[0, 6:12], [0.0, 1.0, 0.0, 1.0, 0.0, -1.0], atol=1e-6)
    assert posenc(np.zeros((4, 5, 3))).shape == (4, 5, 30)
    with pytest.raises(InputError, match="u"):
        posenc(np.zeros((4, 2)))


def test_posenc_decodes_back_and_keeps_opposite_faces_apart():
    u = np.random.default_rng(0).uniform(-1, 1, (500, 3)).astype(np.float32)
    np.testing.assert_allclose(decode_posenc(posenc(u), bands=5), u, atol=1e-4)
    faces = posenc(np.array([[-1.0, 0, 0], [1.0, 0, 0]], np.float32))
    assert np.abs(faces[0] - faces[1]).max() > 1.0
    lo, hi = np.array([-10.0, 0, 5]), np.array([10.0, 40, 6])
    np.testing.assert_allclose(normalize_coords(np.array([[0.0, 40, 5]]), lo, hi), [[0.0, 1.0, -1.0]], atol=1e-6)


def test_convex_upsampling_hand_computed():
    x = np.array([[[1.0, 2.0], [3.0, 4.0]]], np.float32)  # (C=1, 2, 2)
    r = 2
    # Equal logits: every fine pixel is the mean of its coarse cell's zero-padded 3 x 3 neighbourhood.
    out = convex_upsample(x, np.zeros((9 * r * r, 2, 2), np.float32), r)
    assert out.shape == (1, 4, 4)
    np.testing.assert_allclose(out[0, :2, :2], 10.0 / 9.0, atol=1e-6)  # (0+0+0 + 0+1+2 + 0+3+4) / 9
    np.testing.assert_allclose(out[0, 2:, 2:], 10.0 / 9.0, atol=1e-6)  # (1+2+0 + 3+4+0 + 0+0+0) / 9
    # A dominant weight on the centre neighbour (k = 4) is nearest-neighbour upsampling.
    m = np.zeros((9, r, r, 2, 2), np.float32)
    m[4] = 50.0
    np.testing.assert_allclose(convex_upsample(x, m.reshape(-1, 2, 2), r)[0], np.kron(x[0], np.ones((2, 2))), atol=1e-6)
    # Sub-pixel (0, 0) of coarse cell (1, 1) taking its top-left neighbour (k = 0) reads x[0, 0].
    m = np.zeros((9, r, r, 2, 2), np.float32)
    m[0, 0, 0, 1, 1] = 50.0
    assert convex_upsample(x, m.reshape(-1, 2, 2), r)[0, 2, 2] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(InputError, match="up_mask"):
        convex_upsample(x, np.zeros((9, 2, 2)), r)


def test_pose_step_round_trip():
    rng = np.random.default_rng(1)
    K = np.array([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]])
    a = np.eye(4)
    a[:3, 3] = [10.0, -5.0, 600.0]
    b = np.eye(4)
    b[:3, :3] = rotation_from_6d(rng.normal(size=6))
    b[:3, 3] = [20.0, 5.0, 640.0]
    d = delta_from_poses(a, b, K, 64)
    np.testing.assert_allclose(apply_delta(a, d, K, 64), b, atol=1e-9)
    identity = np.array([1.0, 0, 0, 0, 1, 0, 0, 0, 0])
    np.testing.assert_allclose(apply_delta(b, identity, K, 64), b, atol=1e-12)
    assert bbox_grid([0, 0, 0], [1, 2, 3]).shape == (64, 3)


def test_config_rejects_an_unknown_refiner():
    from refpose_cv.refine_learned import LearnedRefineParams

    assert EstimatorConfig().refiner == "classical"
    with pytest.raises(InputError, match="refiner"):
        EstimatorConfig(refiner="magic")
    with pytest.raises(InputError, match="mode"):
        LearnedRefineParams(mode="classical")


def test_missing_model_is_a_clear_error(tmp_path):
    from refpose_cv.onnx_session import ModelNotFoundError
    from refpose_cv.refine_learned import LearnedRefiner

    with pytest.raises(ModelNotFoundError, match="geometry_path: the geometry network .* does not exist"):
        LearnedRefiner(tmp_path / "none.onnx", tmp_path / "none2.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"not an onnx file")
    with pytest.raises(ModelNotFoundError, match="relpose_path: .* not a readable ONNX model"):
        LearnedRefiner(relpose_path=tmp_path / "bad.onnx")


@needs_models
def test_closed_refiner_is_a_clear_error():
    from refpose_cv.errors import ClosedError
    from refpose_cv.refine_learned import LearnedRefiner

    nets = LearnedRefiner()
    assert not nets.closed
    nets.close()
    nets.close()  # safe twice
    assert nets.closed
    with pytest.raises(ClosedError, match="LearnedRefiner: used after close"):
        nets.delta(np.zeros((4, 8, 8), np.float32), np.zeros((4, 8, 8), np.float32))


def _scene(renderer, seed):
    from refpose_cv.synth import SynthConfig, procedural_objects, render_image
    from refpose_cv.training.refine_data import perturb_pose

    rng = np.random.default_rng(seed)
    obj = procedural_objects(1, rng, diameter_range=(100.0, 160.0), texture_size=128)[0]
    img = render_image(renderer, [obj], SynthConfig(objects_per_image=1, size_fraction=(0.3, 0.4)), rng)
    inst = img.instances[0]
    start = perturb_pose(inst.cam_from_obj, obj.mesh.diameter, rng, max_rot_deg=12.0, max_trans_rel=0.06)
    return obj.mesh, img, inst, start


def _errors(pose, gt, diameter):
    return rotation_angle_deg(pose[:3, :3], gt[:3, :3]), float(np.linalg.norm(pose[:3, 3] - gt[:3, 3])) / diameter


def _refine_scenes(renderer, mode, n=6):
    """Mean (rotation deg, translation / diameter) errors before and after M = 5 steps over n rendered scenes:
    a procedural object over a photo or procedural background, starts up to 12 degrees and 6 % off."""
    from refpose_cv.crop import ImageQuery
    from refpose_cv.refine import RefineState
    from refpose_cv.refine_learned import LearnedRefineParams, LearnedRefiner, refine_learned

    before, after, steps = [], [], []
    with LearnedRefiner() as nets:
        for seed in range(n):
            mesh, img, inst, start = _scene(renderer, 100 + seed)
            st = refine_learned(ImageQuery(img.rgb, img.K, inst.mask_visib), RefineState(start), mesh, renderer, nets,
                                LearnedRefineParams(mode=mode, iterations=5), rng=0)
            assert np.all(np.isfinite(st.cam_from_obj)) and 0.0 <= st.agreement <= 1.0
            before.append(_errors(start, inst.cam_from_obj, mesh.diameter))
            after.append(_errors(st.cam_from_obj, inst.cam_from_obj, mesh.diameter))
            steps.append(st.iterations)
        timings = nets.pop_timings()
    return np.mean(before, axis=0), np.mean(after, axis=0), steps, timings


@needs_models
def test_hybrid_refiner_keeps_a_perturbed_pose(renderer):
    """The shipped geometry network is trained too little to improve a pose (see models_onnx/geometry_net.md);
    what it must do is not make it worse: mean rotation error within +10 %, translation within +25 %. (A first
    network that predicted G_q outright failed this: 7 -> 90 degrees.)"""
    before, after, steps, timings = _refine_scenes(renderer, "hybrid")
    assert after[0] <= 1.10 * before[0] and after[1] <= 1.25 * before[1], (before, after)
    assert max(steps) >= 1 and {"refine_render", "refine_geometry_net", "refine_pose_step"} <= set(timings)


def _heldout_scenes(renderer, n):
    """The held-out scenes of ``refine_data.heldout_refine_scenes`` (blob, extrusion, box; 10 degrees, 3 % off)."""
    from refpose_cv.training.refine_data import heldout_refine_scenes

    scenes = list(heldout_refine_scenes(renderer, n))
    assert len({id(m) for m, *_ in scenes}) == min(n, 3)
    return scenes


def _refine_heldout(renderer, mode, n, geometry_path=None):
    from refpose_cv.crop import ImageQuery
    from refpose_cv.refine import RefineState
    from refpose_cv.refine_learned import LearnedRefineParams, LearnedRefiner, refine_learned

    before, after = [], []
    with LearnedRefiner(geometry_path) as nets:
        for mesh, img, inst, start in _heldout_scenes(renderer, n):
            st = refine_learned(ImageQuery(img.rgb, img.K, inst.mask_visib), RefineState(start), mesh, renderer, nets,
                                LearnedRefineParams(mode=mode, iterations=5), rng=0)
            before.append(_errors(start, inst.cam_from_obj, mesh.diameter))
            after.append(_errors(st.cam_from_obj, inst.cam_from_obj, mesh.diameter))
    return np.array(before), np.array(after)


@needs_models
@pytest.mark.xfail(strict=True, reason="not met by any shipped geometry network (measured 2026-12-13, mean rotation "
                   "error 10 -> 10.0 deg with geometry_net.onnx; 10 -> 7.8 deg and 3.0 -> 3.5 % of the diameter "
                   "with the 3,900-step geometry_net_warp.onnx); see models_onnx/geometry_net_warp.md and "
                   "benchmarks/refiner_oracle.py (PnP on the true G_q meets it exactly). Strict: a network that "
                   "meets it turns this red.")
@pytest.mark.parametrize("geometry", ["geometry_net.onnx", "geometry_net_warp.onnx"])
def test_hybrid_refiner_improves_a_perturbed_pose(renderer, geometry):
    """Tolerance, fixed before measuring: over 6 held-out objects rendered at a known pose and started 10 degrees
    and 3 % of the diameter off, the hybrid refiner (the geometry network + PnP, M = 5) ends with a mean
    rotation error at most half the start's (<= 5 degrees) and a mean translation error at most 1.25 times the
    start's. (The classical refiner on the same scenes: 10 -> 4.2 degrees, 3.0 -> 3.6 % of the diameter.)"""
    if not model_path(geometry).is_file():
        pytest.skip(f"{geometry} not shipped")
    before, after = _refine_heldout(renderer, "hybrid", 6, model_path(geometry))
    np.testing.assert_allclose(before[:, 0], 10.0, atol=1e-6)
    assert after[:, 0].mean() <= 0.5 * before[:, 0].mean(), (before, after)
    assert after[:, 1].mean() <= 1.25 * before[:, 1].mean(), (before, after)


@needs_models
def test_learned_refiner_runs_its_loop(renderer):
    """The relative-pose loop runs M steps with a re-render each and returns valid poses. It does not improve
    the pose with the shipped networks (measured: 7.1 -> 9.5 degrees), so no accuracy is asserted here."""
    before, after, steps, timings = _refine_scenes(renderer, "learned", n=2)
    assert max(steps) == 5 and np.all(np.isfinite(after))
    assert timings["refine_pose_step"] > 0.0


@needs_models
def test_demo_with_the_learned_refiner(tmp_path):
    from cli.main import cli

    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path), "--max-images", "1", "--refiner", "learned",
                                   "--cache", str(tmp_path / "cache")])
    assert res.exit_code == 0, res.output
    scores = json.loads((tmp_path / "scores.json").read_text())
    assert 0.0 <= scores["AR"] <= 1.0 and len(scores["per_object"]) == 3


# -- training (torch; skipped without it) ----------------------------------------------------------------------
def test_sequence_loss_weights():
    torch = pytest.importorskip("torch")
    from refpose_cv.training.relpose_model import sequence_loss, sequence_weights

    w = sequence_weights(5, 0.8)
    np.testing.assert_allclose(w.numpy(), [0.8 ** 4, 0.8 ** 3, 0.8 ** 2, 0.8, 1.0], rtol=1e-6)
    losses = [torch.tensor(float(i)) for i in (1, 2, 3)]
    assert float(sequence_loss(losses, 0.5)) == pytest.approx(0.25 * 1 + 0.5 * 2 + 1.0 * 3)
    with pytest.raises(ValueError):
        sequence_weights(0)


def test_torch_posenc_and_convex_upsampling_equal_numpy():
    torch = pytest.importorskip("torch")
    from refpose_cv.training.geometry_model import convex_upsample_torch, posenc_torch

    rng = np.random.default_rng(2)
    u = rng.uniform(-1, 1, (2, 5, 6, 3)).astype(np.float32)
    np.testing.assert_allclose(posenc_torch(torch.from_numpy(u).permute(0, 3, 1, 2)).numpy(),
                               posenc(u).transpose(0, 3, 1, 2), atol=1e-6)
    x, m = rng.normal(size=(2, 3, 4, 5)).astype(np.float32), rng.normal(size=(2, 576, 4, 5)).astype(np.float32)
    got = convex_upsample_torch(torch.from_numpy(x), torch.from_numpy(m), 8).numpy()
    np.testing.assert_allclose(got[1], convex_upsample(x[1], m[1], 8), atol=1e-5)


def test_smoke_training_and_onnx_export_match_torch(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from cli.main import cli

    runner = CliRunner()
    res = runner.invoke(cli, ["train", "refiner", "--net", "geometry", "--ablation", "no_cg", "--smoke",
                              "--out", str(tmp_path / "g")])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "g" / "summary.json").read_text())
    assert summary["steps"] == 2 and summary["onnx_max_abs_diff"] < 1e-4
    # The warp mode (flow head, grid sampling, local correlation) exports too, and logs its validation.
    res = runner.invoke(cli, ["train", "refiner", "--net", "geometry", "--warp", "--smoke",
                              "--out", str(tmp_path / "w"), "--pairs", str(tmp_path / "g" / "refine_pairs.npz")])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "w" / "summary.json").read_text())
    assert summary["recipe"]["warp"] and summary["onnx_max_abs_diff"] < 1e-4
    assert {"flow_epe_px", "zero_flow_epe_px", "copy_l1"} <= set(summary["val"])
    assert len((tmp_path / "w" / "val_log.jsonl").read_text().splitlines()) == 2
    res = runner.invoke(cli, ["train", "refiner", "--net", "relpose", "--smoke", "--out", str(tmp_path / "r"),
                              "--pairs", str(tmp_path / "g" / "refine_pairs.npz"), "--steps", "3"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(cli, ["train", "refiner", "--net", "relpose", "--smoke", "--out", str(tmp_path / "r"),
                              "--pairs", str(tmp_path / "g" / "refine_pairs.npz"), "--steps", "5", "--resume"])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    # Resumed at step 3: two more steps, one loss history of five.
    assert summary["steps"] == 5 and summary["history_len"] == 5 and summary["onnx_max_abs_diff"] < 1e-4
    res = runner.invoke(cli, ["train", "refiner", "--net", "relpose", "--smoke", "--out", str(tmp_path / "r"),
                              "--pairs", str(tmp_path / "g" / "refine_pairs.npz"), "--steps", "6", "--resume",
                              "--batch-size", "3"])
    assert res.exit_code != 0 and "another recipe" in str(res.exception)


def _fake_pairs(path, sources, per_object, rng):
    """A refine_pairs.npz of random 8 x 8 crops (the keys ``make_pairs`` writes), ``per_object`` pairs per source."""
    n, S = len(sources) * per_object, 8
    d = {"q_rgb": rng.integers(0, 255, (n, S, S, 3), dtype=np.uint8), "r_rgb": rng.integers(0, 255, (n, S, S, 3), dtype=np.uint8),
         "q_u": rng.uniform(-1, 1, (n, S, S, 3)).astype(np.float16), "r_u": rng.uniform(-1, 1, (n, S, S, 3)).astype(np.float16),
         "q_visible": np.ones((n, S, S), bool), "q_mask": np.ones((n, S, S), bool), "r_mask": np.ones((n, S, S), bool),
         "gt_pose": np.tile(np.eye(4), (n, 1, 1)), "ref_pose": np.tile(np.eye(4), (n, 1, 1)), "K": np.tile(np.eye(3), (n, 1, 1)),
         "bbox_min": -np.ones((n, 3), np.float32), "bbox_max": np.ones((n, 3), np.float32),
         "diameter": np.ones(n, np.float32), "object": np.repeat(np.arange(len(sources)), per_object),
         "object_source": np.array(sources), "data_key": np.array("{}")}
    np.savez(path, **d)
    return d


def test_union_of_pair_files_keeps_the_first_files_validation(tmp_path):
    """Training on several pair files (``--pairs A --pairs B``): the validation pairs stay exactly those of A
    (objects 9 mod 10), B's pairs all become training pairs, and B's pairs of a mesh validated in A (the same
    pybullet mesh under another install prefix) are dropped."""
    pytest.importorskip("torch")
    from refpose_cv.training.refiner_train import _val_objects, load_refine_pairs_union

    rng = np.random.default_rng(0)
    a_src = [f"procedural:box{i}" for i in range(9)] + ["/x/pybullet_data/random_urdfs/491/491.obj", "procedural:cone"]
    b_src = ["/y/pybullet_data/random_urdfs/491/491.obj"] + [f"/y/pybullet_data/random_urdfs/{i}/{i}.obj" for i in range(10)]
    a = _fake_pairs(tmp_path / "a.npz", a_src, 2, rng)
    b = _fake_pairs(tmp_path / "b.npz", b_src, 3, rng)
    d = load_refine_pairs_union([tmp_path / "a.npz", tmp_path / "b.npz"])
    val = _val_objects(d["object"])
    np.testing.assert_array_equal(val, _val_objects(a["object"]))  # pairs 18, 19: object 9 of A
    np.testing.assert_array_equal(d["q_rgb"][val], a["q_rgb"][val])
    assert len(d["object"]) == 22 + 33 - 3 and not np.any(d["object"][22:] % 10 == 9)
    np.testing.assert_array_equal(d["q_rgb"][22:], b["q_rgb"][3:])  # B's first object (491) dropped
    assert d["q_img"].shape == (52, 4, 8, 8)
    single = load_refine_pairs_union(tmp_path / "a.npz")
    np.testing.assert_array_equal(single["object"], a["object"])


def test_flow_targets_warp_and_augmentation_agree():
    """Flow targets from coordinate maps recover a known shift; warping by them reproduces the query; the
    dihedral augmentation moves flow and maps together (recomputing the targets on the moved maps agrees)."""
    torch = pytest.importorskip("torch")
    from refpose_cv.training.geometry_model import flow_targets, local_correlation, warp_by_flow
    from refpose_cv.training.refiner_train import _dihedral

    S = 16
    yy, xx = np.mgrid[0:S, 0:S].astype(np.float32)
    r_u = np.stack([xx / S, yy / S, (xx * yy) / S ** 2], -1)[None] * 2 - 1  # distinct coordinates per pixel
    r_mask = np.ones((1, S, S), bool)
    q_u = np.roll(r_u, shift=(2, -3), axis=(1, 2))  # query pixel p shows the reference's p + (dx=3, dy=-2)
    q_vis = np.zeros((1, S, S), bool)
    q_vis[0, 4:12, 4:12] = True
    flow, valid = flow_targets(q_u, q_vis, r_u, r_mask)
    assert valid[0].sum() == 64 and not valid[0, 0, 0]
    np.testing.assert_allclose(flow[0, 0][valid[0]], 3.0), np.testing.assert_allclose(flow[0, 1][valid[0]], -2.0)
    r = torch.from_numpy(r_u).permute(0, 3, 1, 2)
    warped = warp_by_flow(r, flow)
    np.testing.assert_allclose(warped[0].permute(1, 2, 0).numpy()[q_vis[0]], q_u[0][q_vis[0]], atol=1e-5)
    q = torch.from_numpy(q_u).permute(0, 3, 1, 2)
    for seed in (3, 1):  # seed 3: both flips; seed 1: the transpose alone
        arrays = _dihedral([q, r, r, q, torch.from_numpy(q_vis), flow.clone(), valid], np.random.default_rng(seed),
                           more=True)
        assert not torch.equal(arrays[0], q)
        f2, v2 = flow_targets(arrays[0].permute(0, 2, 3, 1).numpy(), arrays[4].numpy(),
                              arrays[1].permute(0, 2, 3, 1).numpy(), np.ones((1, S, S), bool))
        assert torch.equal(v2, arrays[6])
        np.testing.assert_allclose(f2[0][:, v2[0]].numpy(), arrays[5][0][:, v2[0]].numpy(), atol=1e-5)
    # The local correlation peaks at the true offset (dy = -2, dx = +3 -> index (1, 6) of a 7 x 7 window).
    c = local_correlation(q, r, 3)
    assert int(c[0, :, 8, 8].argmax()) == (-2 + 3) * 7 + (3 + 3)
