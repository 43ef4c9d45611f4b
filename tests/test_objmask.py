"""The object's mask estimated from a box alone (GrabCut seeded by the box)."""

import numpy as np
import pytest

from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import InputError
from refpose_cv.objmask import BoxMaskParams, box_object_mask

from helpers import synthetic_query


def _iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_mask_from_a_box_over_clutter(renderer, box_mesh):
    """A rendered textured object over a photograph: the mask from its tight box alone overlaps the
    true silhouette with IoU >= 0.85 on every query (the box itself would give about 0.6-0.8)."""
    rng = np.random.default_rng(21)
    ious, box_ious = [], []
    for _ in range(4):
        img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
        box = bbox_from_mask(mask)
        est = box_object_mask(img, box)
        assert est is not None and est.shape == mask.shape and est.dtype == bool
        ious.append(_iou(est, mask))
        x, y, w, h = box.astype(int)
        boxm = np.zeros_like(mask)
        boxm[y:y + h, x:x + w] = True
        box_ious.append(_iou(boxm, mask))
    assert min(ious) >= 0.85, ious
    assert np.mean(ious) > np.mean(box_ious) + 0.1, (ious, box_ious)


def test_mask_repeats_and_stays_in_the_crop(renderer, box_mesh):
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(3))
    box = bbox_from_mask(mask)
    a, b = box_object_mask(img, box), box_object_mask(img, box)
    assert np.array_equal(a, b)
    x, y, w, h = box
    ys, xs = np.nonzero(a)
    assert xs.min() >= x - 2 and xs.max() <= x + w + 2 and ys.min() >= y - 2 and ys.max() <= y + h + 2


def test_flat_image_gives_no_mask_or_bad_params_raise():
    flat = np.full((120, 160, 3), 128, np.uint8)
    assert box_object_mask(flat, [40, 30, 60, 50]) is None
    with pytest.raises(InputError):
        BoxMaskParams(size=4)
