"""Speed, tenth session: work done once per estimate gives exactly what doing it every time gives."""

from __future__ import annotations

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import bbox_from_mask

from helpers import synthetic_query
from test_keypoints import _printed_box


@pytest.fixture(scope="module")
def printed_box():
    return _printed_box()


@pytest.fixture(scope="module")
def query(renderer, printed_box):
    """A rendered query of the printed box over a photograph background, with its mask."""
    return synthetic_query(renderer, printed_box, np.random.default_rng(21))


def test_shared_warps_give_each_group_its_own_warps(renderer, printed_box, query, tmp_path):
    """coarse_poses warps a candidate shared by several groups once; every P0, vote mask and the random stream
    equal those of each group warped on its own (coarse_pose without shared warps), here with a shared candidate."""
    from refpose_cv.coarse import coarse_pose, coarse_poses
    from refpose_cv.crop import make_crop
    from refpose_cv.estimator import _query_crop

    cfg = EstimatorConfig(n_templates=32)
    img, K, _, mask = query
    with PoseEstimator(printed_box, renderer=renderer, config=cfg, cache_dir=tmp_path) as est:
        bank, params = est.template_bank(), cfg.coarse_params()
        q = _query_crop(img, K, mask, make_crop(bbox_from_mask(mask), K, size=cfg.crop_size, enlarge=cfg.crop_enlarge))
        groups = est._select(q, bank, params, None)
        groups = groups[:2] + [[groups[0][0]] + groups[1][1:]]  # a third group sharing both others' candidates
        rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
        shared = coarse_poses(q, groups, bank, printed_box, renderer, est._flow_warp, params, rng=rng_a)
        alone = [coarse_pose(q, g, bank, printed_box, renderer, est._flow_warp, params, rng=rng_b) for g in groups]
    assert rng_a.integers(1 << 30) == rng_b.integers(1 << 30)
    for a, b in zip(shared, alone):
        assert a.pnp.success == b.pnp.success and np.array_equal(a.mask, b.mask)
        assert a.pnp.success and np.array_equal(a.pnp.cam_from_obj, b.pnp.cam_from_obj)


def _all_pairs_medoid(c, v):
    """The medoid vote before this session, written out: every ordered pair's distance computed."""
    mask = v.sum(axis=0) >= 1
    out = np.zeros(c.shape[1:], np.float32)
    cp, vp = c[:, mask], v[:, mask]
    d = np.sqrt(((cp[:, None] - cp[None, :]) ** 2).sum(-1))
    cost = np.where(vp, (d * vp[None, :]).sum(axis=1), np.inf)
    out[mask] = cp[np.argmin(cost, axis=0), np.arange(cp.shape[1])]
    return out, mask


def test_medoid_vote_equals_the_all_pairs_formula():
    """medoid_vote with each pair's distance once gives the all-pairs medoid bit for bit (1 to 5 candidates,
    tied candidates, signed zeros, pixels nobody votes for)."""
    from refpose_cv.voting import medoid_vote

    rng = np.random.default_rng(5)
    for k in range(1, 6):
        c = (rng.normal(size=(k, 40, 48, 3)) * 50).astype(np.float32)
        c[:, ::5] = c[:1, ::5]  # ties
        c[:, 1, :, 0] = -0.0
        v = rng.random((k, 40, 48)) < 0.6
        got, want = medoid_vote(c, v), _all_pairs_medoid(c, v)
        assert np.array_equal(got[1], want[1]) and np.array_equal(got[0], want[0]) and (~got[1]).any()
        assert np.array_equal(np.signbit(got[0]), np.signbit(want[0]))


