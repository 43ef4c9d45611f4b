"""The estimated box mask's boundary snapped to the image's edges (``box_mask_snap``, refpose_cv.boxsnap)."""

import cv2
import numpy as np
import pytest

from refpose_cv.boxseg import BoxSegmenter, SegmenterParams, default_segmenter_path, estimate_box_mask, learned_box_mask
from refpose_cv.boxsnap import SnapParams, snap_mask_to_edges
from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import InputError

from helpers import synthetic_query

needs_model = pytest.mark.skipif(not default_segmenter_path().is_file(), reason="models_onnx/box_segmenter.onnx missing")


def _iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


def _disc_scene(radius_px: float, hole: float = 0.0, rng=None):
    """(image (240, 320, 3) uint8 BGR, truth (240, 320) bool): a bright disc (with a dark hole of radius
    ``hole``) on a darker noisy background, edges blurred over about a pixel."""
    rng = np.random.default_rng(0) if rng is None else rng
    yy, xx = np.mgrid[:240, :320]
    r = np.hypot(xx - 160.3, yy - 118.7)
    truth = (r <= radius_px) & (r > hole)
    img = np.where(truth[..., None], np.array([40, 180, 220]), np.array([90, 60, 50])).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.8) + rng.normal(0, 3, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), truth


def test_a_shrunken_disc_mask_moves_out_to_the_disc_and_holes_stay_holes():
    """A mask 2 px inside a disc's edge (and 2 px outside its hole's) moves onto the edges: IoU with the truth
    from < 0.93 to >= 0.97, the hole kept; every boundary point moved outward by about 2 px."""
    img, truth = _disc_scene(60.0, hole=15.0)
    yy, xx = np.mgrid[:240, :320]
    r = np.hypot(xx - 160.3, yy - 118.7)
    shrunk = (r <= 58.0) & (r > 17.0)
    box = np.array([100.0, 58.0, 121.0, 121.0])
    res = snap_mask_to_edges(img, shrunk, box)
    assert _iou(shrunk, truth) < 0.93
    assert _iou(res.mask, truth) >= 0.97, _iou(res.mask, truth)
    assert not res.mask[118, 160] and res.mask[118, 160 + 40]  # the hole stays a hole
    assert res.points.shape == (len(res.offsets), 2) and res.confidence.shape == res.offsets.shape
    assert 1.2 <= np.median(res.offsets) <= 2.8 and np.mean(res.confidence > 0) >= 0.8


def test_no_edge_no_move_and_the_box_bounds_it():
    """On a flat image no point is confident and the mask is kept (up to rasterisation); a mask reaching the box
    edge never leaves the box."""
    flat = np.full((120, 160, 3), 100, np.uint8)
    mask = np.zeros((120, 160), bool)
    mask[40:80, 50:110] = True
    res = snap_mask_to_edges(flat, mask, [45, 35, 70, 50])
    assert np.all(res.offsets == 0) and np.all(res.confidence == 0)
    assert _iou(res.mask, mask) >= 0.99
    img, truth = _disc_scene(60.0)
    box = np.array([110.0, 70.0, 100.0, 100.0])  # cuts the disc
    cut = truth & False
    cut[70:170, 110:210] = truth[70:170, 110:210]
    res = snap_mask_to_edges(img, cut, box)
    assert not res.mask[:, :109].any() and not res.mask[:, 211:].any() and not res.mask[:69].any()
    assert snap_mask_to_edges(img, np.zeros_like(truth), box) is None


def test_bad_inputs_are_named():
    img, truth = _disc_scene(40.0)
    with pytest.raises(InputError, match="image_bgr"):
        snap_mask_to_edges(img[..., 0], truth, [100, 60, 120, 120])
    with pytest.raises(InputError, match="mask"):
        snap_mask_to_edges(img, truth.astype(np.uint8), [100, 60, 120, 120])
    with pytest.raises(InputError, match="bbox"):
        snap_mask_to_edges(img, truth, [100, 60, -1, 120])
    for bad in (dict(radius=0), dict(step=0), dict(min_confidence=1.0), dict(enlarge=0.5)):
        with pytest.raises(InputError, match="SnapParams"):
            SnapParams(**bad)
    with pytest.raises(InputError, match="box_mask_snap_radius"):
        EstimatorConfig(box_mask_snap_radius=-1.0)
    with pytest.raises(InputError, match="box_mask_snap"):
        EstimatorConfig(box_mask_snap=1)


