"""Speed, fourth session: reuse and parallel paths give exactly what the plain serial paths give."""

from __future__ import annotations

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.keypoints import TemplateKeypointCollector, template_keypoints
from refpose_cv.selection.classical import ClassicalSelector
from refpose_cv.templates import TemplateParams, build_template_bank

from helpers import synthetic_query
from test_keypoints import _printed_box


class _CountingRenderer:
    """The real renderer, keeping the poses it renders in batches (``render_many``: templates, flip views)."""

    def __init__(self, renderer):
        self._renderer = renderer
        self.poses = []

    def render_many(self, mesh, poses, *args, **kwargs):
        self.poses.extend(np.asarray(p).copy() for p in poses)
        return self._renderer.render_many(mesh, poses, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._renderer, name)

    def template_renders(self, bank) -> int:
        """How many of the batch renders were at one of ``bank``'s template poses."""
        return sum(any(np.array_equal(p, t) for t in bank.cam_from_obj) for p in self.poses)


@pytest.fixture(scope="module")
def printed_box():
    return _printed_box()


def _same_keypoints(a, b) -> None:
    assert a.n == b.n > 0
    for name in ("descriptors", "points", "template", "view_dirs"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_keypoints_from_the_bank_build_equal_those_of_a_second_render(renderer, printed_box):
    """The collector fed by the bank's own renders gives the keypoints that rendering the templates again gives."""
    collector = TemplateKeypointCollector("sift")
    bank = build_template_bank(printed_box, renderer, ClassicalSelector(), TemplateParams(n_templates=24, size=128),
                               use_cache=False, on_render=collector)
    _same_keypoints(collector.result(bank, printed_box), template_keypoints(bank, printed_box, renderer))
    partial = TemplateKeypointCollector("sift")
    partial(0, renderer.render_many(printed_box, [bank.cam_from_obj[0]], bank.K[:1], (128, 128))[0])
    assert partial.result(bank, printed_box) is None  # not every template seen: no keypoints


def test_estimator_takes_the_template_keypoints_from_the_bank_build(renderer, printed_box, tmp_path):
    """A first estimate with keypoint hypotheses renders each template once, and caches the keypoints a re-render
    gives; the estimate equals the one of an estimator that reads those keypoints from the cache."""
    counting = _CountingRenderer(renderer)
    cfg = EstimatorConfig(n_templates=24, keypoint_hypotheses=2, hypotheses=2, refine_iterations=2)
    img, K, _, mask = synthetic_query(renderer, printed_box, np.random.default_rng(5))
    with PoseEstimator(printed_box, renderer=counting, config=cfg, cache_dir=tmp_path) as est:
        first = est.estimate(img, K, mask=mask)
        bank = est.template_bank()
        assert counting.template_renders(bank) == bank.n  # the bank's build alone
        tk = est._keypoints[est._resolve_id(None)]
    _same_keypoints(tk, template_keypoints(bank, printed_box, renderer))
    with PoseEstimator(printed_box, renderer=renderer, config=cfg, cache_dir=tmp_path) as est:
        again = est.estimate(img, K, mask=mask)  # bank and keypoints from the cache
    assert first.success and np.array_equal(first.cam_from_obj, again.cam_from_obj)
