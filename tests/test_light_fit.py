"""The query's light fitted at a pose (fourteenth session, branch light14): ``refpose_cv.light_fit``,
``Renderer.render_surface`` and ``EstimatorConfig.refine_light``."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import random_rotation, synthetic_query
from refpose_cv import EstimatorConfig
from refpose_cv.config import LightFitParams
from refpose_cv.crop import ImageQuery, crop_image, make_crop
from refpose_cv.errors import ImageError, InputError
from refpose_cv.flow import FlowEstimator
from refpose_cv.geometry import make_pose, project_points
from refpose_cv.light_fit import fit_light, fit_light_at
from refpose_cv.mesh import mesh_from_arrays
from refpose_cv.refine import RefineState, _carried_geometry, _view_at, projected_bbox, refine_classical
from refpose_cv.render import Light
from refpose_cv.templates import TEMPLATE_LIGHT

K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])


@pytest.fixture(scope="module")
def ball():
    """A textured sphere of radius 40 mm: its normals span the visible hemisphere, so the light is determined."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4, radius=40.0)
    v = np.asarray(s.vertices)
    c = 0.5 + 0.3 * np.sin(v[:, :1] / 7.0) * np.cos(v[:, 1:2] / 9.0 + 0.3) + 0.1 * np.sin(v[:, 2:3] / 5.0)
    return mesh_from_arrays(v, s.faces, vertex_colors=np.clip(c * np.array([[1.0, 0.8, 0.6]]) + 0.1, 0, 1), name="ball")


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a) / np.linalg.norm(a), np.asarray(b) / np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def _lit_crop(renderer, mesh, light, seed):
    """(pose, crop, query crop (256, 256, 3) uint8, its mask): ``mesh`` under ``light`` on a gray background."""
    rng = np.random.default_rng(seed)
    T = make_pose(random_rotation(rng), np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(450, 600)]))
    o = renderer.render(mesh, T, K, (480, 640), light=light)
    img = np.clip(np.where(o.mask[..., None], o.rgb, 60) + rng.normal(0, 3, o.rgb.shape), 0, 255).astype(np.uint8)
    crop = make_crop(projected_bbox(mesh, T, K), K, size=256, enlarge=1.4)
    return T, crop, crop_image(img, crop), crop_image(o.mask.astype(np.uint8), crop) > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_recovers_the_light(renderer, ball, seed):
    """A sphere rendered under a known light (specular 0.05, noise 3 gray levels): the fit recovers the direction
    within 3 degrees and the ambient share ambient / (ambient + diffuse) within 0.03 (measured: <= 1.5 deg, 0.02 on
    seeds 0-9 of the benchmark's random lights); the total keeps the fallback's."""
    rng = np.random.default_rng(100 + seed)
    d = np.array([rng.normal() * 0.6, rng.normal() * 0.6, 1.0])
    true = Light(direction_cam=tuple(d / np.linalg.norm(d)), ambient=float(rng.uniform(0.2, 0.5)),
                 diffuse=float(rng.uniform(0.4, 0.8)), specular=0.05)
    T, crop, q, mask = _lit_crop(renderer, ball, true, seed)
    fit = fit_light_at(renderer, ball, T, crop.K, q, mask, TEMPLATE_LIGHT)
    assert fit.fitted, fit.reason
    assert _angle_deg(fit.light.direction_cam, true.direction_cam) < 3.0
    share = fit.light.ambient / (fit.light.ambient + fit.light.diffuse)
    assert abs(share - true.ambient / (true.ambient + true.diffuse)) < 0.03
    assert fit.light.ambient + fit.light.diffuse == pytest.approx(TEMPLATE_LIGHT.ambient + TEMPLATE_LIGHT.diffuse)
    assert fit.residual < 0.5 * fit.fallback_residual
    # Box only (no query mask): the render's mask alone, the same light on this clean background.
    box = fit_light_at(renderer, ball, T, crop.K, q, None, TEMPLATE_LIGHT)
    assert box.fitted and _angle_deg(box.light.direction_cam, true.direction_cam) < 3.0


