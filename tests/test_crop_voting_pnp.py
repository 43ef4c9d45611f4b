import cv2
import numpy as np
import pytest

from refpose_cv.crop import bbox_from_mask, crop_image, make_crop, validate_bbox
from refpose_cv.errors import DetectionError
from refpose_cv.geometry import make_pose, project_points
from refpose_cv.pnp import solve_pnp
from refpose_cv.voting import medoid_vote

from helpers import random_rotation


def test_crop_K_round_trip():
    """Projecting with the crop's K equals projecting with K and mapping into the crop."""
    rng = np.random.default_rng(0)
    K = np.array([[600.0, 0, 320.0], [0, 590.0, 240.0], [0, 0, 1]])
    crop = make_crop([100.3, 80.2, 120.0, 90.5], K, size=256, enlarge=1.4)
    T = make_pose(random_rotation(rng), [0, 0, 500.0])
    pts = rng.uniform(-50, 50, (50, 3))
    uv_img = project_points(pts, T, K)
    assert np.allclose(project_points(pts, T, crop.K), crop.to_crop(uv_img), atol=1e-9)
    assert np.allclose(crop.to_image(crop.to_crop(uv_img)), uv_img, atol=1e-9)
    # The box centre maps to the crop centre.
    centre = np.array([[100.3 - 0.5 + 60.0, 80.2 - 0.5 + 45.25]])
    assert np.allclose(crop.to_crop(centre), [[127.5, 127.5]], atol=1e-9)


def test_crop_image_is_consistent_with_K():
    img = np.zeros((240, 320), np.uint8)
    img[100, 150] = 255
    crop = make_crop([120, 80, 60, 50], np.eye(3), size=128, enlarge=1.2)
    out = crop_image(img.astype(np.float32), crop, interpolation=cv2.INTER_LINEAR)
    v, u = np.unravel_index(np.argmax(out), out.shape)
    expect = crop.to_crop(np.array([[150.0, 100.0]]))[0]
    assert abs(u - expect[0]) <= 1 and abs(v - expect[1]) <= 1
    # Intensity-weighted centre is exact to sub-pixel precision.
    ys, xs = np.mgrid[0:128, 0:128]
    assert (out * xs).sum() / out.sum() == pytest.approx(expect[0], abs=0.05)
    assert (out * ys).sum() / out.sum() == pytest.approx(expect[1], abs=0.05)


def test_bbox_validation():
    with pytest.raises(DetectionError, match="empty"):
        validate_bbox([10, 10, 0, 5], (100, 100))
    with pytest.raises(DetectionError, match="outside"):
        validate_bbox([200, 10, 20, 20], (100, 100))
    with pytest.raises(DetectionError, match="4 finite"):
        validate_bbox([1, 2, 3], (100, 100))
    with pytest.raises(DetectionError, match="empty"):
        bbox_from_mask(np.zeros((10, 10), bool))
    m = np.zeros((20, 30), bool)
    m[5:9, 10:20] = True
    assert bbox_from_mask(m).tolist() == [10, 5, 10, 4]


def test_medoid_rejects_outliers():
    """Three candidates agree, one is far off: the medoid picks an agreeing one; the mean would not."""
    rng = np.random.default_rng(0)
    truth = rng.uniform(-50, 50, (16, 16, 3)).astype(np.float32)
    cands = np.stack([truth + rng.normal(0, 0.5, truth.shape).astype(np.float32) for _ in range(4)])
    cands[2] += 200.0  # one wrong template everywhere
    valid = np.ones(cands.shape[:3], bool)
    valid[0, :4] = False  # some missing votes
    g, mask = medoid_vote(cands, valid)
    assert mask.all()
    assert np.abs(g - truth).max() < 3.0
    assert np.abs(cands.mean(0) - truth).max() > 40.0
    # Pixels with no valid vote are masked out.
    valid[:, 0, 0] = False
    g, mask = medoid_vote(cands, valid)
    assert not mask[0, 0] and np.all(g[0, 0] == 0)
    with pytest.raises(ValueError, match="candidates"):
        medoid_vote(cands[..., :2], valid)


def test_pnp_round_trip_with_outliers():
    rng = np.random.default_rng(3)
    K = np.array([[600.0, 0, 128], [0, 600.0, 128], [0, 0, 1]])
    T = make_pose(random_rotation(rng), [5.0, -8.0, 450.0])
    obj = rng.uniform(-60, 60, (600, 3))
    img = project_points(obj, T, K) + rng.normal(0, 0.3, (600, 2))
    img[:150] = rng.uniform(0, 256, (150, 2))  # 25 % outliers
    res = solve_pnp(img, obj, K, reproj_px=2.0, rng=0)
    assert res.success
    R_err = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ res.cam_from_obj[:3, :3]) - 1) / 2, -1, 1)))
    assert R_err < 0.5 and np.linalg.norm(res.cam_from_obj[:3, 3] - T[:3, 3]) < 3.0
    assert 0.7 < res.inlier_ratio < 0.8
    fail = solve_pnp(img[:5], obj[:5], K)
    assert not fail.success and "correspondences" in fail.reason
