"""The template classifier: flow-accuracy labels, the smoke training run, the shipped ONNX selector."""

from __future__ import annotations

import numpy as np
import pytest

from refpose_cv.errors import ClosedError, InputError
from refpose_cv.flow import FlowEstimator
from refpose_cv.selection import QueryCrop, inplane_angles, make_selector
from refpose_cv.selection.base import rotate_about_center
from refpose_cv.selection.classical import ClassicalSelector
from refpose_cv.config import TemplateParams
from refpose_cv.templates import build_template_bank
from refpose_cv.training.labels import gt_flow, label_pair, normalized_gray, rotated_query_geometry


@pytest.fixture(scope="module")
def classical_bank(renderer, box_mesh):
    return build_template_bank(box_mesh, renderer, ClassicalSelector(), TemplateParams(n_templates=16), use_cache=False)


def _label(renderer, mesh, bank, n, angle):
    t = bank.render(renderer, mesh, n)
    g, v = rotated_query_geometry(t.geometry, t.mask, angle)
    f, co = gt_flow(g, v, bank.cam_from_obj[n], bank.K[n], t.depth, t.mask, depth_tol_mm=2.0)
    q = rotate_about_center(normalized_gray(t.rgb), angle)
    return label_pair(q, normalized_gray(t.rgb), f, co, v, FlowEstimator())


def test_label_identical_pair_is_accurate(renderer, box_mesh, classical_bank):
    lab = _label(renderer, box_mesh, classical_bank, 3, 0.0)
    assert lab.accurate
    assert lab.epe_median < 0.5 and lab.covisible > 0.99


def test_label_pair_rotated_90_is_inaccurate(renderer, box_mesh, classical_bank):
    lab = _label(renderer, box_mesh, classical_bank, 3, np.pi / 2)
    assert not lab.accurate
    assert lab.epe_median > 10.0


def test_gt_flow_of_identical_views_is_zero(renderer, box_mesh, classical_bank):
    t = classical_bank.render(renderer, box_mesh, 5)
    f, co = gt_flow(t.geometry, t.mask, classical_bank.cam_from_obj[5], classical_bank.K[5], t.depth, t.mask,
                    depth_tol_mm=2.0)
    assert co.sum() > 0.99 * t.mask.sum()
    assert np.abs(f[co]).max() < 0.51  # nearest-pixel depth lookup, sub-pixel projection


def test_onnx_selector_missing_model_raises(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        make_selector("onnx", model_path=tmp_path / "absent.onnx")


def _score_with(selector, renderer, mesh):
    bank = build_template_bank(mesh, renderer, selector, TemplateParams(n_templates=16), use_cache=False)
    q = bank.render(renderer, mesh, 2)
    angles = inplane_angles(12)
    s = selector.score(QueryCrop(q.rgb, q.mask), bank.features, angles)
    return s, bank


def test_onnx_selector_shipped_model_scores(renderer, box_mesh):
    """The shipped model, without torch: (A, N) finite scores; a template matches itself at angle 0."""
    from models_onnx import model_path

    if not model_path("template_classifier.onnx").is_file():
        pytest.fail("models_onnx/template_classifier.onnx is not shipped")
    with make_selector("onnx", top_p=32, intra_op_num_threads=1) as sel:
        s, bank = _score_with(sel, renderer, box_mesh)
    assert s.shape == (12, 16) and s.dtype == np.float32 and np.all(np.isfinite(s))
    assert "onnx_tc_features" in bank.features
    a, n = np.unravel_index(np.argmax(s), s.shape)
    assert n == 2 or float(s[0, 2]) > np.sort(s.ravel())[-8]  # the identical view ranks near the top


def test_onnx_selector_close(renderer, box_mesh):
    sel = make_selector("onnx", top_p=8, intra_op_num_threads=1)
    sel.close()
    sel.close()
    with pytest.raises(ClosedError, match="after close"):
        _score_with(sel, renderer, box_mesh)


def test_smoke_training_exports_a_working_model(tmp_path, renderer, box_mesh):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from click.testing import CliRunner

    from cli.main import cli

    out = tmp_path / "run"
    res = CliRunner().invoke(cli, ["train", "classifier", "--smoke", "--out", str(out), "--threads", "1"])
    assert res.exit_code == 0, res.output
    onnx_path = out / "template_classifier.onnx"
    assert onnx_path.is_file() and (out / "checkpoint.pt").is_file()
    import onnxruntime as ort

    ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    with make_selector("onnx", model_path=onnx_path, top_p=20, intra_op_num_threads=1) as sel:
        s, _ = _score_with(sel, renderer, box_mesh)
    assert s.shape == (12, 16) and np.all(np.isfinite(s))
    # Resume: the checkpoint is complete, so it re-exports without training further.
    res = CliRunner().invoke(cli, ["train", "classifier", "--smoke", "--out", str(out), "--threads", "1", "--resume"])
    assert res.exit_code == 0, res.output
