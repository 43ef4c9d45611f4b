"""Refinement's flow under a light other than the reference's (thirteenth session, branch conv13):
``EstimatorConfig.refine_flow_sigma``, the window of the local contrast normalisation of the flow's two images."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import synthetic_query
from refpose_cv import EstimatorConfig
from refpose_cv.crop import ImageQuery
from refpose_cv.errors import InputError
from refpose_cv.flow import FlowEstimator
from refpose_cv.geometry import project_points
from refpose_cv.refine import _carried_geometry, _view_at


def _flow_offset_at_truth(renderer, mesh, seed, sigma):
    """|mean| (crop px) of the flow correspondences' offsets from their projection at the true pose: 0 for an
    unbiased flow."""
    img, K, T, mask = synthetic_query(renderer, mesh, np.random.default_rng(seed))
    # the reference under the template light (refine_light's default, "query", would take the shading bias away)
    params = EstimatorConfig(refine_flow_sigma=sigma, refine_light="template").refine_params(with_mask=True)
    view = _view_at(ImageQuery(img, K, mask), T, mesh, renderer, params)
    g, valid, _ = _carried_geometry(view, FlowEstimator(), params)
    vs, us = np.nonzero(valid)
    assert len(us) > 500
    offsets = np.stack([us, vs], 1) - project_points(g[vs, us].astype(np.float64), T, view.crop.K)
    return float(np.linalg.norm(offsets.mean(0)))


def test_smaller_window_follows_less_shading(renderer, box_mesh):
    """The suite's box under the synthetic query's light (the reference is shaded under the template light), at its
    true pose: the flow correspondences are off by a mean of ~0.8 crop px at the window of 6 px, and a window of 3 px
    takes ~1/4 of that off (seeds 0-39: 0.79 -> 0.57 px, less on 34 of 40; the bias that drives refinement away
    from the truth). Seeds 0-11 here: 15 % off at least, less on most."""
    wide = np.array([_flow_offset_at_truth(renderer, box_mesh, seed, 6.0) for seed in range(12)])
    narrow = np.array([_flow_offset_at_truth(renderer, box_mesh, seed, 3.0) for seed in range(12)])
    assert wide.mean() > 0.4
    assert narrow.mean() < 0.85 * wide.mean() and (narrow < wide).sum() >= 8, (wide.round(2), narrow.round(2))


def test_flow_sigma_field():
    for bad in (0.0, -1.0, True, "3"):
        with pytest.raises(InputError, match="refine_flow_sigma"):
            EstimatorConfig(refine_flow_sigma=bad)
    c = EstimatorConfig(refine_flow_sigma=3.0)
    assert c.refine_params(with_mask=True).flow_sigma == 3.0 and c.refine_params(with_mask=False).flow_sigma == 3.0
    assert c.estimated_mask_refine_params().flow_sigma == 3.0
    assert c.hypothesis_refine_params(c.refine_params(with_mask=True)).flow_sigma == 3.0
    assert EstimatorConfig().refine_params(with_mask=True).flow_sigma == 6.0
