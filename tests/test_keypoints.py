"""Keypoint hypotheses: SIFT matches against the templates' geometry recover a known pose of a rendered
textured object; an untextured object gives none, without an error."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import bbox_from_mask, make_crop
from refpose_cv.errors import InputError
from refpose_cv.estimator import _object_region, _query_crop
from refpose_cv.geometry import rotation_angle_deg
from refpose_cv.keypoints import cached_template_keypoints, keypoint_hypotheses, template_keypoints
from refpose_cv.mesh import mesh_from_arrays

from helpers import synthetic_query

N_TEMPLATES = 64  # half the default bank: the test's cost, not the method's accuracy, sets it
ROT_TOL_DEG = 5.0
T_TOL_DIAMETERS = 0.05


def _printed_texture(seed: int = 0, size: int = 1024) -> np.ndarray:
    """(size, size, 3) uint8 RGB: a package-print-like pattern of random coloured rectangles and discs."""
    rng = np.random.default_rng(seed)
    img = np.full((size, size, 3), 200, np.uint8)
    for _ in range(400):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        (x, y), side = rng.integers(0, size, 2), int(rng.integers(8, 60))
        if rng.random() < 0.5:
            cv2.rectangle(img, (int(x), int(y)), (int(x + side), int(y + side * rng.uniform(0.3, 2.0))), colour, -1)
        else:
            cv2.circle(img, (int(x), int(y)), side // 2, colour, -1)
    return img


def _printed_box(size=(120.0, 80.0, 50.0), *, textured: bool = True):
    """A box (mm) whose six faces show six parts of a printed texture (a 3 x 2 atlas), or one grey colour."""
    hx, hy, hz = np.asarray(size) / 2.0
    # Each face: 4 corners (counter-clockwise seen from outside) and its normal axis.
    faces = [
        [(hx, -hy, -hz), (hx, hy, -hz), (hx, hy, hz), (hx, -hy, hz)],
        [(-hx, hy, -hz), (-hx, -hy, -hz), (-hx, -hy, hz), (-hx, hy, hz)],
        [(hx, hy, -hz), (-hx, hy, -hz), (-hx, hy, hz), (hx, hy, hz)],
        [(-hx, -hy, -hz), (hx, -hy, -hz), (hx, -hy, hz), (-hx, -hy, hz)],
        [(-hx, -hy, hz), (hx, -hy, hz), (hx, hy, hz), (-hx, hy, hz)],
        [(-hx, hy, -hz), (hx, hy, -hz), (hx, -hy, -hz), (-hx, -hy, -hz)],
    ]
    v = np.array([p for f in faces for p in f], dtype=np.float64)
    tri = np.array([[4 * i, 4 * i + 1, 4 * i + 2] for i in range(6)] + [[4 * i, 4 * i + 2, 4 * i + 3] for i in range(6)])
    if not textured:
        return mesh_from_arrays(v, tri, vertex_colors=np.full((len(v), 3), 0.6), name="grey_box")
    # Atlas of 3 x 2 cells; each face maps onto one cell (OpenGL v axis up).
    uv = np.array([[(i % 3 + a) / 3.0, 1.0 - (i // 3 + b) / 2.0] for i in range(6)
                   for a, b in ((0.02, 0.98), (0.98, 0.98), (0.98, 0.02), (0.02, 0.02))])
    return mesh_from_arrays(v, tri, uv=uv, texture=_printed_texture(), name="printed_box")


def _crop_query(img, K, mask, cfg, *, use_mask: bool):
    bbox = bbox_from_mask(mask)
    crop = make_crop(bbox, K, size=cfg.crop_size, enlarge=cfg.crop_enlarge)
    q = _query_crop(img, K, mask if use_mask else None, crop)
    return q, _object_region(q, crop, bbox)


@pytest.fixture(scope="module")
def printed_box():
    return _printed_box()


@pytest.fixture(scope="module")
def estimator(renderer, printed_box, tmp_path_factory):
    cfg = EstimatorConfig(n_templates=N_TEMPLATES, keypoint_hypotheses=2)
    with PoseEstimator(printed_box, renderer=renderer, config=cfg,
                       cache_dir=tmp_path_factory.mktemp("kp-cache")) as est:
        yield est


@pytest.fixture(scope="module")
def tk(estimator, renderer, printed_box):
    return template_keypoints(estimator.template_bank(), printed_box, renderer)


@pytest.mark.parametrize("seed, use_mask", [(11, False), (12, True)])
def test_keypoint_hypothesis_recovers_a_known_pose(estimator, renderer, printed_box, tk, seed, use_mask):
    """A random pose over a photograph background: the hypothesis with most inliers is the truth within
    5 degrees and 5 % of the diameter, from the box alone or with the mask."""
    assert tk.n > 20 * N_TEMPLATES and tk.points.shape == (tk.n, 3) and tk.descriptors.shape == (tk.n, 128)
    assert np.all(np.abs(tk.points) <= np.array([60.0, 40.0, 25.0]) + 0.5)  # points from G lie on the box
    img, K, T, mask = synthetic_query(renderer, printed_box, np.random.default_rng(seed))
    q, region = _crop_query(img, K, mask, estimator.config, use_mask=use_mask)
    hyps = keypoint_hypotheses(q, region, tk, estimator.config.keypoint_params(), rng=0)
    assert 1 <= len(hyps) <= 2 and hyps[0].inliers >= estimator.config.keypoint_min_inliers
    best = hyps[0].cam_from_obj
    assert rotation_angle_deg(best[:3, :3], T[:3, :3]) < ROT_TOL_DEG
    assert np.linalg.norm(best[:3, 3] - T[:3, 3]) < T_TOL_DIAMETERS * printed_box.diameter


def test_untextured_object_gives_no_hypothesis(renderer):
    grey = _printed_box(textured=False)
    cfg = EstimatorConfig(n_templates=N_TEMPLATES, keypoint_hypotheses=4)
    with PoseEstimator(grey, renderer=renderer, config=cfg, use_cache=False) as est:
        tk = template_keypoints(est.template_bank(), grey, renderer)
        img, K, T, mask = synthetic_query(renderer, grey, np.random.default_rng(3))
        q, region = _crop_query(img, K, mask, cfg, use_mask=True)
        assert keypoint_hypotheses(q, region, tk, cfg.keypoint_params(), rng=0) == []


def test_estimator_with_keypoints_times_them_and_marks_them_in_the_trace(estimator, renderer, printed_box):
    img, K, T, mask = synthetic_query(renderer, printed_box, np.random.default_rng(13))
    trace: dict = {}
    res = estimator.estimate(img, K, bbox=bbox_from_mask(mask), trace=trace)
    assert res.success and "keypoints" in res.timings and res.timings["keypoints"] > 0
    n_template = trace["keypoint_from"]
    assert n_template == len(trace["seeds_R"]) and len(trace["coarse"]) > n_template  # a keypoint pose joined
    assert rotation_angle_deg(res.R, T[:3, :3]) < ROT_TOL_DEG


def test_template_keypoints_are_cached_by_value(estimator, renderer, printed_box, tk, tmp_path):
    bank = estimator.template_bank()
    estimator.estimate(*synthetic_query(renderer, printed_box, np.random.default_rng(14))[:2],
                       bbox=[300, 200, 60, 60])  # the estimator extracts its SIFT keypoints into its cache
    sift = cached_template_keypoints(bank, printed_box, renderer, cache_dir=estimator._cache_dir)
    assert sift.descriptors.dtype == np.float32  # stored as uint8, exactly
    np.testing.assert_array_equal(sift.descriptors, tk.descriptors)
    np.testing.assert_array_equal(sift.template, tk.template)
    first = cached_template_keypoints(bank, printed_box, renderer, descriptor="orb", cache_dir=tmp_path)
    assert len(list(tmp_path.glob("printed_box-kp-*.npz"))) == 1 and first.descriptors.dtype == np.uint8
    again = cached_template_keypoints(bank, printed_box, renderer, descriptor="orb", cache_dir=tmp_path)
    np.testing.assert_array_equal(again.descriptors, first.descriptors)
    np.testing.assert_array_equal(again.points, first.points)
    cached_template_keypoints(bank, printed_box, renderer, descriptor="teblid", cache_dir=tmp_path)
    assert len(list(tmp_path.glob("printed_box-kp-*.npz"))) == 2  # another descriptor, another key


@pytest.mark.parametrize("field, value", [("keypoint_hypotheses", -1), ("keypoint_descriptor", "surf"),
                                          ("keypoint_ratio", 0.0), ("keypoint_ratio", 1.5),
                                          ("keypoint_min_inliers", 3), ("keypoint_reproj_px", 0.0)])
def test_config_checks_the_keypoint_fields(field, value):
    with pytest.raises(InputError, match=f"^{field}:"):
        EstimatorConfig(**{field: value})