def test_ill_posed_fits_fall_back():
    """Too few pixels, a light from behind the object, and a query no better explained than by the fallback: the
    fallback light itself, with the reason."""
    rng = np.random.default_rng(0)
    h = w = 64
    yy, xx = np.mgrid[:h, :w]
    nx, ny = (xx - 32) / 50.0, (yy - 32) / 50.0
    normals = np.dstack([nx, ny, -np.sqrt(1 - nx**2 - ny**2)]).astype(np.float32)  # a cap facing the camera
    albedo = rng.uniform(0.3, 0.9, (h, w)).astype(np.float32)
    valid = np.ones((h, w), bool)
    few = np.zeros((h, w), bool)
    few[:5, :5] = True
    out = fit_light(albedo, albedo, normals, few, fallback=TEMPLATE_LIGHT)
    assert not out.fitted and out.light == TEMPLATE_LIGHT and out.reason == "too few pixels"
    # Brighter where the surface turns away from the camera: the only Lambert light is behind the object.
    behind = albedo * (0.2 + 0.8 * np.sqrt(nx**2 + ny**2)).astype(np.float32)
    out = fit_light(behind, albedo, normals, valid, fallback=TEMPLATE_LIGHT)
    assert not out.fitted and out.light == TEMPLATE_LIGHT and "behind" in out.reason
    # Shaded by the fallback light itself: nothing to gain.
    to_light = -np.asarray(TEMPLATE_LIGHT.direction_cam) / np.linalg.norm(TEMPLATE_LIGHT.direction_cam)
    same = albedo * (TEMPLATE_LIGHT.ambient + TEMPLATE_LIGHT.diffuse * np.maximum(normals @ to_light, 0))
    out = fit_light(same.astype(np.float32), albedo, normals, valid, fallback=TEMPLATE_LIGHT)
    assert not out.fitted and out.light == TEMPLATE_LIGHT and "no better" in out.reason


def test_fit_checks_its_inputs(renderer, ball):
    a = np.zeros((8, 8), np.float32)
    with pytest.raises(ImageError, match="normals"):
        fit_light(a, a, np.zeros((8, 8, 2), np.float32), np.ones((8, 8), bool), fallback=TEMPLATE_LIGHT)
    with pytest.raises(ImageError, match="query_rgb"):
        fit_light_at(renderer, ball, np.eye(4), K, np.zeros((8, 8), np.uint8), None, TEMPLATE_LIGHT)
    with pytest.raises(InputError, match="query_mask"):
        fit_light_at(renderer, ball, np.eye(4), K, np.zeros((8, 8, 3), np.uint8), np.ones((4, 4), bool),
                     TEMPLATE_LIGHT)


def test_render_surface_is_what_the_shader_lights(renderer, box_mesh):
    """The surface pass's base colour is the shaded pass's colour under ambient 1 alone, bit for bit, on the same
    mask; its normals are unit and face the camera."""
    T = make_pose(random_rotation(np.random.default_rng(3)), np.array([0.0, 0.0, 400.0]))
    s = renderer.render_surface(box_mesh, T, K, (480, 640))
    o = renderer.render(box_mesh, T, K, (480, 640), light=Light(ambient=1.0, diffuse=0.0, specular=0.0))
    assert np.array_equal(s.mask, o.mask) and np.array_equal(s.albedo, o.rgb)
    n = s.normals[s.mask]
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    vs, us = np.nonzero(s.mask)
    rays = np.linalg.solve(K, np.stack([us, vs, np.ones_like(us)]).astype(np.float64)).T
    assert np.all(np.sum(n * rays, axis=1) <= 1e-6)  # facing the camera (two-sided, as the shader)
    assert not s.normals[~s.mask].any()


def _bias_at_truth(renderer, mesh, seed, params, flow):
    """|mean| (crop px) of the flow correspondences' offsets from their projection at the true pose."""
    img, Kq, T, mask = synthetic_query(renderer, mesh, np.random.default_rng(seed))
    view = _view_at(ImageQuery(img, Kq, mask), T, mesh, renderer, params)
    g, valid, _ = _carried_geometry(view, flow, params)
    vs, us = np.nonzero(valid)
    offsets = np.stack([us, vs], 1) - project_points(g[vs, us].astype(np.float64), T, view.crop.K)
    return float(np.linalg.norm(offsets.mean(0)))


def test_query_light_removes_most_of_the_flow_bias(renderer, box_mesh):
    """The suite's box at its true pose (seeds 20-27): under the template light the flow correspondences are off by
    a mean ~0.9 crop px; under the fitted light less than half of that (seeds 20-30: 0.94 -> 0.13 px, the query's
    own light 0.15)."""
    flow = FlowEstimator()
    template = EstimatorConfig(refine_light="template").refine_params(with_mask=True)
    query = EstimatorConfig(refine_light="query").refine_params(with_mask=True)
    t = np.array([_bias_at_truth(renderer, box_mesh, s, template, flow) for s in range(20, 28)])
    q = np.array([_bias_at_truth(renderer, box_mesh, s, query, flow) for s in range(20, 28)])
    assert t.mean() > 0.5 and q.mean() < 0.5 * t.mean(), (t.round(2), q.round(2))


