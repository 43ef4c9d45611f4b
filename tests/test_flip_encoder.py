"""The encoder's dense features in the flip check (``flip_encoder_weight``): a box printed black on light gray,
whose colour ratios cannot tell its flips apart, rendered under a side light with a white-balance shift over a
photograph, is turned back from an exact flip by the recheck, and the truth is kept."""

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import ImageQuery
from refpose_cv.errors import InputError
from refpose_cv.flips import flip_transforms
from refpose_cv.geometry import rotation_angle_deg

from test_flip_features import _printed
from test_flip_refine import _measured
from test_flips import _photo_like_query

_CFG = dict(n_templates=16, selector="classical", keypoint_hypotheses=0, final_verifier="none", flip_refine_top=0)
"""The recheck that compares the flips as they are (``flip_refine_top=0``, the default before the seventeenth
session): the encoder term is what turns a flip back there."""


def _rechecked(est, query, mesh, renderer, pose):
    """(pose after the default recheck (4, 4), its trace's ``flip_recheck``) started at ``pose`` (4, 4) mm."""
    params = est.config.refine_params(with_mask=True)
    extra = est._flip_extra(None, None, (query, mesh))
    trace = {}
    out = est._flip_recheck(query, mesh, _measured(est, query, mesh, renderer, pose, params), params,
                            np.random.default_rng(1), trace, extra)
    return out.cam_from_obj, trace["flip_recheck"]


def test_the_encoder_turns_a_flip_back_where_chroma_cannot(renderer, tmp_path):
    """Measured (seed 4, flips about the box's first two axes): chroma alone keeps both flips (the recheck's
    trace 0); with ``flip_encoder_weight=3`` the recheck turns both back (< 10 degrees after M iterations) and
    keeps the truth."""
    mesh, rng = _printed("box", 3), np.random.default_rng(4)
    off = PoseEstimator(mesh, renderer=renderer, cache_dir=tmp_path,
                        config=EstimatorConfig(flip_encoder_weight=0.0, **_CFG))
    on = PoseEstimator(mesh, renderer=renderer, cache_dir=tmp_path,
                       config=EstimatorConfig(flip_encoder_weight=3.0, **_CFG))
    with off, on:
        assert off._flip_extra(None, None, (None, mesh)) is None  # off: no term, no encoder opened
        for axis in range(2):
            img, K, T, mask = _photo_like_query(renderer, mesh, rng)
            query = ImageQuery(img, K, mask)
            flipped = T @ flip_transforms(mesh)[axis]
            assert rotation_angle_deg(flipped[:3, :3], T[:3, :3]) > 170.0
            pose, won = _rechecked(off, query, mesh, renderer, flipped)
            assert won == 0 and rotation_angle_deg(pose[:3, :3], T[:3, :3]) > 170.0
            pose, won = _rechecked(on, query, mesh, renderer, flipped)
            assert won != 0 and rotation_angle_deg(pose[:3, :3], T[:3, :3]) < 10.0
            pose, won = _rechecked(on, query, mesh, renderer, T)
            assert won == 0
        assert on._final_encoder is not None and on._own_encoder is on._final_encoder  # its own session


def test_flip_encoder_weight_is_checked():
    assert EstimatorConfig().flip_encoder_weight == 3.0  # the default since the tenth session
    with pytest.raises(InputError, match="flip_encoder_weight"):
        EstimatorConfig(flip_encoder_weight=-1.0)


def test_the_recheck_renders_through_the_encoder_terms_reuse(renderer, tmp_path):
    """The recheck given the RenderReuse its encoder term renders with (as ``_refine_hypotheses`` gives it) draws
    the family once, not again for the encoder, and returns the same pose as drawing everything twice."""
    from refpose_cv.render import RenderReuse

    from test_speed4 import _CountingRenderer

    mesh, rng = _printed("box", 3), np.random.default_rng(4)
    img, K, T, mask = _photo_like_query(renderer, mesh, rng)
    query = ImageQuery(img, K, mask)
    flipped = T @ flip_transforms(mesh)[0]
    with PoseEstimator(mesh, renderer=renderer, cache_dir=tmp_path,
                       config=EstimatorConfig(flip_encoder_weight=3.0, refine_iterations=1, **_CFG)) as est:
        params = est.config.refine_params(with_mask=True)
        start = _measured(est, query, mesh, renderer, flipped, params)
        out, drawn = [], []
        for shared in (False, True):
            counting = _CountingRenderer(renderer)
            reuse = RenderReuse(counting)
            extra = est._flip_extra(None, None, (query, mesh, reuse))
            est._renderer = counting  # what the recheck draws with when it is not given the reuse
            try:
                out.append(est._flip_recheck(query, mesh, start, params, np.random.default_rng(1), None, extra,
                                             renderer=reuse if shared else None).cam_from_obj)
            finally:
                est._renderer = renderer
            drawn.append(len(counting.poses))
    assert np.array_equal(out[0], out[1])
    assert drawn[1] < drawn[0]  # the encoder term's renders of the family were given back
