"""The selection head's harder training queries (real EGL renders, real photos; torch only where marked)."""

import dataclasses
import json
import shutil
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from refpose_cv.config import EstimatorConfig
from refpose_cv.errors import InputError, InputTypeError
from refpose_cv.selection import selector_from_config
from refpose_cv.selection.encoder_head import default_head_path
from refpose_cv.synth import load_photos, procedural_objects, render_image
from refpose_cv.training.head_data import (HARD_QUERIES, HeadDataConfig, _distractor_pool, _render_query,
                                           degrade_image, generate_head_data, kept_pairs, query_synth_config)


def _detail(img: np.ndarray, mask=None) -> float:
    """Variance of the grey Laplacian (inside ``mask`` when given): the image's fine detail."""
    lap = cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32), cv2.CV_32F)
    return float(lap[mask].var() if mask is not None else lap.var())


@pytest.fixture(scope="module")
def photos():
    return load_photos()


@pytest.fixture(scope="module")
def objects(photos):
    return procedural_objects(2, np.random.default_rng(3), shapes=("box",), texture_size=128, photos=photos,
                              appearance="texture")


def test_degrade_lowers_the_resolution_and_is_off_by_default(photos):
    img = cv2.resize(photos[0], (320, 240), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    assert degrade_image(img, rng, HeadDataConfig()) is img and rng.bit_generator.state == state  # no draw
    soft = degrade_image(img, rng, HeadDataConfig(degrade_prob=1.0, degrade_factor=(2.5, 2.5)))
    assert soft.shape == img.shape and soft.dtype == np.uint8
    assert _detail(soft) < 0.5 * _detail(img)
    # Still the same picture: a low-pass copy, not another image.
    assert np.abs(cv2.GaussianBlur(soft, (0, 0), 3).astype(int) - cv2.GaussianBlur(img, (0, 0), 3)).mean() < 6
    jpg = degrade_image(img, rng, HeadDataConfig(jpeg_prob=1.0, jpeg_quality=(35, 35)))
    diff = np.abs(jpg.astype(int) - img).mean()
    assert 0.5 < diff < 12


def test_small_objects_are_rendered_small_and_upsampled_by_the_crop(renderer, objects, photos):
    """A small object's crop is upsampled more than 2x (crop focal > 2 x the largest image focal) and holds less
    fine detail inside the object than a large object's crop of the same object."""
    obj = objects[0]
    pool = _distractor_pool(obj, (), np.random.default_rng(0), HeadDataConfig(), photos)
    details = {}
    for name, frac in (("small", (0.08, 0.09)), ("large", (0.45, 0.5))):
        cfg = HeadDataConfig(size_fraction=frac, mask_fraction=1.0)
        rng, out = np.random.default_rng(1), []
        while len(out) < 2:
            q = _render_query(renderer, obj, rng, cfg, query_synth_config(cfg, 0), photos, pool)
            if q is not None:
                out.append(q)
        if name == "small":
            assert all(K[0, 0] > 2 * 700.0 for _, K, _, _ in out)  # image focal <= 700 px
        details[name] = np.mean([_detail(c.image, cv2.erode(c.mask.astype(np.uint8), np.ones((9, 9))) > 0)
                                 for c, _, _, _ in out])
    assert details["small"] < 0.5 * details["large"]


def test_mesh_occluders_cover_part_of_the_object(renderer, objects, photos):
    """Other objects' meshes join the distractor pool (never the object itself); placed in front, they hide part
    of its silhouette; ``min_visible_fraction`` redraws queries hidden beyond it."""
    obj, others = objects[0], objects
    cfg = HeadDataConfig(**{**HARD_QUERIES, "occluder_prob": 1.0, "size_fraction": (0.15, 0.18),
                            "distractors": (3, 3), "mask_fraction": 1.0})
    pool = _distractor_pool(obj, others, np.random.default_rng(0), cfg, photos)
    assert obj not in pool and all(o in pool for o in others[1:])
    hidden, visible = [], []
    for i in range(4):
        image = render_image(renderer, [obj], query_synth_config(cfg, 3), np.random.default_rng([2, i]),
                             distractors=pool, photos=photos)
        inst = image.instances[0]
        assert inst.mask_visib.sum() <= inst.mask.sum() and not (inst.mask_visib & ~inst.mask).any()
        hidden.append(1.0 - inst.mask_visib.sum() / inst.mask.sum())
        visible.append(int(inst.mask_visib.sum()))
    assert max(hidden) > 0.2 and np.mean(hidden) > 0.1, hidden
    # A partly hidden render again (same seed: the render is the query's first draw): dropped at a visible-fraction
    # limit above its own, kept without one.
    i = next(k for k, (h, v) in enumerate(zip(hidden, visible)) if 0.1 < h < 0.9 and v > 2 * cfg.min_visible_px)
    for limit, dropped in ((1.0 - 0.5 * hidden[i], True), (0.0, False)):
        limited = dataclasses.replace(cfg, min_visible_fraction=limit)
        q = _render_query(renderer, obj, np.random.default_rng([2, i]), limited, query_synth_config(cfg, 3), photos, pool)
        assert (q is None) == dropped


def _fake_queries(obj, seed, config, *, threads=1, others=()):
    n = config.queries_per_object
    return {"inputs": np.zeros((n, 2, 27, 8, 8), np.float16), "err": np.full((n, 2), 30.0, np.float32),
            "base_z": np.zeros((n, 2), np.float32), "has_mask": np.ones(n, bool), "seconds": 0.0,
            "n_others": len(others)}


def test_parts_made_before_the_new_options_still_resume(tmp_path):
    """A parts folder stamped without the new fields is the default configuration (it resumes); the hard
    configuration is another one (refused); every object's query maker sees the whole object list."""
    objs = [SimpleNamespace(source=f"o{i}") for i in range(3)]
    cfg = HeadDataConfig(queries_per_object=2)
    parts = tmp_path / "d.npz.parts"
    parts.mkdir()
    old = {k: v for k, v in dataclasses.asdict(cfg).items() if k in ("n_objects_procedural", "queries_per_object",
                                                                      "top_k", "seed", "box_jitter")}
    (parts / "config.json").write_text(json.dumps(old, sort_keys=True))
    path = generate_head_data(tmp_path / "d.npz", cfg, objects=objs, make_queries=_fake_queries)
    with np.load(path) as z:
        assert z["err"].shape == (6, 2) and list(z["query_object"]) == [0, 0, 1, 1, 2, 2]
    with np.load(parts / "obj_0001.npz") as z:
        assert int(z["n_others"]) == 3
    with pytest.raises(InputError, match="another configuration"):
        generate_head_data(tmp_path / "d.npz", HeadDataConfig(queries_per_object=2, **HARD_QUERIES), objects=objs,
                           make_queries=_fake_queries)


def test_training_concatenates_data_files_of_one_object_list(tmp_path):
    pytest.importorskip("torch")
    from refpose_cv.training.head_train import _load

    objs = [SimpleNamespace(source=f"o{i}") for i in range(3)]
    a = generate_head_data(tmp_path / "a.npz", HeadDataConfig(queries_per_object=2), objects=objs,
                           make_queries=_fake_queries)
    b = generate_head_data(tmp_path / "b.npz", HeadDataConfig(queries_per_object=1), objects=objs[:2],
                           make_queries=_fake_queries)
    data = _load([a, b])
    assert data["n_objects"] == 3 and len(data["err"]) == 8
    assert list(data["query_object"]) == [0, 0, 1, 1, 2, 2, 0, 1]
    other = generate_head_data(tmp_path / "c.npz", HeadDataConfig(queries_per_object=1),
                               objects=[SimpleNamespace(source="x")], make_queries=_fake_queries)
    with pytest.raises(InputError, match="other objects"):
        _load([a, other])


def test_head_model_setting_picks_the_file(tmp_path):
    path = tmp_path / "my_head.onnx"
    shutil.copyfile(default_head_path(), path)
    with selector_from_config(EstimatorConfig(selector="encoder_head", head_model=str(path))) as sel:
        assert sel.model_path == path
    with selector_from_config(EstimatorConfig(selector="encoder_head", head_model="selection_head.onnx")) as sel:
        assert sel.model_path == default_head_path()  # a bare name: a shipped file
    with pytest.raises(InputTypeError, match="head_model"):
        EstimatorConfig(head_model=1)


def test_kept_pairs_top_k_then_far_pairs():
    """far_pairs = 0 keeps the top-K alone without a draw (the earlier heads' data and random stream); more
    appends distinct pairs from outside the top-K, after it; both fields are validated."""
    from refpose_cv.selection.encoder_head import top_pairs

    rng = np.random.default_rng(3)
    base = rng.normal(size=(36, 128)).astype(np.float32)
    state = rng.bit_generator.state
    np.testing.assert_array_equal(kept_pairs(base, HeadDataConfig(top_k=32), rng), top_pairs(base, 32))
    assert rng.bit_generator.state == state
    kept = kept_pairs(base, HeadDataConfig(top_k=96, far_pairs=32), rng)
    assert kept.shape == (128,) and len(np.unique(kept)) == 128
    np.testing.assert_array_equal(kept[:96], top_pairs(base, 96))
    assert base.ravel()[kept[96:]].max() <= base.ravel()[kept[95]]
    assert len(kept_pairs(base, HeadDataConfig(top_k=4600, far_pairs=32), rng)) == base.size  # no more than all
    for field, bad in (("far_pairs", -1), ("far_pairs", 2.5), ("top_k", 0), ("top_k", True)):
        with pytest.raises(InputError, match=field):
            HeadDataConfig(**{field: bad})


def test_pairs_of_the_both_order_are_the_run_time_ones(renderer, box_mesh):
    """encoder_output="both": a query's kept pairs, their head inputs and priors are exactly the run-time
    selector's (the estimator's default encoder_output) top-K, its inputs and priors; the default config keeps
    the stride-16 order of the earlier heads' data (another pool on this query)."""
    from test_encoder import _photo_query

    from helpers import random_rotation
    from refpose_cv.config import TemplateParams
    from refpose_cv.selection import inplane_angles
    from refpose_cv.selection.base import QueryCrop
    from refpose_cv.selection.encoder_head import pair_inputs, pair_prior, top_pairs
    from refpose_cv.selection.encoder_selector import standardize
    from refpose_cv.templates import build_template_bank
    from refpose_cv.training.head_data import _query_record, data_selector

    rng = np.random.default_rng(4)
    rgb, mask, R = _photo_query(renderer, box_mesh, random_rotation(rng), 2.0)
    q, angles, K = QueryCrop(rgb, mask), inplane_angles(12), np.array([[900.0, 0, 128], [0, 900.0, 128], [0, 0, 1]])
    gt = np.eye(4)
    gt[:3, :3] = R
    both, old = HeadDataConfig(encoder_output="both", top_k=24), HeadDataConfig(top_k=24)
    with selector_from_config(EstimatorConfig(head_top_k=24)) as run, data_selector(both) as dsel, \
            data_selector(old) as osel:
        assert run.encoder.maps == dsel.maps == ("feat8", "feat16") and osel.maps == ("feat16",)
        bank = build_template_bank(box_mesh, renderer, run, TemplateParams(n_templates=32), use_cache=False)
        rec = _query_record(dsel, bank, (q, K, gt, True), angles, both)
        rec_old = _query_record(osel, bank, (q, K, gt, True), angles, old)
        qf = run.encoder.query_features(q, angles)
        base = run.encoder.score_query_features(qf, bank.features)
        top = top_pairs(base, 24)
        a, n = np.divmod(top, base.shape[1])
        x = pair_inputs(*qf["feat16"], bank.features["enc_feat_feat16"], bank.features["enc_mask_feat16"], a, n,
                        side=run.encoder.encoder.feature_size)
        only16 = run.encoder.score_query_features({"feat16": qf["feat16"]}, bank.features)
        x16 = pair_inputs(*qf["feat16"], bank.features["enc_feat_feat16"], bank.features["enc_mask_feat16"],
                          *np.divmod(top_pairs(only16, 24), base.shape[1]), side=run.encoder.encoder.feature_size)
    np.testing.assert_array_equal(rec["inputs"], x.astype(np.float16))
    np.testing.assert_allclose(pair_prior(rec["base_z"]), pair_prior(standardize(base).ravel()[top]), atol=1e-6)
    np.testing.assert_array_equal(rec_old["inputs"], x16.astype(np.float16))
    np.testing.assert_array_equal(rec_old["base_z"], standardize(only16).ravel()[top_pairs(only16, 24)])
    assert not np.array_equal(rec["inputs"], rec_old["inputs"])  # the two orders keep other pairs here
    assert rec["err"].shape == (24,) and np.all((rec["err"] >= 0) & (rec["err"] <= 180))


def test_data_order_and_box_mask_options_are_checked_and_stamped(tmp_path):
    """Both new fields are validated; a parts folder of the default configuration refuses the "both" one (and
    the other way round), so the two kinds of pairs are never mixed."""
    for field, bad in (("encoder_output", "feat8"), ("box_mask", "learned")):
        with pytest.raises(InputError, match=field):
            HeadDataConfig(**{field: bad})
    objs = [SimpleNamespace(source=f"o{i}") for i in range(2)]
    generate_head_data(tmp_path / "d.npz", HeadDataConfig(queries_per_object=1), objects=objs,
                       make_queries=_fake_queries)
    for changes in ({"encoder_output": "both"}, {"box_mask": "learned_grabcut"}):
        with pytest.raises(InputError, match="another configuration"):
            generate_head_data(tmp_path / "d.npz", HeadDataConfig(queries_per_object=1, **changes), objects=objs,
                               make_queries=_fake_queries)
    generate_head_data(tmp_path / "e.npz", HeadDataConfig(queries_per_object=1, encoder_output="both"), objects=objs,
                       make_queries=_fake_queries)
    with pytest.raises(InputError, match="another configuration"):
        generate_head_data(tmp_path / "e.npz", HeadDataConfig(queries_per_object=1), objects=objs,
                           make_queries=_fake_queries)


def test_data_encoder_model_opens_that_encoder_and_is_checked_and_stamped(tmp_path):
    """encoder_model: the data selector runs the named encoder (the default: the shipped MobileNetV2 one, as every
    earlier head's data); a bad name is refused clearly; a parts folder of one encoder refuses the other's."""
    from models_onnx import model_path
    from refpose_cv.encoder import default_encoder_path
    from refpose_cv.training.head_data import data_selector

    with data_selector(HeadDataConfig()) as default, \
            data_selector(HeadDataConfig(encoder_model="appearance_encoder_lite0.onnx")) as lite:
        assert default.encoder.model_path == default_encoder_path() and default.encoder.channels == 96
        assert lite.encoder.model_path == model_path("appearance_encoder_lite0.onnx") and lite.encoder.channels == 112
    with pytest.raises(InputError, match="encoder_model.*'appearance_encoder_v9.onnx'"):
        HeadDataConfig(encoder_model="appearance_encoder_v9.onnx")
    for bad in ("", None):
        with pytest.raises(InputTypeError, match="encoder_model"):
            HeadDataConfig(encoder_model=bad)
    from refpose_cv.training.verifier_data import VerifierDataConfig

    with pytest.raises(InputError, match="encoder_model: the verifier's data runs the shipped encoder"):
        VerifierDataConfig(encoder_model="appearance_encoder_lite0.onnx")  # its queries do not read the field
    objs = [SimpleNamespace(source=f"o{i}") for i in range(2)]
    path = generate_head_data(tmp_path / "d.npz", HeadDataConfig(queries_per_object=1), objects=objs,
                              make_queries=_fake_queries)
    with np.load(path) as z:
        assert json.loads(str(z["config"]))["encoder_model"] == "appearance_encoder.onnx"
    with pytest.raises(InputError, match="another configuration"):
        generate_head_data(tmp_path / "d.npz", HeadDataConfig(queries_per_object=1,
                                                              encoder_model="appearance_encoder_lite0.onnx"),
                           objects=objs, make_queries=_fake_queries)