def test_refinement_keeps_the_light_it_fitted(renderer, box_mesh):
    """With "query" the state carries the light fitted at its first view, and a later refinement from it reuses it;
    with "template" no light is stored and the views are the template's."""
    img, Kq, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(22))
    q, flow = ImageQuery(img, Kq, mask), FlowEstimator()
    params = EstimatorConfig(refine_light="query").refine_params(with_mask=True)
    s1 = refine_classical(q, RefineState(T), box_mesh, renderer, flow, params, iterations=1, rng=np.random.default_rng(0))
    assert s1.light is not None and s1.light != TEMPLATE_LIGHT and s1.view.view.light == s1.light
    s2 = refine_classical(q, s1, box_mesh, renderer, flow, params, iterations=1, rng=np.random.default_rng(0))
    assert s2.light == s1.light
    plain = EstimatorConfig(refine_light="template").refine_params(with_mask=True)
    s3 = refine_classical(q, RefineState(T), box_mesh, renderer, flow, plain, iterations=1, rng=np.random.default_rng(0))
    assert s3.light is None and s3.view.view.light == TEMPLATE_LIGHT


def test_refine_light_field():
    with pytest.raises(InputError, match="refine_light"):
        EstimatorConfig(refine_light="photo")
    assert not EstimatorConfig(refine_light="template").refine_params(with_mask=True).query_light
    assert EstimatorConfig().refine_light == "query"  # the default since the fourteenth session
    q, m = EstimatorConfig(refine_light="query"), EstimatorConfig(refine_light="mask")
    assert q.refine_params(with_mask=True).query_light and q.refine_params(with_mask=False).query_light
    assert q.estimated_mask_refine_params().query_light
    assert q.hypothesis_refine_params(q.refine_params(with_mask=False)).query_light
    assert m.refine_params(with_mask=True).query_light and not m.refine_params(with_mask=False).query_light
    assert not m.estimated_mask_refine_params().query_light


def test_query_scope_fits_one_light_for_every_refinement(renderer, box_mesh, monkeypatch):
    """``refine_light_scope="query"``: the estimator fits the light once per query (at the first start) and every
    refinement shades under it; "hypothesis": each refinement's first view fits its own."""
    import refpose_cv.refine as refine_module
    from refpose_cv import PoseEstimator

    calls = []
    real = refine_module.fit_light_at
    monkeypatch.setattr(refine_module, "fit_light_at", lambda *a: calls.append(1) or real(*a))
    img, Kq, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(21))
    ys, xs = np.nonzero(mask)
    box = np.array([xs.min(), ys.min(), np.ptp(xs), np.ptp(ys)], float)
    counts = {}
    for scope in ("hypothesis", "query"):
        calls.clear()
        cfg = EstimatorConfig(refine_light="query", refine_light_scope=scope, n_templates=48, keypoint_hypotheses=0)
        with PoseEstimator(box_mesh, config=cfg, renderer=renderer, use_cache=False) as est:
            assert est.estimate(img, Kq, bbox=box, mask=mask)
        counts[scope] = len(calls)
    assert counts["query"] == 1 and counts["hypothesis"] > 1, counts
    with pytest.raises(InputError, match="refine_light_scope"):
        EstimatorConfig(refine_light_scope="image")


@pytest.mark.parametrize("seed", [0, 1])
def test_lit_share_recovers_a_light_from_the_side(renderer, ball, seed):
    """``light_fit_behind`` (fifteenth session, branch lit15): the sphere lit from the side (10 % towards the
    camera, ambient 0.3). Judged on the linear first round, the shadowed half pulls the direction away from the
    camera and the fit falls back ("behind"); "lit_share" recovers the direction within 2 degrees (measured:
    <= 0.3 deg) with a residual under a fifth of the fallback's."""
    d = np.array([1.0, 0.0, 0.1]) / np.linalg.norm([1.0, 0.0, 0.1])
    true = Light(direction_cam=tuple(d), ambient=0.3, diffuse=0.7, specular=0.05)
    T, crop, q, mask = _lit_crop(renderer, ball, true, seed)
    linear = fit_light_at(renderer, ball, T, crop.K, q, mask, TEMPLATE_LIGHT)
    assert not linear.fitted and "behind" in linear.reason and linear.light == TEMPLATE_LIGHT
    fit = fit_light_at(renderer, ball, T, crop.K, q, mask, TEMPLATE_LIGHT, LightFitParams(behind="lit_share"))
    assert fit.fitted, fit.reason
    assert _angle_deg(fit.light.direction_cam, d) < 2.0
    assert fit.residual < 0.2 * fit.fallback_residual


