"""The learned selection head on the frozen encoder (real ONNX sessions, real EGL renders)."""

import numpy as np
import pytest

from helpers import random_rotation
from refpose_cv.config import EstimatorConfig, TemplateParams
from refpose_cv.errors import ClosedError, InputError
from refpose_cv.selection import QueryCrop, inplane_angles, selector_from_config
from refpose_cv.selection.encoder_head import (EncoderHeadSelector, HeadNotFoundError, default_head_path,
                                               pair_inputs, pair_prior, rerank, top_pairs)
from refpose_cv.selection.encoder_selector import EncoderSelector
from refpose_cv.templates import build_template_bank, cache_key


def _unit(x, axis):
    return x / np.linalg.norm(x, axis=axis, keepdims=True)


def test_pair_inputs_are_the_local_correlation_volume():
    rng = np.random.default_rng(0)
    A, N, C, s = 3, 4, 6, 5
    q = _unit(rng.normal(size=(A, C, s * s)), 1).astype(np.float32)
    w = rng.uniform(0.5, 1.0, (A, s * s)).astype(np.float32)
    t = _unit(rng.normal(size=(N, C, s, s)), 1)
    m = rng.uniform(0, 1, (N, s * s)).astype(np.float32)
    tf = (t * m.reshape(N, 1, s, s)).reshape(N, -1).astype(np.float16)
    x = pair_inputs(q, w, tf, m, np.array([2, 0]), np.array([1, 3]), side=s, radius=1)
    assert x.shape == (2, 11, s, s) and x.dtype == np.float32
    qa, tn = q[2].reshape(C, s, s), tf[1].astype(np.float32).reshape(C, s, s)
    # Channel 4 of the 3 x 3 window is offset (0, 0); channel 5 is (0, +1): the template cell to the right.
    np.testing.assert_allclose(x[0, 4], (qa * tn).sum(0), atol=1e-5)
    np.testing.assert_allclose(x[0, 5, :, :-1], (qa[:, :, :-1] * tn[:, :, 1:]).sum(0), atol=1e-5)
    assert np.all(x[0, 5, :, -1] == 0)  # beyond the map's edge: zero padding
    np.testing.assert_allclose(x[1, 9].ravel(), m[3])
    np.testing.assert_allclose(x[1, 10].ravel(), w[0])
    with pytest.raises(InputError, match="angle_idx"):
        pair_inputs(q, w, tf, m, np.array([0, 1]), np.array([0]), side=s)


def test_top_pairs_and_rerank_order():
    rng = np.random.default_rng(1)
    base = rng.normal(size=(6, 10)).astype(np.float32)
    top = top_pairs(base, 5)
    assert np.all(np.diff(base.ravel()[top]) <= 0) and len(top) == 5
    assert len(top_pairs(base, 1000)) == 60
    head = np.array([0.1, 3.0, -2.0, 0.5, 1.0])
    out = rerank(base, top, head)
    order = np.argsort(-out.ravel(), kind="stable")
    np.testing.assert_array_equal(order[:5], top[np.argsort(-head)])  # the re-ranked pairs first, by the head
    rest = order[5:]
    assert np.all(np.diff(base.ravel()[rest]) <= 0)  # then the others in the training-free order
    np.testing.assert_allclose(pair_prior(np.array([[4.0, 3.5, 1.0]])), [[0.0, -0.5, -3.0]])