@needs_model
def test_snapped_learned_mask_of_a_render_over_clutter(renderer, box_mesh):
    """The helpers' textured box over a photograph (real EGL renders, the real segmenter): the learned +
    GrabCut mask, eroded by 2 px (the narrow estimate), snapped, has mean IoU >= 0.93 and >= 0.04 above the
    eroded one (measured 0.887 -> 0.958); the snapped estimate itself stays >= 0.85 and not below the estimate by
    more than 0.005 (measured 0.976 -> 0.980)."""
    rng = np.random.default_rng(21)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    snap = EstimatorConfig(box_mask_snap=True).box_snap_params()
    eroded, eroded_snapped, est_iou, est_snapped = [], [], [], []
    with BoxSegmenter() as seg:
        for _ in range(4):
            img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
            box = bbox_from_mask(mask).astype(float)
            est = learned_box_mask(img, box, seg, params=SegmenterParams(grabcut=True))
            narrow = cv2.erode(est.astype(np.uint8), kernel) > 0
            eroded.append(_iou(narrow, mask))
            eroded_snapped.append(_iou(snap_mask_to_edges(img, narrow, box, params=snap).mask, mask))
            est_iou.append(_iou(est, mask))
            est_snapped.append(_iou(estimate_box_mask("learned_grabcut", img, box, seg, snap=snap), mask))
    assert np.mean(eroded_snapped) >= 0.93 and np.mean(eroded_snapped) >= np.mean(eroded) + 0.04, \
        (eroded, eroded_snapped)
    assert np.mean(est_snapped) >= 0.85 and np.mean(est_snapped) >= np.mean(est_iou) - 0.005, (est_iou, est_snapped)


@needs_model
def test_off_path_is_the_estimate_itself(renderer, box_mesh, tmp_path):
    """``box_mask_snap`` off (the default): the estimator's box mask is exactly estimate_box_mask's without
    snapping (and ``box_mask_snap_trust`` alone changes nothing); on: it is the snapped one, with its untrusted
    boundary only with ``box_mask_snap_trust``."""
    from refpose_cv import PoseEstimator

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(5))
    box = bbox_from_mask(mask).astype(float)
    assert EstimatorConfig().box_snap_params() is None
    with BoxSegmenter() as seg:
        plain = estimate_box_mask("learned_grabcut", img, box, seg)
        snapped = estimate_box_mask("learned_grabcut", img, box, seg,
                                    snap=EstimatorConfig(box_mask_snap=True).box_snap_params())
    for on, trust, expected in ((False, False, plain), (False, True, plain), (True, False, snapped),
                                (True, True, snapped)):
        with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path,
                           config=EstimatorConfig(box_mask_snap=on, box_mask_snap_trust=trust)) as est:
            query, estimated = est._full_query(img, K, box, None, {})
            assert estimated and np.array_equal(query.mask, expected)
            assert (query.untrusted is None) == (not (on and trust))
            if on and trust:
                assert query.untrusted.shape == mask.shape and query.untrusted.dtype == bool


def test_untrusted_boundary_is_where_no_edge_supports_the_mask():
    """A mask of a disc plus a flat extension over the background: the extension's outer boundary (no image
    edge) is untrusted, the disc's own boundary is not; refinement's silhouette edges leave the untrusted out."""
    from refpose_cv.boxsnap import untrusted_boundary
    from refpose_cv.crop import ImageQuery
    from refpose_cv.refine import _View, _view_edges

    img, truth = _disc_scene(50.0)
    mask = truth.copy()
    mask[98:138, 160:225] = True  # past the disc's right edge (x ~ 210) over flat background
    res = snap_mask_to_edges(img, mask, [100, 60, 130, 120])
    untrusted = untrusted_boundary(res)
    m8 = res.mask.astype(np.uint8)
    edge = res.mask & ~(cv2.erode(m8, np.ones((3, 3), np.uint8)) > 0)
    xx = np.mgrid[:240, :320][1]
    ext, disc = edge & (xx > 214), edge & (xx < 150)
    assert ext.sum() > 30 and (ext & untrusted).sum() >= 0.9 * ext.sum()
    assert disc.sum() > 80 and (disc & untrusted).sum() <= 0.05 * disc.sum()
    assert ImageQuery(img, np.eye(3)).untrusted is None
    view = _View(crop=None, rgb=img, norm=cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), mask=res.mask, ref=None)
    full, _ = _view_edges(view)
    cut, _ = _view_edges(_View(crop=None, rgb=img, norm=view.norm, mask=res.mask, ref=None, untrusted=untrusted))
    assert np.array_equal(cut, full & ~untrusted) and (full & untrusted).sum() > 30
