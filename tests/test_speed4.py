"""Speed, fourth session: reuse and parallel paths give exactly what the plain serial paths give."""

from __future__ import annotations

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import bbox_from_mask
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


@pytest.fixture(scope="module")
def queries(renderer, printed_box):
    """Two rendered queries of the printed box over photograph backgrounds, with their masks."""
    return [synthetic_query(renderer, printed_box, np.random.default_rng(seed)) for seed in (21, 22)]


def _poses(renderer, mesh, cfg, cache, queries, *, box_only=False) -> list:
    with PoseEstimator(mesh, renderer=renderer, config=cfg, cache_dir=cache) as est:
        out = []
        for img, K, _, mask in queries:
            res = est.estimate(img, K, bbox=bbox_from_mask(mask)) if box_only else est.estimate(img, K, mask=mask)
            assert res.success, res.reason
            out.append(res.cam_from_obj)
        return out


def test_parallel_paths_give_the_serial_poses(renderer, printed_box, queries, tmp_path):
    """workers=2 gives the serial poses bit for bit: the coarse stage with the shared stream (the default's
    results), and the hypotheses' first iterations with their own streams; repeated runs are identical."""
    base = EstimatorConfig(n_templates=32, refine_iterations=3)
    serial = _poses(renderer, printed_box, base, tmp_path, queries)
    parallel = _poses(renderer, printed_box, base.with_(workers=2), tmp_path, queries)
    assert all(np.array_equal(a, b) for a, b in zip(serial, parallel))
    own = base.with_(hypothesis_rng="own")
    own_serial = _poses(renderer, printed_box, own, tmp_path, queries[:1], box_only=True)
    for _ in range(2):  # the threads' scheduling differs from run to run; the poses do not
        own_parallel = _poses(renderer, printed_box, own.with_(workers=2), tmp_path, queries[:1], box_only=True)
        assert all(np.array_equal(a, b) for a, b in zip(own_serial, own_parallel))


def test_parallel_coarse_stage_equals_the_serial_one(renderer, printed_box, queries, tmp_path):
    """coarse_poses in a pool of 2: every hypothesis' P0 and vote mask equal the serial ones, and the shared
    random stream is left where the serial run leaves it."""
    from refpose_cv.coarse import coarse_poses
    from refpose_cv.crop import make_crop
    from refpose_cv.estimator import _query_crop
    from refpose_cv.parallel import WorkerPool

    cfg = EstimatorConfig(n_templates=32)
    img, K, _, mask = queries[0]
    with PoseEstimator(printed_box, renderer=renderer, config=cfg, cache_dir=tmp_path) as est, WorkerPool(2) as pool:
        bank, params = est.template_bank(), cfg.coarse_params()
        q = _query_crop(img, K, mask, make_crop(bbox_from_mask(mask), K, size=cfg.crop_size, enlarge=cfg.crop_enlarge))
        groups = est._select(q, bank, params, None)
        runs = []
        for p in (None, pool):
            rng = np.random.default_rng(3)
            runs.append((coarse_poses(q, groups, bank, printed_box, renderer, est._flow_warp, params, rng=rng,
                                      pool=p), rng.integers(1 << 30)))
    (serial, next_serial), (parallel, next_parallel) = runs
    assert len(serial) == len(groups) >= 2 and next_serial == next_parallel
    for a, b in zip(serial, parallel):
        assert a.pnp.success == b.pnp.success and np.array_equal(a.mask, b.mask)
        assert a.pnp.success and np.array_equal(a.pnp.cam_from_obj, b.pnp.cam_from_obj)


def test_worker_settings_are_checked():
    from refpose_cv.errors import InputError
    from refpose_cv.parallel import WorkerPool

    for bad in (dict(workers=0), dict(hypothesis_rng="private")):
        with pytest.raises(InputError, match=next(iter(bad))):
            EstimatorConfig(**bad)
    with pytest.raises(InputError, match="workers"):
        WorkerPool(1)


def test_warp_geometry_equals_the_two_index_gather_on_random_flows():
    """The flat-index gather of warp_geometry gives what G[v, u] and mask[v, u] give, bit for bit (signed zeros,
    flows leaving the image, a non-contiguous float64 G)."""
    from refpose_cv.flow import _nearest_index, warp_geometry

    rng = np.random.default_rng(4)
    for h, w in ((64, 64), (40, 50)):
        geom = rng.normal(0.0, 50.0, (h, w, 3))
        geom[rng.random((h, w)) < 0.2] = -0.0
        geom = np.asfortranarray(geom)
        mask, ok = rng.random((h, w)) < 0.6, rng.random((h, w)) < 0.8
        flow = rng.normal(0.0, 15.0, (h, w, 2)).astype(np.float32)
        v, u, inside = _nearest_index(flow, (h, w))
        want_valid = ok & inside & mask[v, u]
        want = np.where(want_valid[..., None], geom[v, u], 0.0).astype(np.float32)
        g, valid = warp_geometry(geom, mask, flow, ok)
        assert g.dtype == np.float32 and g.shape == (h, w, 3) and not valid.all() and valid.any()
        assert np.array_equal(valid, want_valid) and np.array_equal(g, want)
        assert np.array_equal(np.signbit(g), np.signbit(want))


def test_a_first_step_computed_ahead_gives_the_refinement_without_it(renderer, printed_box, queries):
    """refine_classical from a FirstStep computed before (in another thread) equals the refinement that computes
    it itself, random stream included; a FirstStep of another pose is not used."""
    import cv2

    from refpose_cv.crop import ImageQuery
    from refpose_cv.flow import FlowEstimator
    from refpose_cv.geometry import make_pose
    from refpose_cv.parallel import WorkerPool
    from refpose_cv.refine import RefineState, first_step, refine_classical

    img, K, T, mask = queries[1]
    query = ImageQuery(img, K, mask)
    start = make_pose(T[:3, :3] @ cv2.Rodrigues(np.radians([6.0, -4.0, 3.0]))[0], T[:3, 3] + [4.0, -3.0, 15.0])
    params = EstimatorConfig().refine_params(with_mask=True)
    flow = FlowEstimator(preset="fast")
    runs = []
    with WorkerPool(2) as pool:
        for first in (None, pool.ahead(lambda: first_step(query, start, printed_box, renderer, pool.flow(flow),
                                                          params)).result()):
            rng = np.random.default_rng(8)
            runs.append((refine_classical(query, RefineState(start), printed_box, renderer, flow, params,
                                          iterations=2, rng=rng, first=first), rng.integers(1 << 30)))
        other = first_step(query, T, printed_box, renderer, flow, params)
    (plain, next_plain), (ahead, next_ahead) = runs
    assert plain.iterations == 2 and next_plain == next_ahead
    assert np.array_equal(plain.cam_from_obj, ahead.cam_from_obj) and plain.agreement == ahead.agreement
    ignored = refine_classical(query, RefineState(start), printed_box, renderer, flow, params, iterations=2,
                               rng=np.random.default_rng(8), first=other)
    assert np.array_equal(ignored.cam_from_obj, plain.cam_from_obj)
