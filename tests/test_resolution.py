"""Resolution matching for small objects (refpose_cv.resolution): real EGL renders, the real encoder ONNX."""

import dataclasses

import cv2
import numpy as np
import pytest

from helpers import textured_box
from refpose_cv import PoseEstimator
from refpose_cv.config import EstimatorConfig, TemplateParams
from refpose_cv.crop import bbox_from_mask, crop_image, make_crop
from refpose_cv.errors import InputError
from refpose_cv.flow import FlowEstimator
from refpose_cv.geometry import make_pose
from refpose_cv.photometric import local_normalize, to_gray
from refpose_cv.resolution import LevelSelector, degrade_to, nearest_level, upsampling_factor
from refpose_cv.selection import QueryCrop
from refpose_cv.selection.encoder_selector import EncoderSelector
from refpose_cv.templates import TEMPLATE_LIGHT, build_template_bank, level_features

K_IMAGE = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def camera_image(renderer, mesh, cam_from_obj, *, supersample=4, background=False):
    """A 640x480 image as a camera sees it: rendered ``supersample`` times finer (over a photograph with
    ``background``, else black), then area-averaged per pixel (each camera pixel integrates the scene).
    Returns (rgb uint8, mask bool)."""
    K_fine = K_IMAGE.copy()
    K_fine[:2] *= supersample
    K_fine[:2, 2] += (supersample - 1) / 2.0  # pixel centres at integers in both images
    o = renderer.render(mesh, cam_from_obj, K_fine, (480 * supersample, 640 * supersample), light=TEMPLATE_LIGHT)
    fine = o.rgb
    if background:
        from skimage import data

        photo = cv2.resize(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR), fine.shape[1::-1])
        fine = np.where(o.mask[..., None], o.rgb, photo)
    rgb = cv2.resize(fine, (640, 480), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(o.mask.astype(np.float32), (640, 480), interpolation=cv2.INTER_AREA) > 0.5
    return rgb, mask


def test_degrade_and_levels():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    assert degrade_to(img, 1.0) is img and degrade_to(img, 0.5) is img
    soft = degrade_to(img, 4.0)
    assert soft.shape == img.shape and soft.dtype == np.uint8
    # Detail finer than s pixels is gone: the local variation of the noise drops by far.
    assert np.abs(np.diff(soft.astype(float), axis=1)).mean() < 0.4 * np.abs(np.diff(img.astype(float), axis=1)).mean()
    # A flat image stays flat (the degradation keeps brightness).
    flat = np.full((32, 32, 3), 77, np.uint8)
    np.testing.assert_array_equal(degrade_to(flat, 3.0), flat)
    with pytest.raises(InputError, match="s: expected a positive"):
        degrade_to(img, 0.0)
    assert [nearest_level(s) for s in (0.3, 1.0, 1.3, 1.5, 2.8, 3.0, 9.0)] == [1.0, 1.0, 1.0, 2.0, 2.0, 4.0, 4.0]
    crop = make_crop([100, 100, 40, 20], K_IMAGE, size=256, enlarge=1.4)
    assert upsampling_factor(crop) == pytest.approx(256 / 56)
    with pytest.raises(InputError, match="level"):
        LevelSelector(EncoderSelector.__new__(EncoderSelector), 0.5)


def test_matched_reference_is_closer_to_an_upscaled_query(renderer, box_mesh):
    """A box of about 45 px upscaled into the 256-px crop: the reference render degraded to the crop's
    resolution matches the query crop better than the sharp render does (in the locally normalised gray that
    flow and the agreement score compare)."""
    pose = make_pose(cv2.Rodrigues(np.array([0.5, -0.7, 0.3]))[0], np.array([20.0, -10.0, 1500.0]))
    rgb, mask = camera_image(renderer, box_mesh, pose)
    crop = make_crop(bbox_from_mask(mask), K_IMAGE, size=256, enlarge=1.4)
    s = upsampling_factor(crop)
    assert s > 3.0
    query = local_normalize(to_gray(crop_image(rgb, crop))).astype(float)
    ref = renderer.render(box_mesh, pose, crop.K, (256, 256), light=TEMPLATE_LIGHT)
    inside = cv2.erode(ref.mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    sharp = np.abs(local_normalize(to_gray(ref.rgb)).astype(float) - query)[inside].mean()
    matched = np.abs(local_normalize(to_gray(degrade_to(ref.rgb, s))).astype(float) - query)[inside].mean()
    assert matched < 0.85 * sharp


def test_level_features_raise_the_true_templates_score(renderer, box_mesh, tmp_path):
    """Queries rendered small at a template's own viewpoint: against the templates degraded to the query's level,
    the true template scores higher, and ranks no worse, than against the sharp templates."""
    params = TemplateParams(n_templates=32)
    with EncoderSelector() as sel:
        bank = build_template_bank(box_mesh, renderer, sel, params, cache_dir=tmp_path)
        levels = level_features(bank, box_mesh, renderer, sel, params, (1.0, 4.0), cache_dir=tmp_path)
        assert levels[1.0] is bank.features and len(list(tmp_path.glob("*.npz"))) == 2
        gains, ranks = [], []
        for n in (0, 9, 17, 26):
            far = bank.cam_from_obj[n].copy()
            far[:3, 3] *= 4.5  # the same view, 4.5 times as far: about 4x upsampled in the crop
            far[:2, 3] += (40.0, -30.0)
            rgb, mask = camera_image(renderer, box_mesh, far)
            crop = make_crop(bbox_from_mask(mask), K_IMAGE, size=256, enlarge=1.4)
            assert nearest_level(upsampling_factor(crop)) == 4.0
            q = QueryCrop(crop_image(rgb, crop), crop_image(mask, crop, interpolation=cv2.INTER_NEAREST))
            sharp = sel.score(q, levels[1.0], np.zeros(1))[0]
            matched = sel.score(q, levels[4.0], np.zeros(1))[0]
            gains.append(matched[n] - sharp[n])
            ranks.append(((sharp > sharp[n]).sum(), (matched > matched[n]).sum()))
        assert min(gains) > 0, gains
        assert all(m <= s for s, m in ranks), ranks
        # The level's features come back from the cache unchanged.
        again = level_features(bank, box_mesh, renderer, sel, params, (4.0,), cache_dir=tmp_path)
        np.testing.assert_array_equal(again[4.0]["enc_feat_feat16"], levels[4.0]["enc_feat_feat16"])


def test_switches_leave_large_objects_bit_identical(renderer, box_mesh, tmp_path):
    """An object whose query and refinement crops are no enlargements (s <= 1: about 200 px, s 0.83-0.84) is
    estimated exactly as without matching; the switches off are the default."""
    assert not EstimatorConfig().resolution_select and not EstimatorConfig().resolution_render
    pose = make_pose(cv2.Rodrigues(np.array([0.4, 0.6, -0.2]))[0], np.array([10.0, 5.0, 230.0]))
    rgb, mask = camera_image(renderer, box_mesh, pose, supersample=1)
    assert upsampling_factor(make_crop(bbox_from_mask(mask), K_IMAGE)) < 1.0
    base = EstimatorConfig(n_templates=32, hypotheses=2, keypoint_hypotheses=0)
    poses = []
    for on in (False, True):
        cfg = base.with_(resolution_select=on, resolution_render=on)
        with PoseEstimator(box_mesh, config=cfg, renderer=renderer, cache_dir=tmp_path) as est:
            res = est.estimate(rgb, K_IMAGE, mask=mask)
        assert res.success
        poses.append(res.cam_from_obj)
    np.testing.assert_array_equal(poses[0], poses[1])


def test_matched_refinement_agrees_better_at_the_true_pose(renderer, box_mesh):
    """The render-and-compare agreement of refinement at the true pose of a small (upscaled) object is higher with
    the reference degraded to the crop's resolution; it is unchanged where the crop is no enlargement."""
    from refpose_cv.crop import ImageQuery
    from refpose_cv.refine import RefineState, refine_classical

    rng = np.random.default_rng(0)
    flow = FlowEstimator(preset="fast")
    for z, expect_gain in ((1500.0, True), (230.0, False)):
        pose = make_pose(cv2.Rodrigues(np.array([0.5, -0.7, 0.3]))[0], np.array([20.0, -10.0, z]))
        rgb, mask = camera_image(renderer, box_mesh, pose, background=True)
        query = ImageQuery(rgb, K_IMAGE, mask)
        base = EstimatorConfig().refine_params(with_mask=True)
        scores = [refine_classical(query, RefineState(pose), box_mesh, renderer, flow,
                                   dataclasses.replace(base, match_resolution=on), iterations=0, rng=rng).agreement
                  for on in (False, True)]
        if expect_gain:
            assert scores[1] > scores[0] + 0.02, scores
        else:
            assert scores[1] == scores[0]


def test_synth_size_range_makes_small_objects(tmp_path):
    """``refpose synth --size-range`` sets the projected diameter (fraction of the image height): every visible box
    of a 0.08-0.12 set is at most 0.12 x 240 px on its longer side; a malformed range is refused."""
    import json

    from click.testing import CliRunner

    from cli.main import cli

    ds = tmp_path / "ds"
    res = CliRunner().invoke(cli, ["synth", str(ds), "--procedural", "2", "--images", "2", "--width", "320",
                                   "--height", "240", "--size-range", "0.08", "0.12", "--seed", "5"])
    assert res.exit_code == 0, res.output
    sides = [max(o["bbox_obj"][2:]) for f in ds.glob("test/*/scene_gt_info.json")
             for objs in json.loads(f.read_text()).values() for o in objs]
    assert sides and max(sides) <= 0.12 * 240 + 2
    bad = CliRunner().invoke(cli, ["synth", str(tmp_path / "b"), "--procedural", "1", "--size-range", "0.3", "1.5"])
    assert bad.exit_code != 0 and "size_fraction" in bad.output
