"""End to end: the estimator on rendered scenes with known poses, and its input errors."""

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import CameraError, DetectionError, ImageError, InputError, InputTypeError, MeshError
from refpose_cv.geometry import rotation_angle_deg

from helpers import synthetic_query, textured_box


@pytest.fixture(scope="module")
def estimator(renderer, box_mesh, tmp_path_factory):
    est = PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path_factory.mktemp("cache"))
    yield est
    est.close()


def test_known_poses_are_recovered(estimator, renderer, box_mesh):
    """Rendered queries over a photo background: rotation within 5 deg, translation within 5 % of the
    diameter for at least 4 of 5 random poses (box + mask given, as with BOP ground-truth detections)."""
    rng = np.random.default_rng(11)
    errors = []
    for _ in range(5):
        img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
        res = estimator.estimate(img, K, bbox=bbox_from_mask(mask), mask=mask)
        assert res.success, res.reason
        assert res.R.shape == (3, 3) and res.t.shape == (3,) and res.rvec.shape == (3, 1)
        assert np.allclose(res.R @ res.R.T, np.eye(3), atol=1e-6)
        assert 0.0 <= res.score <= 1.0
        assert {"templates", "selection", "warping_pnp", "refinement", "total"} <= set(res.timings)
        errors.append((rotation_angle_deg(T[:3, :3], res.R), np.linalg.norm(T[:3, 3] - res.t) / box_mesh.diameter))
    errors = np.array(errors)
    good = (errors[:, 0] < 5.0) & (errors[:, 1] < 0.05)
    assert good.sum() >= 4, f"errors (deg, fraction of diameter): {errors.round(3).tolist()}"


def test_box_only_detection(estimator, renderer, box_mesh):
    """Without a mask the box alone must still give a pose close to the truth."""
    rng = np.random.default_rng(5)
    img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
    res = estimator.estimate(img, K, bbox=bbox_from_mask(mask))
    assert res.success
    assert rotation_angle_deg(T[:3, :3], res.R) < 10.0
    assert np.linalg.norm(T[:3, 3] - res.t) < 0.1 * box_mesh.diameter


def test_results_repeat_with_the_same_seed(estimator, renderer, box_mesh):
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(2))
    a = estimator.estimate(img, K, bbox=bbox_from_mask(mask), mask=mask)
    b = estimator.estimate(img, K, bbox=bbox_from_mask(mask), mask=mask)
    assert np.allclose(a.cam_from_obj, b.cam_from_obj)


def test_template_cache_is_reused(renderer, box_mesh, tmp_path):
    est = PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path)
    bank = est.template_bank()
    assert not bank.from_cache and bank.n == EstimatorConfig().n_templates and bank.build_seconds > 0
    assert len(list(tmp_path.glob("*.npz"))) == 1
    again = PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path).template_bank()
    assert again.from_cache and np.allclose(again.cam_from_obj, bank.cam_from_obj)
    # A different mesh gets a different cache entry.
    PoseEstimator(textured_box((60.0, 40.0, 20.0)), renderer=renderer, cache_dir=tmp_path).template_bank()
    assert len(list(tmp_path.glob("*.npz"))) == 2


def test_bad_input_errors(estimator, renderer, box_mesh):
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(0))
    box = bbox_from_mask(mask)
    with pytest.raises(InputTypeError, match="image_bgr"):
        estimator.estimate(img.tolist(), K, bbox=box)
    with pytest.raises(ImageError, match="uint8"):
        estimator.estimate(img.astype(np.float32), K, bbox=box)
    with pytest.raises(ImageError, match="shape"):
        estimator.estimate(img[..., :2], K, bbox=box)
    with pytest.raises(CameraError, match="shape"):
        estimator.estimate(img, K[:2], bbox=box)
    with pytest.raises(CameraError, match="positive"):
        estimator.estimate(img, np.diag([-600.0, 600.0, 1.0]), bbox=box)
    with pytest.raises(CameraError, match="principal point"):
        estimator.estimate(img, K * [[4], [4], [1]], bbox=box)
    with pytest.raises(DetectionError, match="empty"):
        estimator.estimate(img, K, bbox=[10, 10, 0, 0])
    with pytest.raises(DetectionError, match="outside"):
        estimator.estimate(img, K, bbox=[1000, 1000, 50, 50])
    with pytest.raises(DetectionError, match="mask"):
        estimator.estimate(img, K, mask=np.zeros(img.shape[:2], bool))
    with pytest.raises(DetectionError, match="shape"):
        estimator.estimate(img, K, mask=np.ones((10, 10), bool))
    with pytest.raises(InputError, match="obj_id"):
        estimator.estimate(img, K, bbox=box, obj_id=42)
    with pytest.raises(MeshError):
        PoseEstimator("/nonexistent/mesh.ply", renderer=renderer).mesh()
    with pytest.raises(InputError, match="k"):
        EstimatorConfig(k=0)
    with pytest.raises(InputError, match="selector"):
        EstimatorConfig(selector="magic")


def _rotated(cam_from_obj, rvec):
    """``cam_from_obj`` turned by the Rodrigues vector ``rvec`` (camera frame) about the object's origin."""
    import cv2

    out = cam_from_obj.copy()
    out[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64))[0] @ cam_from_obj[:3, :3]
    return out


def test_refine_brings_a_near_pose_closer(estimator, renderer, box_mesh):
    """refine() from the truth turned by 4.5 deg: the rotation error shrinks by 40 % or more, t within 5 % of D."""
    for seed in (20, 21, 22):
        img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(seed))
        start = _rotated(T, [0.06, -0.04, 0.03])
        res = estimator.refine(img, K, start, bbox=bbox_from_mask(mask), mask=mask)
        assert res.success, res.reason
        assert {"refinement", "total"} <= set(res.timings)
        assert np.array_equal(res.coarse_cam_from_obj, start)
        before, after = rotation_angle_deg(T[:3, :3], start[:3, :3]), rotation_angle_deg(T[:3, :3], res.R)
        assert after < 0.6 * before, (seed, before, after)
        assert np.linalg.norm(T[:3, 3] - res.t) < 0.05 * box_mesh.diameter


def test_refine_checks_plausibility_as_estimate_does(renderer, box_mesh, tmp_path):
    """With no iterations the refined pose is the start: one off the detection box, or behind the camera, is a
    failure naming why (the same check as estimate's), the true pose a success."""
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(20))
    box = bbox_from_mask(mask)
    aside, behind = T.copy(), T.copy()
    aside[0, 3] += 400.0  # ~40 degrees off the optical axis at ~0.5 m: nowhere near the box
    behind[2, 3] = -T[2, 3]
    config = EstimatorConfig(refine_iterations=0)
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=config) as est:
        off = est.refine(img, K, aside, bbox=box)
        assert not off.success and "does not overlap the detection box" in off.reason
        back = est.refine(img, K, behind, bbox=box)
        assert not back.success and "behind the camera" in back.reason
        assert est.refine(img, K, T, bbox=box).success
        with pytest.raises(InputError, match="cam_from_obj"):
            est.refine(img, K, T[:3], bbox=box)