def test_head_selector_errors(tmp_path):
    with pytest.raises(HeadNotFoundError, match="model_path"):
        EncoderHeadSelector(model_path=tmp_path / "missing.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(HeadNotFoundError, match="not a readable ONNX model"):
        EncoderHeadSelector(model_path=bad)
    with pytest.raises(InputError, match="top_k"):
        EncoderHeadSelector(top_k=0)
    with pytest.raises(InputError, match="prior_weight"):
        EncoderHeadSelector(prior_weight=-1.0)
    with pytest.raises(InputError, match="feat16"):
        EncoderHeadSelector(EncoderSelector(output="feat8"))
    with pytest.raises(InputError, match="head_top_k"):
        EstimatorConfig(head_top_k=0)
    sel = EncoderHeadSelector()
    with pytest.raises(InputError, match="inputs"):
        sel.head_logits(np.zeros((2, 5, 8, 8), np.float32), np.zeros(2))
    with pytest.raises(InputError, match="prior"):
        sel.head_logits(np.zeros((2, 27, 8, 8), np.float32), np.zeros(3))
    assert sel.head_logits(np.zeros((0, 27, 8, 8), np.float32), np.zeros(0)).shape == (0,)
    sel.close()
    sel.close()
    with pytest.raises(ClosedError):
        sel.head_logits(np.zeros((1, 27, 8, 8), np.float32), np.zeros(1))


def test_head_selector_from_the_config(box_mesh):
    with selector_from_config(EstimatorConfig(selector="encoder_head", head_top_k=12, head_prior_weight=0.5)) as sel:
        assert isinstance(sel, EncoderHeadSelector) and sel.top_k == 12 and sel.prior_weight == 0.5
        assert sel.name == "encoder_head" and sel.cache_params() == sel.encoder.cache_params()
        assert sel.model_path.name == "selection_head_v2.onnx" and sel.model_path.is_file()
        # the head reads the encoder's template features as they are: one cached bank for both selectors
        with selector_from_config(EstimatorConfig(selector="encoder")) as enc:
            params = TemplateParams(n_templates=16)
            assert cache_key(box_mesh, sel, params) == cache_key(box_mesh, enc, params)
    # head_model="" is the first shipped head
    with selector_from_config(EstimatorConfig(selector="encoder_head", head_model="")) as sel:
        assert sel.model_path == default_head_path()


def test_exported_head_matches_torch(tmp_path):
    """Where torch and onnx are installed (extra 'train'): a head with random (non-zero) weights exports to an
    ONNX graph whose logits agree with torch to 1e-4, and the runtime selector runs that file."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from refpose_cv.training.head_train import HeadRecipe, SelectionHead, export_head_onnx

    torch.manual_seed(3)
    model = SelectionHead(HeadRecipe().width)
    torch.nn.init.normal_(model.fc[-1].weight, std=0.5)
    ck = tmp_path / "best.pt"
    torch.save({"model": model.state_dict(), "recipe": {"width": HeadRecipe().width}, "epoch": 0}, ck)
    path, err = export_head_onnx(ck, tmp_path / "head.onnx")
    assert err <= 1e-4
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 27, 8, 8)).astype(np.float32)
    prior = -rng.uniform(0, 2, 5).astype(np.float32)
    with torch.no_grad():
        ref = model.eval()(torch.from_numpy(x), torch.from_numpy(prior)).numpy()
    with EncoderHeadSelector(model_path=path) as sel:
        got = sel.head_logits(x, prior)
    assert np.abs(got - ref).max() <= 1e-4 and np.ptp(ref) > 1e-2  # the correction is not zero


@pytest.mark.parametrize("axis, flip", [("x", -1), ("y", -2)])
def test_training_mirror_is_the_inputs_of_mirrored_maps(axis, flip):
    """The training augmentation equals :func:`pair_inputs` of mirrored query and template maps (extra 'train')."""
    torch = pytest.importorskip("torch")
    from refpose_cv.training.head_train import _mirror

    rng = np.random.default_rng(2)
    C, s = 4, 8
    q, t = rng.normal(size=(2, 1, C, s, s)).astype(np.float32)
    w, m = rng.random((2, 1, s, s)).astype(np.float32)

    def inputs(q, w, t, m):
        f = [np.ascontiguousarray(a).reshape(1, -1) for a in (w, t, m)]
        return pair_inputs(np.ascontiguousarray(q).reshape(1, C, -1), f[0], f[1], f[2], np.array([0]), np.array([0]),
                           side=s)

    x = inputs(q, w, t, m)
    mirrored = inputs(*(np.flip(a, flip) for a in (q, w, t, m)))
    got = _mirror(torch.from_numpy(x)[None], axis)[0].numpy()
    np.testing.assert_allclose(got, mirrored, atol=1e-6)
    assert np.abs(got - x).max() > 1e-2


@pytest.fixture(scope="module")
def head_bank(renderer, box_mesh):
    with EncoderHeadSelector() as sel:
        yield build_template_bank(box_mesh, renderer, sel, TemplateParams(n_templates=128), use_cache=False)


@pytest.mark.parametrize("seed, with_mask", [(7, True), (7, False), (10, True)])
def test_head_fixes_a_wrong_training_free_first_pair(renderer, box_mesh, head_bank, seed, with_mask):
    """The textured box (symmetric shape, asymmetric printing) over a photograph, on queries where the
    training-free encoder score ranks a pair 15 degrees or more off first (asserted: the case is hard): the
    shipped head ranks a pair within 15 degrees first. The box is not among the head's training objects."""
    from test_encoder import _photo_query

    from refpose_cv.geometry import rotation_about_z, rotation_angle_deg

    rng = np.random.default_rng(seed)
    rgb, mask, R = _photo_query(renderer, box_mesh, random_rotation(rng), rng.uniform(0.5, 5.5))
    q, angles = QueryCrop(rgb, mask if with_mask else None), inplane_angles(36)

    def first_error(scores):
        a, n = np.divmod(int(np.argmax(scores)), scores.shape[1])
        return rotation_angle_deg(R, rotation_about_z(angles[a]) @ head_bank.cam_from_obj[n, :3, :3])

    with EncoderHeadSelector() as sel:
        base = sel.encoder.score(q, head_bank.features, angles)
        scores = sel.score(q, head_bank.features, angles)
    assert scores.shape == base.shape == (36, head_bank.n) and scores.dtype == np.float32
    assert first_error(base) >= 15.0
    assert first_error(scores) < 15.0
    # Outside the re-ranked top-K the training-free order is kept.
    top = top_pairs(base, sel.top_k)
    rest = np.setdiff1d(np.arange(base.size), top)
    assert scores.ravel()[rest].max() < scores.ravel()[top].min()
    order = np.argsort(-scores.ravel()[rest], kind="stable")
    assert np.all(np.diff(base.ravel()[rest][order]) <= 1e-6)  # (up to float32 rounding of the standardisation)


def test_training_starts_from_an_exported_head(tmp_path):
    """Where torch and onnx are installed: ``initial_weights`` of an exported .onnx file are the exported
    checkpoint's weights (a run can start from a shipped head), and a file without the head's parameters is
    refused."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from models_onnx import model_path
    from refpose_cv.training.head_train import HeadRecipe, SelectionHead, export_head_onnx, initial_weights

    torch.manual_seed(5)
    model = SelectionHead(HeadRecipe().width)
    torch.nn.init.normal_(model.fc[-1].weight, std=0.5)
    with torch.no_grad():
        model.prior_scale.fill_(0.7)
    ck = tmp_path / "best.pt"
    torch.save({"model": model.state_dict(), "recipe": {"width": HeadRecipe().width}, "epoch": 0}, ck)
    path, _ = export_head_onnx(ck, tmp_path / "head.onnx")
    got = initial_weights(path)
    assert set(got) == set(model.state_dict())
    assert all(torch.equal(got[k], v) for k, v in model.state_dict().items())
    fresh = SelectionHead(HeadRecipe().width)
    fresh.load_state_dict(got)
    assert float(fresh.prior_scale.detach()) == pytest.approx(0.7)
    with pytest.raises(InputError, match="lacks"):
        initial_weights(model_path("appearance_encoder.onnx"))


def test_smoke_training_runs_resumes_and_exports(tmp_path):
    """``refpose train head --smoke`` (extra 'train'): queries rendered and resumed from their parts, a head
    trained, exported, and run by the runtime selector."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from click.testing import CliRunner

    from cli.main import cli

    out = tmp_path / "run"
    res = CliRunner().invoke(cli, ["train", "head", "--smoke", "--out", str(out), "--threads", "1"])
    assert res.exit_code == 0, res.output
    with np.load(out / "head_data.npz") as z:
        assert z["inputs"].shape == (6, 8, 27, 8, 8) and z["inputs"].dtype == np.float16
        assert z["err"].shape == (6, 8) and np.all((z["err"] >= 0) & (z["err"] <= 180))
    # Resume: the parts are reused (no object rendered again) and the finished checkpoint re-exported.
    parts = sorted((out / "head_data.npz.parts").glob("obj_*.npz"))
    stamps = [p.stat().st_mtime_ns for p in parts]
    res = CliRunner().invoke(cli, ["train", "head", "--smoke", "--out", str(out), "--threads", "1", "--resume"])
    assert res.exit_code == 0, res.output
    assert len(parts) == 2 and [p.stat().st_mtime_ns for p in parts] == stamps
    with EncoderHeadSelector(model_path=out / "selection_head.onnx", top_k=4) as sel:
        assert sel.head_logits(np.zeros((3, 27, 8, 8), np.float32), np.zeros(3)).shape == (3,)


def test_smoke_training_on_the_run_time_order_records_it(tmp_path):
    """``refpose train head --smoke --encoder-output both --box-mask learned_grabcut --n-templates 24``: the run
    trains and exports, its summary and the ONNX metadata record the data's order, box mask and template count
    (the option replaces the smoke data's 16), and the same folder with
    the default order is refused (its parts are of another configuration)."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import json

    import onnx
    from click.testing import CliRunner

    from cli.main import cli

    out = tmp_path / "run"
    args = ["train", "head", "--smoke", "--out", str(out), "--threads", "1"]
    res = CliRunner().invoke(cli, args + ["--encoder-output", "both", "--box-mask", "learned_grabcut",
                                          "--n-templates", "24"])
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["data"]["encoder_output"] == "both" and summary["data"]["box_mask"] == "learned_grabcut"
    assert summary["data"]["n_templates"] == 24  # --n-templates replaces the smoke data's 16
    meta = {p.key: p.value for p in onnx.load(str(out / "selection_head.onnx")).metadata_props}
    assert json.loads(meta["data"])["encoder_output"] == "both"
    with np.load(out / "head_data.npz") as z:
        assert z["inputs"].shape == (6, 8, 27, 8, 8) and json.loads(str(z["config"]))["encoder_output"] == "both"
    res = CliRunner().invoke(cli, args + ["--resume"])
    assert res.exit_code != 0 and "another configuration" in res.output


def test_head_over_every_pair_is_an_explicit_full_scoring(renderer, box_mesh, head_bank):
    """top_k = A x N (every pair, in chunks of 512): the order is the head's logit over an explicit scoring of
    all pairs, and a query that is template 77's own render ranks that template's pose (angle 0) first; a
    wider list keeps the candidate table's shape and the top-K-above-the-rest contract."""
    from refpose_cv.selection.encoder_selector import standardize

    index, out = 77, head_bank.render(renderer, box_mesh, 77)
    q, angles = QueryCrop(out.rgb, out.mask), inplane_angles(12)  # 12 x 128 pairs: 3 chunks
    with EncoderHeadSelector(top_k=12 * head_bank.n) as sel:
        scores = sel.score(q, head_bank.features, angles)
        qf = sel.encoder.query_features(q, angles)
        base = sel.encoder.score_query_features(qf, head_bank.features)
        order = top_pairs(base, base.size)
        a, n = np.divmod(order, base.shape[1])
        x = pair_inputs(*qf["feat16"], head_bank.features["enc_feat_feat16"], head_bank.features["enc_mask_feat16"],
                        a, n, side=sel.encoder.encoder.feature_size)
        explicit = sel.head_logits(x, pair_prior(standardize(base).ravel()[order]))
    wide = {}
    for k in (64, 256):
        with EncoderHeadSelector(top_k=k) as other:
            wide[k] = other.score(q, head_bank.features, angles)
    assert scores.shape == (12, head_bank.n) and scores.dtype == np.float32 and np.isfinite(scores).all()
    np.testing.assert_allclose(scores.ravel()[order] - scores.max(), explicit - explicit.max(), atol=1e-4)
    assert int(np.argmax(scores)) == index  # angle 0 (row 0), template ``index``
    for k, s in wide.items():
        top = top_pairs(base, k)
        rest = np.setdiff1d(np.arange(base.size), top)
        assert s.shape == base.shape and s.ravel()[rest].max() < s.ravel()[top].min()
        np.testing.assert_array_equal(np.argsort(-s.ravel()[top], kind="stable"),
                                      np.argsort(-explicit[:k], kind="stable"))


def test_head_on_the_pool_of_both_maps(renderer, box_mesh):
    """encoder_output="both": the pairs re-ranked are the top-K of the mean of the stride-8 and stride-16
    similarities (a pool the stride-16 order alone does not give), and the head still scores them on the
    stride-16 inputs; the stride-8 map alone is refused."""
    from test_encoder import _photo_query

    from refpose_cv.selection.encoder_selector import standardize

    config = EstimatorConfig(selector="encoder_head", encoder_output="both", head_top_k=24)
    rng = np.random.default_rng(4)
    rgb, mask, _ = _photo_query(renderer, box_mesh, random_rotation(rng), 2.0)
    q, angles = QueryCrop(rgb, mask), inplane_angles(12)
    with selector_from_config(config) as sel:
        assert sel.encoder.maps == ("feat8", "feat16")
        bank = build_template_bank(box_mesh, renderer, sel, TemplateParams(n_templates=32), use_cache=False)
        scores = sel.score(q, bank.features, angles)
        qf = sel.encoder.query_features(q, angles)
        base = sel.encoder.score_query_features(qf, bank.features)
        only16 = sel.encoder.score_query_features({"feat16": qf["feat16"]}, bank.features)
        top = top_pairs(base, 24)
        a, n = np.divmod(top, base.shape[1])
        x = pair_inputs(*qf["feat16"], bank.features["enc_feat_feat16"], bank.features["enc_mask_feat16"], a, n,
                        side=sel.encoder.encoder.feature_size)
        explicit = sel.head_logits(x, pair_prior(standardize(base).ravel()[top]))
    assert set(top) != set(top_pairs(only16, 24))  # the two pools differ on this query
    rest = np.setdiff1d(np.arange(base.size), top)
    assert scores.shape == base.shape and scores.ravel()[rest].max() < scores.ravel()[top].min()
    np.testing.assert_array_equal(np.argsort(-scores.ravel()[top], kind="stable"),
                                  np.argsort(-explicit, kind="stable"))
    with pytest.raises(InputError, match="feat16"):
        selector_from_config(EstimatorConfig(selector="encoder_head", encoder_output="feat8"))


def test_a_head_run_on_another_encoder_than_its_own_warns(caplog):
    """A head without encoder metadata (v1-v5) was trained on the shipped MobileNetV2 encoder: on it no warning,
    on EfficientNet-Lite0's features a warning that names both encoders."""
    import logging

    with caplog.at_level(logging.WARNING, logger="refpose_cv.selection.encoder_head"):
        with selector_from_config(EstimatorConfig()):
            pass
        assert not caplog.records
        with selector_from_config(EstimatorConfig(encoder_model="appearance_encoder_lite0.onnx")):
            pass
    assert len(caplog.records) == 1
    assert "appearance_encoder.onnx" in caplog.text and "appearance_encoder_lite0.onnx" in caplog.text


def test_smoke_training_on_another_encoder_records_it(tmp_path, caplog):
    """``refpose train head --smoke --encoder-model appearance_encoder_lite0.onnx``: the data, summary and ONNX
    metadata record the encoder (name and digest); the head runs silently on it and warns on the default one;
    an unknown encoder name is refused before any rendering."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import json
    import logging

    import onnx
    from click.testing import CliRunner

    from cli.main import cli
    from models_onnx import model_path
    from refpose_cv.encoder import AppearanceEncoder
    from refpose_cv.onnx_session import file_digest

    out, lite = tmp_path / "run", model_path("appearance_encoder_lite0.onnx")
    args = ["train", "head", "--smoke", "--out", str(out), "--threads", "1"]
    res = CliRunner().invoke(cli, args + ["--encoder-model", "appearance_encoder_lite0.onnx"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "summary.json").read_text())["data"]["encoder_model"] == "appearance_encoder_lite0.onnx"
    meta = {p.key: p.value for p in onnx.load(str(out / "selection_head.onnx")).metadata_props}
    assert meta["encoder_model"] == lite.name and meta["encoder_digest"] == file_digest(lite)
    with caplog.at_level(logging.WARNING, logger="refpose_cv.selection.encoder_head"):
        with EncoderHeadSelector(EncoderSelector(AppearanceEncoder(lite)), model_path=out / "selection_head.onnx"):
            pass
        assert not caplog.records
        with EncoderHeadSelector(model_path=out / "selection_head.onnx"):
            pass
    assert len(caplog.records) == 1 and "appearance_encoder_lite0.onnx" in caplog.text
    res = CliRunner().invoke(cli, ["train", "head", "--smoke", "--out", str(tmp_path / "bad"), "--encoder-model",
                                 "nope.onnx"])
    assert res.exit_code != 0 and "encoder_model" in res.output and "nope.onnx" in res.output
    assert not (tmp_path / "bad" / "head_data.npz.parts").exists()
