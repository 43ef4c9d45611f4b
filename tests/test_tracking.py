"""Tracking: synthetic sequences (real EGL renders), the constant-velocity model, re-detection, the CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli
from helpers import random_rotation
from refpose_cv.bop.dataset import read_bop_dataset
from refpose_cv.bop.results import read_bop_results
from refpose_cv.bop.tracking import track_bop_scene
from refpose_cv.errors import InputError, InputTypeError
from refpose_cv.geometry import make_pose, rotation_angle_deg
from refpose_cv.synth.sequence import SequenceConfig, generate_sequence, sample_trajectory
from refpose_cv.tracking import PoseTracker, TrackerConfig, predict_constant_velocity

SEQ = SequenceConfig(n_images=12, width=400, height=300, focal=400.0, size_fraction=0.45)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("tracking-cache")


@pytest.fixture(scope="module")
def sequence(tmp_path_factory, box_mesh, renderer):
    """A 12-frame BOP scene of the textured box in smooth motion (400 x 300)."""
    out = tmp_path_factory.mktemp("seq")
    generate_sequence(out, [box_mesh], SEQ, 0, renderer=renderer)
    return out


def test_sequence_is_one_smooth_bop_scene(sequence):
    ds = read_bop_dataset(sequence)
    assert ds.scene_ids == (0,)
    scene = ds.load_scene(0)
    assert sorted(scene.images) == list(range(12))
    poses = [scene.images[i].gt[0].cam_from_obj for i in range(12)]
    steps = [rotation_angle_deg(a[:3, :3], b[:3, :3]) for a, b in zip(poses, poses[1:])]
    moves = [np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(poses, poses[1:])]
    # It moves every frame, smoothly: a few degrees and millimetres per frame, no jumps.
    assert min(steps) > 0.05 and max(steps) < 3.0
    assert max(moves) < 0.25 * ds.models_info[1].diameter
    a = scene.images[0].load_rgb()
    assert a.shape == (300, 400, 3) and not np.array_equal(a, scene.images[1].load_rgb())


def test_motion_blur_follows_the_motion(box_mesh, renderer):
    """With exposure the object's rim is smeared (fewer strong gradients) compared with a sharp frame."""
    from refpose_cv.render import Light
    from refpose_cv.synth.sequence import render_sequence_frame

    cfg = SEQ.__class__(**{**SEQ.__dict__, "orbit_deg_per_frame": 3.0, "noise_sigma": 0.0})
    tr = sample_trajectory([box_mesh.diameter], cfg, 1)
    bg = np.full((cfg.height + 200, cfg.width + 200, 3), 90, np.uint8)
    rng = np.random.default_rng(0)
    sharp = render_sequence_frame(renderer, [box_mesh], 3, tr, cfg.__class__(**{**cfg.__dict__, "exposure": 0.0}), bg,
                                  Light(), rng)
    blurred = render_sequence_frame(renderer, [box_mesh], 3, tr, cfg, bg, Light(), rng)
    g = [cv2.Laplacian(cv2.cvtColor(x.rgb, cv2.COLOR_BGR2GRAY), cv2.CV_32F).var() for x in (sharp, blurred)]
    assert g[1] < 0.8 * g[0]
    assert np.array_equal(sharp.instances[0].cam_from_obj, blurred.instances[0].cam_from_obj)


def test_constant_velocity_prediction_is_exact_for_constant_motion():
    rng = np.random.default_rng(3)
    step = make_pose(cv2.Rodrigues(np.array([0.02, -0.01, 0.03]))[0], np.array([2.0, -1.0, 4.0]))
    prev = make_pose(random_rotation(rng), np.array([10.0, 20.0, 500.0]))
    last = step @ prev
    assert np.allclose(predict_constant_velocity(last, prev), step @ last, atol=1e-9)
    assert np.allclose(predict_constant_velocity(last, None), last)
    half = predict_constant_velocity(last, prev, share=0.5)
    assert rotation_angle_deg(half[:3, :3], last[:3, :3]) == pytest.approx(0.5 * rotation_angle_deg(step[:3, :3], np.eye(3)))