def test_lit_share_still_rejects_a_light_from_behind():
    """A cap facing the camera, lit from behind: its light leaves under a fifth of the fit's pixels lit, and
    "lit_share" falls back as "linear" does."""
    h = w = 64
    yy, xx = np.mgrid[:h, :w]
    nx, ny = (xx - 32) / 50.0, (yy - 32) / 50.0
    normals = np.dstack([nx, ny, -np.sqrt(1 - nx**2 - ny**2)]).astype(np.float32)
    albedo = np.random.default_rng(0).uniform(0.3, 0.9, (h, w)).astype(np.float32)
    # A light from behind and the left lights a crescent at the rim, 8 % of the cap.
    to_light = np.array([-0.8, 0.0, 0.6])
    rim = albedo * (0.2 + 0.8 * np.maximum(normals @ to_light, 0)).astype(np.float32)
    out = fit_light(rim, albedo, normals, np.ones((h, w), bool), fallback=TEMPLATE_LIGHT,
                    params=LightFitParams(behind="lit_share"))
    assert not out.fitted and out.light == TEMPLATE_LIGHT and "behind" in out.reason


def test_light_fit_behind_field():
    assert EstimatorConfig().light_fit_behind == "linear"  # off by default
    assert EstimatorConfig().refine_params(with_mask=True).light_fit == LightFitParams()
    cfg = EstimatorConfig(light_fit_behind="lit_share")
    for params in (cfg.refine_params(with_mask=True), cfg.refine_params(with_mask=False),
                   cfg.estimated_mask_refine_params(), cfg.hypothesis_refine_params(cfg.refine_params(with_mask=True))):
        assert params.light_fit.behind == "lit_share"
    assert EstimatorConfig(light_fit_behind="search").refine_params(with_mask=False).light_fit.behind == "search"
    with pytest.raises(InputError, match="light_fit_behind"):
        EstimatorConfig(light_fit_behind="front")
    with pytest.raises(InputError, match="behind"):
        LightFitParams(behind="linear_fit")
    for bad in (0.0, 1.5, float("nan"), True):
        with pytest.raises(InputError, match="min_lit"):
            LightFitParams(min_lit=bad)


def test_search_recovers_a_light_from_above_that_lit_share_rejects():
    """A cap facing the camera lit from above and slightly behind (the light of YCB-V's photographs, seen from
    above the table): from the fallback's shadows the rounds end with a light that lights under a fifth of it
    ("lit_share" falls back); "search" restarts from the shadows of a light from above and recovers the direction
    within 10 degrees (measured: 7.9; the cap's normals span part of the hemisphere only, and the ridge picks
    among lights that explain it nearly alike: residual 1e-4 against the fallback's 0.05)."""
    h = w = 64
    yy, xx = np.mgrid[:h, :w]
    nx, ny = (xx - 32) / 40.0, (yy - 32) / 40.0
    normals = np.dstack([nx, ny, -np.sqrt(np.clip(1 - nx**2 - ny**2, 0.05, 1))]).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    albedo = np.random.default_rng(0).uniform(0.3, 0.9, (h, w)).astype(np.float32)
    to_light = np.array([0.0, -0.95, 0.3]) / np.linalg.norm([0.0, -0.95, 0.3])
    query = (albedo * (0.2 + 0.8 * np.maximum(normals @ to_light, 0))).astype(np.float32)
    valid = np.ones((h, w), bool)
    share = fit_light(query, albedo, normals, valid, fallback=TEMPLATE_LIGHT, params=LightFitParams(behind="lit_share"))
    assert not share.fitted and "behind" in share.reason
    search = fit_light(query, albedo, normals, valid, fallback=TEMPLATE_LIGHT, params=LightFitParams(behind="search"))
    assert search.fitted, search.reason
    assert _angle_deg(search.light.direction_cam, -to_light) < 10.0 and search.residual < 0.1 * search.fallback_residual
