"""What the rendered reference is pasted on before flow: ``reference_background="query_filled"`` and the box-only
``reference_background_box`` (issue 9, eleventh session)."""

import cv2
import numpy as np
import pytest

from refpose_cv.config import EstimatorConfig
from refpose_cv.constants import BACKGROUND_RING_PX
from refpose_cv.errors import InputError
from refpose_cv.refine import _reference_on_background


FILL = 9  # the default reference_fill_px


def _scene(rng):
    """(query (64, 64, 3) uint8, reference (64, 64, 3) uint8, its mask, a query mask reaching past the render)."""
    q = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    r = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    ref_mask = np.zeros((64, 64), bool)
    ref_mask[20:40, 20:40] = True
    q_mask = np.zeros((64, 64), bool)
    q_mask[18:42, 18:46] = True  # the real object, larger than the render (a render too far)
    return q, r, ref_mask, q_mask


def test_query_filled_has_no_query_pixel_in_the_object_region():
    """Inside the render: the render; in the dilated union of the query's mask and the render but outside the
    render: the ring's mean colour only (no query pixel); elsewhere the query's own pixels."""
    q, r, ref_mask, q_mask = _scene(np.random.default_rng(3))
    got = _reference_on_background(r, ref_mask, q, "query_filled", q_mask)
    region = cv2.dilate((ref_mask | q_mask).astype(np.uint8), np.ones((FILL,) * 2, np.uint8)).astype(bool)
    ring = cv2.dilate(ref_mask.astype(np.uint8), np.ones((BACKGROUND_RING_PX,) * 2, np.uint8)).astype(bool) & ~ref_mask
    fill = q[ring].mean(axis=0).astype(np.uint8)
    assert got.dtype == np.uint8 and np.array_equal(got[ref_mask], r[ref_mask])
    band = region & ~ref_mask
    assert band[:, 42:].any() and (got[band] == fill).all()  # the query's object right of the render is covered
    assert np.array_equal(got[~region], q[~region])
    # without a query mask the render's silhouette alone, dilated, is filled
    alone = _reference_on_background(r, ref_mask, q, "query_filled")
    near = cv2.dilate(ref_mask.astype(np.uint8), np.ones((FILL,) * 2, np.uint8)).astype(bool)
    assert (alone[near & ~ref_mask] == fill).all() and np.array_equal(alone[~near], q[~near])
    wide = _reference_on_background(r, ref_mask, q, "query_filled", q_mask, fill_px=31)
    assert (wide[band] == fill).all() and not np.array_equal(wide[~region], q[~region])  # the wider band is filled
    # "query" keeps the query's object pixels there (what query_filled removes)
    assert np.array_equal(_reference_on_background(r, ref_mask, q, "query", q_mask)[band], q[band])


def test_reference_background_box_acts_on_box_only_queries():
    """The box-only field sets the background of the box-only and estimated-mask refinements, never a given
    mask's; "auto" keeps the former resolution (mean with any mask, the query with none)."""
    c = EstimatorConfig()
    assert c.reference_background_box == "auto"
    assert (c.refine_params(with_mask=True).background, c.refine_params(with_mask=False).background,
            c.estimated_mask_refine_params().background) == ("mean", "query", "mean")
    for value in ("query_filled", "black", "mean", "query"):
        b = c.with_(reference_background_box=value)
        assert b.refine_params(with_mask=True).background == "mean"
        assert b.refine_params(with_mask=False).background == value
        assert b.estimated_mask_refine_params().background == value
    f = c.with_(reference_background="query_filled")
    assert f.refine_params(with_mask=True).background == f.estimated_mask_refine_params().background == "query_filled"
    assert c.refine_params(with_mask=False).fill_px == FILL
    assert c.with_(reference_fill_px=31).estimated_mask_refine_params().fill_px == 31
    with pytest.raises(InputError, match="reference_fill_px"):
        EstimatorConfig(reference_fill_px=0)
    with pytest.raises(InputError, match="reference_background_box"):
        EstimatorConfig(reference_background_box="white")