def test_reference_on_background_equals_the_where_formula():
    """The masked copy gives np.where(mask, reference, background) bit for bit: the query's mean ring colour,
    the query itself, black; empty, partial and full masks; a non-contiguous query."""
    import cv2

    from refpose_cv.constants import BACKGROUND_RING_PX
    from refpose_cv.refine import _reference_on_background

    rng = np.random.default_rng(6)
    q = np.asfortranarray(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
    r = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    part = np.zeros((64, 64), bool)
    part[10:40, 20:50] = True
    for mask in (part, np.zeros_like(part), np.ones_like(part)):
        ring = cv2.dilate(mask.astype(np.uint8), np.ones((BACKGROUND_RING_PX,) * 2, np.uint8)).astype(bool) & ~mask
        fill = (q[ring] if ring.any() else q.reshape(-1, 3)).mean(axis=0).astype(np.uint8)
        for background, bg in (("mean", np.broadcast_to(fill, q.shape)), ("query", q), ("black", None)):
            want = r if bg is None else np.where(mask[..., None], r, bg)
            got = _reference_on_background(r, mask, q, background)
            assert got.dtype == np.uint8 and np.array_equal(got, want), background


def test_local_normalize_in_place_equals_the_formula():
    """local_normalize computed in place gives the formula's uint8 image bit for bit (textured, flat and black
    regions, two scales, with a mask)."""
    import cv2

    from refpose_cv.photometric import local_normalize

    rng = np.random.default_rng(8)
    for blur in (1.0, 3.0):
        gray = cv2.GaussianBlur(rng.random((80, 96)).astype(np.float32), (0, 0), blur)
        gray[:20] = 0.5
        gray[-8:] = 0.0
        mask = rng.random(gray.shape) < 0.7
        for sigma in (6.0, 3.0):
            mu = cv2.GaussianBlur(gray, (0, 0), sigma)
            var = cv2.GaussianBlur(gray * gray, (0, 0), sigma) - mu * mu
            want = np.clip(128.0 + 32.0 * (gray - mu) / np.sqrt(np.maximum(var, 0.0) + 0.02**2), 0, 255).astype(np.uint8)
            assert np.array_equal(local_normalize(gray, sigma=sigma), want)
            want[~mask] = 128
            assert np.array_equal(local_normalize(gray, sigma=sigma, mask=mask), want)


# -- the speed levers of this session (EstimatorConfig hypothesis_fb_check, hypothesis_k_rest, flip_size; all off)


def test_speed_lever_fields_are_checked_and_reach_their_stages():
    """Invalid values raise naming the field; the defaults change nothing (the check on, every candidate warped,
    the flip crop of 128 px) and each value reaches its stage's parameters."""
    from refpose_cv.errors import InputError

    for bad in (dict(hypothesis_fb_check="no"), dict(hypothesis_k_rest=-1), dict(hypothesis_k_rest=1.5),
                dict(flip_size=8), dict(flip_size=True)):
        with pytest.raises(InputError, match=next(iter(bad))):
            EstimatorConfig(**bad)
    base = EstimatorConfig()
    params = base.refine_params(with_mask=True)
    assert params.fb_check and base.hypothesis_refine_params(params) is params
    assert base.flip_params().size == 128 and base.hypothesis_k_rest == 0
    off = EstimatorConfig(hypothesis_fb_check=False, hypothesis_refine_size=160)
    hyp = off.hypothesis_refine_params(off.refine_params(with_mask=True))
    assert not hyp.fb_check and hyp.size == 160 and off.refine_params(with_mask=True).fb_check
    assert EstimatorConfig(flip_size=64).flip_params().size == 64


class _CountingFlow:
    """A FlowEstimator that counts its one-direction flows."""

    def __init__(self, flow):
        self._flow, self.calls = flow, 0

    def flow(self, a, b):
        self.calls += 1
        return self._flow.flow(a, b)

    def flow_checked(self, a, b):
        f_ab = self.flow(a, b)
        return f_ab, self._flow.consistent(f_ab, self.flow(b, a))


def test_one_flow_direction_keeps_every_pixel_and_still_converges(renderer, box_mesh):
    """fb_check=False: one flow per iteration instead of two, the carried G valid on a superset of the checked
    pixels; five iterations from 4 degrees off still end within 2 degrees of the truth (as the checked flow does here)."""
    import dataclasses

    import cv2

    from refpose_cv.crop import ImageQuery
    from refpose_cv.flow import FlowEstimator
    from refpose_cv.geometry import make_pose, rotation_angle_deg
    from refpose_cv.refine import RefineState, _carried_geometry, _view_at, refine_classical

    image, K, truth, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(11))
    query = ImageQuery(image, K, mask)
    R, _ = cv2.Rodrigues(np.deg2rad(4.0) * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0))
    start = make_pose(truth[:3, :3] @ R, truth[:3, 3] * np.array([1.0, 1.0, 1.02]))
    checked = EstimatorConfig().refine_params(with_mask=True)
    one = dataclasses.replace(checked, fb_check=False)
    view = _view_at(query, start, box_mesh, renderer, checked)
    counts, valids = [], []
    for params in (checked, one):
        flow = _CountingFlow(FlowEstimator(preset="fast"))
        valids.append(_carried_geometry(view, flow, params)[1])
        counts.append(flow.calls)
    assert counts == [2, 1] and valids[1].sum() > valids[0].sum() and not (valids[0] & ~valids[1]).any()
    flow = _CountingFlow(FlowEstimator(preset="fast"))
    state = refine_classical(query, RefineState(start), box_mesh, renderer, flow, one, iterations=5,
                             rng=np.random.default_rng(0))
    assert flow.calls == state.iterations >= 1 and rotation_angle_deg(state.cam_from_obj[:3, :3], truth[:3, :3]) < 2.0


def test_k_rest_warps_the_first_group_whole_and_the_others_cut(renderer, printed_box, query, tmp_path, monkeypatch):
    """hypothesis_k_rest=1: the coarse stage gets the first group with all its candidates (at most k) and every
    other group with its first candidate only; off, every group whole."""
    import refpose_cv.estimator as estimator_module

    seen = []
    real = estimator_module.coarse_poses

    def recording(q, groups, *args, **kwargs):
        seen.append([len(g) for g in groups])
        return real(q, groups, *args, **kwargs)

    monkeypatch.setattr(estimator_module, "coarse_poses", recording)
    img, K, _, mask = query
    for rest in (0, 1):
        cfg = EstimatorConfig(n_templates=32, hypothesis_k_rest=rest, keypoint_hypotheses=0)
        with PoseEstimator(printed_box, renderer=renderer, config=cfg, cache_dir=tmp_path) as est:
            assert est.estimate(img, K, mask=mask).success
    whole, cut = seen
    assert len(whole) == len(cut) >= 2 and whole[0] == cut[0] >= 2 and max(whole) <= EstimatorConfig().k
    assert max(whole[1:]) >= 2 and cut[1:] == [1] * (len(cut) - 1)
