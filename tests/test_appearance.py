"""Appearance agreement tells a pose from its silhouette twin on a textured box."""

import numpy as np

from refpose_cv.appearance import gradient_ncc, pose_appearance
from refpose_cv.geometry import make_pose
from refpose_cv.refine import projected_bbox

from helpers import synthetic_query


def test_the_truth_beats_its_silhouette_twin(renderer, box_mesh):
    """The box turned 180 degrees about its own z axis has the same outline; the texture differs."""
    rng = np.random.default_rng(8)
    wins = 0
    for _ in range(4):
        img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
        twin = T @ make_pose(np.diag([-1.0, -1.0, 1.0]), np.zeros(3))
        box = projected_bbox(box_mesh, T, K)
        a_true = pose_appearance(img, K, mask, box_mesh, renderer, T, box)
        a_twin = pose_appearance(img, K, mask, box_mesh, renderer, twin, box)
        assert -1.0 <= a_twin <= 1.0 and a_true > 0.5
        wins += a_true > a_twin + 0.1
    assert wins == 4


def test_gradient_ncc_basic_cases():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 255, (64, 64)).astype(np.uint8)
    region = np.ones((64, 64), bool)
    assert gradient_ncc(img, img, region) > 0.999
    assert gradient_ncc(img, (img * 0.5 + 60).astype(np.uint8), region) > 0.99  # contrast and offset change
    assert gradient_ncc(img, img, np.zeros_like(region)) == 0.0