def test_tracks_a_short_sequence_with_bounded_error(sequence, cache):
    # The object spans ~130 px: the full-size crop keeps the refinement unbiased at that size (at 128 px the
    # classical refiner settles ~4 deg off on this image).
    config = TrackerConfig(crop_size=256)
    track = track_bop_scene(sequence, 0, 1, lambda p: PoseTracker(p, cache_dir=cache, config=config))
    diameter = read_bop_dataset(sequence).models_info[1].diameter
    assert [f.index for f in track.frames] == list(range(12)) and track.frames[0].status == "init"
    re = [rotation_angle_deg(f.cam_from_obj[:3, :3], g[:3, :3]) for f, g in zip(track.frames, track.gt)]
    te = [np.linalg.norm(f.cam_from_obj[:3, 3] - g[:3, 3]) / diameter for f, g in zip(track.frames, track.gt)]
    # Bounded error over the whole sequence: no drift in rotation; the translation error is mostly the first
    # estimate's depth error (~30 % of the diameter here), carried along but not growing.
    assert np.median(re) < 5.0 and max(re) < 10.0
    assert max(te) < 0.6 and te[-1] < te[0] + 0.2
    assert len(track.estimates) == 12 and all(e.time > 0 for e in track.estimates)
    # Tracked frames are much cheaper than the full estimate of the first one.
    tracked = [f.seconds for f in track.frames if f.status == "tracked"]
    assert tracked and np.median(tracked) < 0.5 * track.frames[0].seconds


def _render(renderer, mesh, pose, K, size, rng):
    o = renderer.render(mesh, pose, K, size)
    bg = np.full(size + (3,), 60, np.uint8)
    bg[:, ::16] = 200  # some stripes
    img = np.where(o.mask[..., None], o.rgb, bg)
    return np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8), o.mask


def test_redetection_triggers_when_the_object_jumps(box_mesh, renderer, cache):
    """Five frames of slow motion, then the object turns 70 degrees at once: the refinement from the
    prediction cannot follow, the score drops, and the re-detection (full estimate) finds the new pose."""
    rng = np.random.default_rng(5)
    K = np.array([[500.0, 0, 200.0], [0, 500.0, 150.0], [0, 0, 1]])
    size = (300, 400)
    R0 = random_rotation(np.random.default_rng(11))
    poses = [make_pose(cv2.Rodrigues(np.array([0.0, 0.01 * i, 0.0]))[0] @ R0, np.array([3.0 * i, 0.0, 450.0]))
             for i in range(5)]
    jumped = make_pose(cv2.Rodrigues(np.array([0.0, 0.0, np.radians(70.0)]))[0] @ poses[-1][:3, :3],
                       poses[-1][:3, 3])
    poses += [jumped, jumped]
    frames = [_render(renderer, box_mesh, T, K, size, rng) for T in poses]
    est = PoseTracker(box_mesh, cache_dir=cache)
    with est as tracker:
        first = tracker.start(frames[0][0], K, mask=frames[0][1])
        out = [first] + [tracker.step(img, K) for img, _ in frames[1:]]
    assert [f.status for f in out[1:5]] == ["tracked"] * 4
    assert out[5].status == "redetected"
    assert rotation_angle_deg(out[5].cam_from_obj[:3, :3], jumped[:3, :3]) < 10.0
    assert "redetection" in out[5].result.timings
    # Without re-detection the same jump is reported lost (or tracked badly), never redetected.
    with PoseTracker(box_mesh, cache_dir=cache, config=TrackerConfig(redetect=False)) as tracker:
        tracker.start(frames[0][0], K, mask=frames[0][1])
        statuses = [tracker.step(img, K).status for img, _ in frames[1:]]
    assert "redetected" not in statuses and statuses[4] == "lost"


def test_tracker_errors(box_mesh, renderer):
    with pytest.raises(InputError, match="lost_score"):
        TrackerConfig(lost_score=2.0)
    with pytest.raises(InputError, match="refine_iterations"):
        TrackerConfig(refine_iterations=0)
    with pytest.raises(InputError, match="unknown"):
        TrackerConfig().with_(nonsense=1)
    with pytest.raises(InputTypeError, match="config"):
        PoseTracker(box_mesh, config=object())
    with PoseTracker(box_mesh) as tracker:
        with pytest.raises(InputError, match="start"):
            tracker.step(np.zeros((64, 64, 3), np.uint8), np.eye(3))
    with pytest.raises(InputError, match="close"):
        tracker.start(np.zeros((64, 64, 3), np.uint8), np.eye(3), bbox=[1, 1, 10, 10])


