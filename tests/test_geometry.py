import cv2
import numpy as np
import pytest

from refpose_cv.errors import CameraError, InputTypeError
from refpose_cv.geometry import (invert_pose, make_pose, pose_from_rvec_tvec, project_points, rotation_angle_deg,
                                 rvec_tvec_from_pose, validate_K)

from helpers import random_rotation


def test_pose_inverse_and_rvec_round_trip():
    rng = np.random.default_rng(0)
    T = make_pose(random_rotation(rng), [10.0, -5.0, 300.0])
    assert np.allclose(T @ invert_pose(T), np.eye(4), atol=1e-12)
    rvec, tvec = rvec_tvec_from_pose(T)
    assert rvec.shape == (3, 1) and tvec.shape == (3, 1)
    assert np.allclose(pose_from_rvec_tvec(rvec, tvec), T, atol=1e-12)


def test_project_points_matches_opencv():
    rng = np.random.default_rng(1)
    T = make_pose(random_rotation(rng), [20.0, 10.0, 500.0])
    K = np.array([[610.0, 0.0, 321.0], [0, 605.0, 239.0], [0, 0, 1]])
    pts = rng.uniform(-50, 50, (100, 3))
    rvec, tvec = rvec_tvec_from_pose(T)
    ref, _ = cv2.projectPoints(pts, rvec, tvec, K, None)
    assert np.allclose(project_points(pts, T, K), ref.reshape(-1, 2), atol=1e-9)


def test_rotation_angle():
    R = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(30.0)]))[0]
    assert rotation_angle_deg(np.eye(3), R) == pytest.approx(30.0, abs=1e-9)


@pytest.mark.parametrize("bad, msg", [
    (np.eye(2), "shape"),
    (np.array([[-500, 0, 320], [0, 500, 240], [0, 0, 1.0]]), "positive"),
    (np.array([[500, 0, 320], [0, 500, 240], [0, 1, 1.0]]), "last row"),
    (np.array([[500, 0, np.nan], [0, 500, 240], [0, 0, 1.0]]), "non-finite"),
])
def test_validate_K_errors(bad, msg):
    with pytest.raises(CameraError, match=msg):
        validate_K(bad)


def test_validate_K_resolution_mismatch():
    K = np.array([[500, 0, 2000.0], [0, 500, 1500.0], [0, 0, 1]])
    with pytest.raises(CameraError, match="principal point"):
        validate_K(K, image_size=(480, 640))
    with pytest.raises(InputTypeError):
        validate_K("not a matrix")
    assert validate_K(np.eye(3).ravel().tolist()).shape == (3, 3)
