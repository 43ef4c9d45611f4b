"""Reuse paths added for speed give exactly what the paths without reuse give (issue 9's speed target)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import ImageQuery
from refpose_cv.errors import InputError
from refpose_cv.flow import FlowEstimator
from refpose_cv.geometry import make_pose
from refpose_cv.refine import RefineState, refine_classical

from helpers import synthetic_query


class _CountingRenderer:
    """The real renderer, counting its calls (to see which renders a reuse path saves)."""

    def __init__(self, renderer):
        self._renderer = renderer
        self.calls = 0

    def render(self, *args, **kwargs):
        self.calls += 1
        return self._renderer.render(*args, **kwargs)


@pytest.fixture(scope="module")
def off_query(renderer, box_mesh):
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(33))
    off = make_pose(T[:3, :3] @ cv2.Rodrigues(np.radians([5.0, -3.0, 4.0]))[0], T[:3, 3] + [3.0, -4.0, 12.0])
    return ImageQuery(img, K, mask), off


def test_continued_refinement_reuses_the_measuring_render_and_equals_a_fresh_one(renderer, box_mesh, off_query):
    """2 iterations, then 3 more from the returned state: the second call starts from the first call's
    measuring render (one render fewer) and ends exactly where the same call without that render ends."""
    query, off = off_query
    params = EstimatorConfig().refine_params(with_mask=True)
    flow = FlowEstimator(preset="medium")
    first = refine_classical(query, RefineState(off), box_mesh, renderer, flow, params, iterations=2,
                             rng=np.random.default_rng(0))
    assert first.view is not None and not first.converged

    counting = _CountingRenderer(renderer)
    reused = refine_classical(query, first, box_mesh, counting, flow, params, iterations=3,
                              rng=np.random.default_rng(1))
    fresh_renderer = _CountingRenderer(renderer)
    fresh = refine_classical(query, dataclasses.replace(first, view=None), box_mesh, fresh_renderer, flow, params,
                             iterations=3, rng=np.random.default_rng(1))
    assert counting.calls == fresh_renderer.calls - 1
    assert np.array_equal(reused.cam_from_obj, fresh.cam_from_obj)
    assert reused.agreement == fresh.agreement and reused.iterations == fresh.iterations


def test_a_measuring_render_is_not_reused_for_another_query_pose_or_crop(renderer, box_mesh, off_query):
    """The memo is used only for the very query object, mesh, pose and crop parameters it was made with."""
    query, off = off_query
    params = EstimatorConfig().refine_params(with_mask=True)
    flow = FlowEstimator(preset="fast")
    state = refine_classical(query, RefineState(off), box_mesh, renderer, flow, params, iterations=1,
                             rng=np.random.default_rng(0))
    memo = state.view
    assert memo.matches(query, box_mesh, state.cam_from_obj, params)
    assert not memo.matches(ImageQuery(query.image, query.K, query.mask), box_mesh, state.cam_from_obj, params)
    moved = state.cam_from_obj.copy()
    moved[0, 3] += 1e-6
    assert not memo.matches(query, box_mesh, moved, params)
    assert not memo.matches(query, box_mesh, state.cam_from_obj, dataclasses.replace(params, size=128))
    # A caller that changes the returned pose in place does not make the memo claim the new pose.
    state.cam_from_obj[0, 3] += 1.0
    assert not memo.matches(query, box_mesh, state.cam_from_obj, params)


def test_hypothesis_refine_size_scales_the_crop_and_the_inlier_threshold():
    base = EstimatorConfig().refine_params(with_mask=True)
    assert EstimatorConfig().hypothesis_refine_params(base) is base  # 0: the refinement's own crop
    half = EstimatorConfig(hypothesis_refine_size=128).hypothesis_refine_params(base)
    assert half.size == 128 and half.reproj_px == pytest.approx(base.reproj_px / 2)
    assert dataclasses.replace(half, size=base.size, reproj_px=base.reproj_px) == base
    for bad in (8, 512, -1):
        with pytest.raises(InputError, match="hypothesis_refine_size"):
            EstimatorConfig(hypothesis_refine_size=bad)


def test_refine_ransac_iterations_reach_the_refinement_params():
    assert EstimatorConfig().refine_params(with_mask=True).pnp_ransac_iterations == 150  # RansacParams' default
    assert EstimatorConfig(refine_ransac_iterations=40).refine_params(with_mask=False).pnp_ransac_iterations == 40
    with pytest.raises(InputError, match="refine_ransac_iterations"):
        EstimatorConfig(refine_ransac_iterations=0)


def test_encoder_batches_do_not_change_the_features():
    """Encoding in small batches (the default, for speed and memory) gives the features of one big batch."""
    from refpose_cv.encoder import AppearanceEncoder

    crops = np.random.default_rng(5).integers(0, 256, (9, 96, 96, 3), dtype=np.uint8)
    with AppearanceEncoder(batch=64) as one, AppearanceEncoder() as small:
        assert small.batch < len(crops)
        big, parts = one.encode_maps(crops), small.encode_maps(crops)
    for name in big:
        assert np.array_equal(big[name], parts[name])


def test_bank_rendered_in_batches_has_the_features_of_one_batch(renderer, box_mesh):
    """Templates are rendered a few at a time when a bank is built; the features equal those of all at once."""
    from refpose_cv.selection.classical import ClassicalSelector
    from refpose_cv.templates import TEMPLATE_LIGHT, _BUILD_BATCH, TemplateParams, build_template_bank

    params = TemplateParams(n_templates=_BUILD_BATCH + 5, size=96)
    selector = ClassicalSelector()
    bank = build_template_bank(box_mesh, renderer, selector, params, use_cache=False)
    renders = renderer.render_many(box_mesh, list(bank.cam_from_obj), bank.K, (96, 96), light=TEMPLATE_LIGHT)
    whole = selector.template_features(np.stack([r.rgb for r in renders]), np.stack([r.mask for r in renders]))
    assert set(whole) == set(bank.features)
    for name, value in whole.items():
        assert np.array_equal(value, bank.features[name]), name