# -- the command line ------------------------------------------------------------------------------------------
def _first_box(sequence) -> str:
    info = json.loads((sequence / "test" / "000000" / "scene_gt_info.json").read_text())
    return ",".join(str(v) for v in info["0"][0]["bbox_visib"])


def test_cli_tracks_a_folder_of_frames(sequence, cache, tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["track", str(sequence / "test" / "000000" / "rgb"), "--mesh",
                                   str(sequence / "models" / "obj_000001.ply"), "--camera", str(sequence / "camera.json"),
                                   "--bbox", _first_box(sequence), "--out", str(out), "--cache", str(cache),
                                   "--max-frames", "6"])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "poses.json").read_text())
    assert [f["name"] for f in data["frames"]] == [f"{i:06d}.png" for i in range(6)]
    assert data["frames"][0]["status"] == "init" and all(f["status"] in ("tracked", "redetected", "lost")
                                                          for f in data["frames"][1:])
    lines = (out / "poses.csv").read_text().splitlines()
    assert lines[0] == "frame,name,status,score,R,t,seconds" and len(lines) == 7
    cap = cv2.VideoCapture(str(out / "overlay.avi"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 6
    assert "6 frames" in res.output


def test_cli_tracks_a_video_with_K_and_init_json(sequence, cache, tmp_path):
    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (400, 300))
    for i in range(5):
        w.write(cv2.imread(str(sequence / "test" / "000000" / "rgb" / f"{i:06d}.png")))
    w.release()
    cam = json.loads((sequence / "camera.json").read_text())
    init = tmp_path / "init.json"
    init.write_text(json.dumps({"bbox": [float(v) for v in _first_box(sequence).split(",")]}))
    out = tmp_path / "vout"
    res = CliRunner().invoke(cli, ["track", str(video), "--mesh", str(sequence / "models" / "obj_000001.ply"),
                                   "--K", f"{cam['fx']},{cam['fy']},{cam['cx']},{cam['cy']}", "--init", str(init),
                                   "--out", str(out), "--cache", str(cache), "--overlay", "frames"])
    assert res.exit_code == 0, res.output
    frames = json.loads((out / "poses.json").read_text())["frames"]
    assert len(frames) == 5 and frames[0]["success"]
    assert sorted(p.name for p in (out / "overlays").iterdir()) == [f"clip_{i:06d}.png" for i in range(5)]
    bad = CliRunner().invoke(cli, ["track", str(video), "--mesh", str(sequence / "models" / "obj_000001.ply"),
                                   "--K", "1,2,3", "--bbox", "1,1,5,5", "--out", str(out)])
    assert bad.exit_code != 0 and "4 comma-separated numbers" in bad.output


def test_cli_bop_track_csv_passes_bop_eval(sequence, cache, tmp_path):
    csv = tmp_path / "track.csv"
    res = CliRunner().invoke(cli, ["track", "--bop", str(sequence), "--scene", "0", "--obj-id", "1", "--out", str(csv),
                                   "--cache", str(cache)])
    assert res.exit_code == 0, res.output
    rows = read_bop_results(csv)
    assert [r.im_id for r in rows] == list(range(12)) and all(r.time > 0 for r in rows)
    assert len({r.time for r in rows}) > 1  # each frame's own time
    ev = CliRunner().invoke(cli, ["bop", "eval", str(sequence), str(csv), "--no-progress"])
    assert ev.exit_code == 0, ev.output
    ar = float(ev.output.splitlines()[0].split(":")[1])
    assert 0.0 < ar <= 1.0
    bad = CliRunner().invoke(cli, ["track", "--bop", str(sequence), "--scene", "7", "--obj-id", "1", "--out", str(csv)])
    assert bad.exit_code != 0 and "scene" in bad.output
