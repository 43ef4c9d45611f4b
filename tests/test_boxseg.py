"""The learned mask from a box (``box_mask="learned"``): the shipped segmenter on an object it never saw."""

import numpy as np
import pytest

from refpose_cv.boxseg import (BoxSegmenter, SegmenterNotFoundError, SegmenterParams, box_crop, box_prior,
                               default_segmenter_path, estimate_box_mask, learned_box_mask)
from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import InputError
from refpose_cv.objmask import box_object_mask

from helpers import synthetic_query

needs_model = pytest.mark.skipif(not default_segmenter_path().is_file(), reason="models_onnx/box_segmenter.onnx missing")


def _iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def segmenter():
    with BoxSegmenter() as seg:
        yield seg


@needs_model
def test_learned_mask_of_an_unseen_object_over_clutter(renderer, box_mesh, segmenter):
    """The helpers' textured box (not a training object) over a photograph, its tight box jittered: the
    learned mask overlaps the visible silhouette with mean IoU >= 0.8 and beats the filled box by >= 0.15;
    seeding GrabCut with it keeps mean IoU >= 0.8 (real EGL renders, the real ONNX sessions)."""
    rng = np.random.default_rng(11)
    learned, seeded, filled = [], [], []
    for _ in range(5):
        img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
        x, y, w, h = bbox_from_mask(mask)
        box = np.array([x - 0.04 * w, y - 0.04 * h, 1.08 * w, 1.08 * h])
        est = learned_box_mask(img, box, segmenter)
        assert est is not None and est.shape == mask.shape and est.dtype == bool
        learned.append(_iou(est, mask))
        est2 = learned_box_mask(img, box, segmenter, params=SegmenterParams(grabcut=True))
        seeded.append(0.0 if est2 is None else _iou(est2, mask))
        boxm = np.zeros_like(mask)
        xi, yi, wi, hi = np.round(box).astype(int)
        boxm[max(yi, 0):yi + hi, max(xi, 0):xi + wi] = True
        filled.append(_iou(boxm, mask))
    assert np.mean(learned) >= 0.8, learned
    assert np.mean(learned) >= np.mean(filled) + 0.15, (learned, filled)
    assert np.mean(seeded) >= 0.8, seeded


@needs_model
def test_probability_shapes_and_bad_inputs(segmenter):
    """Probabilities in [0, 1] of the crop's shape; wrong crops, priors and parameters raise naming them."""
    rng = np.random.default_rng(0)
    crops = rng.integers(0, 255, (2, 128, 128, 3), dtype=np.uint8)
    priors = np.stack([box_prior((20, 20, 100, 100), 128)] * 2)
    p = segmenter.probability(crops, priors)
    assert p.shape == (2, 128, 128) and p.dtype == np.float32 and 0.0 <= p.min() <= p.max() <= 1.0
    with pytest.raises(InputError, match="crops_bgr"):
        segmenter.probability(crops[:, :64, :64], priors)
    with pytest.raises(InputError, match="priors"):
        segmenter.probability(crops, priors[:1])
    with pytest.raises(InputError, match="segmenter"):
        learned_box_mask(crops[0], [10, 10, 50, 50], object())
    with pytest.raises(InputError, match="params.size"):
        learned_box_mask(crops[0], [10, 10, 50, 50], segmenter, params=SegmenterParams(size=64))
    with pytest.raises(InputError, match="bbox"):
        learned_box_mask(crops[0], [10, 10, -5, 50], segmenter)
    flat = np.full((120, 160, 3), 128, np.uint8)
    out = learned_box_mask(flat, [40, 30, 60, 50], segmenter)
    assert out is None or (out.shape == (120, 160) and out.dtype == bool)


@needs_model
def test_estimate_box_mask_is_each_named_method(renderer, box_mesh, segmenter):
    """estimate_box_mask gives each ``box_mask`` method's own mask, and names what a bad call lacks."""
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(3))
    box = np.asarray(bbox_from_mask(mask), np.float64)
    assert estimate_box_mask("none", img, box) is None
    assert np.array_equal(estimate_box_mask("grabcut", img, box), box_object_mask(img, box))
    for method, grabcut in (("learned", False), ("learned_grabcut", True)):
        expected = learned_box_mask(img, box, segmenter, params=SegmenterParams(grabcut=grabcut))
        assert np.array_equal(estimate_box_mask(method, img, box, segmenter), expected)
    with pytest.raises(InputError, match="segmenter"):
        estimate_box_mask("learned", img, box)
    with pytest.raises(InputError, match="method"):
        estimate_box_mask("snake", img, box, segmenter)


def test_params_crop_and_config_validation(tmp_path):
    """The parameters, the crop and the configuration's choice are checked; a missing model file is named."""
    for bad in (dict(size=100), dict(enlarge=0.5), dict(sure_bg=0.6), dict(sure_fg=0.3), dict(iterations=0)):
        with pytest.raises(InputError, match="SegmenterParams"):
            SegmenterParams(**bad)
    rgb, crop, rect = box_crop(np.zeros((120, 160, 3), np.uint8), [40, 30, 60, 50])
    assert rgb.shape == (128, 128, 3) and box_prior(rect, 128).sum() == (rect[2] - rect[0]) * (rect[3] - rect[1])
    for name in ("learned", "learned_grabcut"):
        assert EstimatorConfig(box_mask=name).box_mask == name
    with pytest.raises(InputError, match="box_mask"):
        EstimatorConfig(box_mask="learnt")
    with pytest.raises(SegmenterNotFoundError, match="box segmenter"):
        BoxSegmenter(tmp_path / "missing.onnx")


@needs_model
def test_estimator_uses_the_segmenter_only_without_a_mask(renderer, box_mesh, tmp_path):
    """box_mask="learned": a given mask is used as given (the segmenter is not even opened); a box alone gets the
    learned estimate (timed as "box_mask")."""
    from refpose_cv import PoseEstimator

    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(4))
    box = bbox_from_mask(mask).astype(float)
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path,
                       config=EstimatorConfig(box_mask="learned")) as est:
        timings = {}
        query, estimated = est._full_query(img, K, box, mask, timings)
        assert not estimated and query.mask is mask and "box_mask" not in timings and est._segmenter is None
        query, estimated = est._full_query(img, K, box, None, timings)
        assert estimated and est._segmenter is not None and "box_mask" in timings
        assert _iou(query.mask, mask) >= 0.7
    assert est._segmenter is None  # closed with the estimator


def test_smoke_training_exports_a_segmenter(tmp_path):
    """``refpose train segmenter --smoke`` (extra 'train'): crops rendered, a decoder trained and exported, and
    the exported file run by the runtime :class:`BoxSegmenter`."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from click.testing import CliRunner

    from cli.main import cli

    out = tmp_path / "run"
    res = CliRunner().invoke(cli, ["train", "segmenter", "--smoke", "--out", str(out), "--threads", "1"])
    assert res.exit_code == 0, res.output
    with np.load(out / "seg_data.npz") as z:
        assert z["crop"].shape == (8, 128, 128, 3) and z["feat8"].shape == (8, 32, 16, 16)
        assert z["target"].dtype == np.uint8 and z["target"].max() == 255
    with BoxSegmenter(out / "box_segmenter.onnx") as seg:
        p = seg.probability(np.zeros((1, 128, 128, 3), np.uint8), np.ones((1, 128, 128), np.uint8))
        assert p.shape == (1, 128, 128)
