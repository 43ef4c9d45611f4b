"""The colour-layout term of selection: a box with one red face against its outline-identical flip."""

import numpy as np
import pytest

from helpers import box_with_a_red_top
from refpose_cv.config import EstimatorConfig
from refpose_cv.errors import InputError
from refpose_cv.flips import flip_transforms
from refpose_cv.geometry import make_pose
from refpose_cv.render import Light
from refpose_cv.selection import selector_from_config
from refpose_cv.selection.colour_layout import ColourLayout, ColourLayoutParams, cell_chroma

_K = np.array([[700.0, 0.0, 127.5], [0.0, 700.0, 127.5], [0.0, 0.0, 1.0]])


def _view(tilt_deg, turn_deg):
    """A pose at 600 mm that sees the box's +z (red) face at ``tilt_deg`` and one side."""
    a, b = np.radians(tilt_deg), np.radians(turn_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Rz = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
    return make_pose(Rx @ Rz, np.array([0.0, 0.0, 600.0]))


@pytest.fixture(scope="module")
def red_top():
    return box_with_a_red_top()


def test_colour_term_ranks_the_truth_above_its_outline_identical_flip(renderer, red_top):
    """Templates under the template light; the query under a side light, with a white-balance shift and noise.
    Each half turn about the box's axes keeps its outline (IoU > 0.9); those about x and y move the red face out
    of sight, and the term must rank the truth's template above them. Measured: the truth 1.00, the flips that
    hide the red face -0.31 to -0.60."""
    layout = ColourLayout(ColourLayoutParams(weight=1.0))
    rng = np.random.default_rng(0)
    for tilt, turn in [(140.0, 30.0), (125.0, -50.0), (150.0, 100.0)]:
        T = _view(tilt, turn)
        poses = [T] + [T @ F for F in flip_transforms(red_top)]
        renders = [renderer.render(red_top, P, _K, (256, 256)) for P in poses]
        iou = [(r.mask & renders[0].mask).sum() / (r.mask | renders[0].mask).sum() for r in renders]
        assert min(iou) > 0.9
        feats = layout.template_features(np.stack([r.rgb for r in renders]), np.stack([r.mask for r in renders]))
        light = Light(direction_cam=(0.6, 0.3, 0.75), ambient=0.3, diffuse=0.8, specular=0.2)
        q = renderer.render(red_top, T, _K, (256, 256), light=light)
        img = np.clip(q.rgb * np.array([0.85, 1.0, 1.15]) + rng.normal(0, 3, q.rgb.shape), 0, 255).astype(np.uint8)
        n = len(poses)
        s = layout.pair_scores(img, q.mask, np.zeros(1), np.zeros(n, int), np.arange(n), feats)
        # The half turn about z keeps the red face in sight (the box's appearance symmetry): not a wrong view.
        wrong = [i for i in range(1, n) if _red_hidden(renders[i])]
        assert not _red_hidden(renders[0]) and wrong, "the test needs a flip that hides the red face"
        assert s[0] > 0.5 and s[0] > max(s[i] for i in wrong) + 0.3


def _red_hidden(render):
    b, g, r = (render.rgb[render.mask].astype(float).T)
    return float(np.mean(r > g + 60)) < 0.1  # measured: 0.05 where the red face is out of sight, 0.48 in it


def test_cells_cancel_a_white_balance_offset(renderer, red_top):
    r = renderer.render(red_top, _view(140.0, 30.0), _K, (256, 256))
    a, fa = cell_chroma(r.rgb, r.mask, 8, 2.0)
    shifted = np.clip(r.rgb * np.array([0.8, 1.0, 1.2]), 0, 255).astype(np.uint8)
    b, fb = cell_chroma(shifted, r.mask, 8, 2.0)
    assert a.shape == (64, 2) and fa.shape == (64,) and a.dtype == np.float32
    layout = ColourLayout(ColourLayoutParams())
    feats = {"col_cells": a[None], "col_fill": fa[None]}
    s = layout.pair_scores(shifted, r.mask, np.zeros(1), np.zeros(1, int), np.zeros(1, int), feats)
    assert s[0] > 0.95  # the gains shift every cell's log-chroma alike; the mean removal cancels them


def test_config_field_builds_the_term_and_keys_the_cache(box_mesh):
    off = selector_from_config(EstimatorConfig())
    on = selector_from_config(EstimatorConfig().with_(selector_colour_weight=0.5, selector_colour_grid=6))
    try:
        assert off.colour is None and "colour" not in off.cache_params()
        assert on.colour.params == ColourLayoutParams(weight=0.5, grid=6)
        assert on.cache_params()["colour"]["grid"] == 6 and on.cache_params() != off.cache_params()
        rgbs = np.zeros((2, 64, 64, 3), np.uint8)
        masks = np.zeros((2, 64, 64), bool)
        feats = on.template_features(rgbs, masks)
        assert feats["col_cells"].shape == (2, 36, 2) and feats["col_fill"].shape == (2, 36)
        with pytest.raises(InputError, match="col_cells"):
            on.colour.pair_scores(rgbs[0], None, np.zeros(1), np.zeros(1, int), np.zeros(1, int), {})
    finally:
        off.close()
        on.close()


@pytest.mark.parametrize("change", [dict(selector_colour_weight=-0.1), dict(selector_colour_weight=float("nan")),
                                    dict(selector_colour_grid=1), dict(selector_colour_grid=True),
                                    dict(selector_colour_weight=1.0, selector="encoder")])
def test_config_rejects_bad_colour_fields(change):
    with pytest.raises(InputError):
        EstimatorConfig().with_(**change)
