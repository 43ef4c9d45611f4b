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


def _in_box_clutter(img, mask, box, rng):
    """Paint blobs of one random colour on the box's pixels off the object: clutter the ring around the box
    does not show, which GrabCut seeded by the box alone takes for the object."""
    import cv2

    x, y, w, h = np.asarray(box).astype(int)
    clutter = np.zeros(mask.shape, np.uint8)
    for _ in range(6):
        cv2.circle(clutter, (int(rng.integers(x, x + w)), int(rng.integers(y, y + h))), int(0.18 * min(w, h)), 1, -1)
    inbox = np.zeros_like(mask)
    inbox[y:y + h, x:x + w] = True
    clutter = clutter.astype(bool) & inbox & ~mask
    img[clutter] = np.clip(rng.integers(0, 255, 3) + rng.integers(-25, 25, img.shape)[clutter], 0, 255)
    return img


def _perturbed(T, rng, deg=5.0, mm=5.0):
    """The pose ``T`` turned ``deg`` about a random axis and moved ``mm`` in a random direction."""
    import cv2

    axis = rng.normal(size=3)
    R, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(deg))
    P = T.copy()
    P[:3, :3] = R @ T[:3, :3]
    d = rng.normal(size=3)
    P[:3, 3] += d / np.linalg.norm(d) * mm
    return P


def test_mask_iterated_from_a_hypothesis_beats_the_box_alone_in_clutter(renderer, box_mesh):
    """Clutter inside the box: GrabCut re-seeded by the silhouette of a hypothesis 5 deg / 5 mm off the truth
    (iterate_box_mask) overlaps the true mask better than GrabCut from the box alone, by >= 0.03 IoU on average
    over 6 queries (measured 0.055: 0.887 -> 0.942), and never worse by more than 0.01."""
    from refpose_cv.box_evidence import iterated_mask

    rng = np.random.default_rng(11)
    first, second = [], []
    for _ in range(6):
        img, K, T, mask = synthetic_query(renderer, box_mesh, rng)
        box = bbox_from_mask(mask)
        img = _in_box_clutter(img, mask, box, rng)
        gc = box_object_mask(img, box)
        it = iterated_mask(img, K, box, box_mesh, renderer, _perturbed(T, rng), gc, "grabcut")
        assert it is not None and it.shape == mask.shape and it.dtype == bool
        first.append(_iou(gc, mask))
        second.append(_iou(it, mask))
    gain = np.array(second) - np.array(first)
    assert gain.mean() >= 0.03, (first, second)
    assert gain.min() >= -0.01, (first, second)


def test_iterated_mask_rejects_a_bad_silhouette_and_misses():
    from refpose_cv.objmask import iterate_box_mask

    img = np.random.default_rng(0).integers(0, 255, (120, 160, 3)).astype(np.uint8)
    with pytest.raises(InputError, match="silhouette"):
        iterate_box_mask(img, [40, 30, 60, 50], np.zeros((10, 10), bool))
    assert iterate_box_mask(img, [40, 30, 60, 50], np.zeros((120, 160), bool)) is None  # no pixel in the box
