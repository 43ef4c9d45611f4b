"""How the pieces fit: results as values, stage parameters from the configuration, the template cache key,
closed objects, and the torch-free core."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from refpose_cv import templates
from refpose_cv.config import CoarseParams, EstimatorConfig, RefineParams, TemplateParams
from refpose_cv.errors import ClosedError, FailedEstimateError, InputError, RefPoseError
from refpose_cv.geometry import make_pose, rotation_about_z
from refpose_cv.pose_result import PoseResult
from refpose_cv.render import Light, Renderer
from refpose_cv.selection.classical import ClassicalSelector

ROOT = Path(__file__).resolve().parents[1]


# -- PoseResult ---------------------------------------------------------------------------------
def test_pose_result_from_pose():
    pose = make_pose(rotation_about_z(0.3), np.array([1.0, -2.0, 500.0]))
    res = PoseResult.from_pose(pose, score=0.7, timings={"total": 0.5}, obj_id=3, coarse_cam_from_obj=pose)
    assert res and res.success and res.reason == ""
    np.testing.assert_array_equal(res.cam_from_obj, pose)
    np.testing.assert_array_equal(res.R, pose[:3, :3])
    np.testing.assert_array_equal(res.t, [1.0, -2.0, 500.0])
    assert res.rvec.shape == (3, 1) and res.tvec.shape == (3, 1)
    np.testing.assert_allclose(res.rvec.ravel(), [0.0, 0.0, 0.3], atol=1e-12)
    d = res.to_dict()
    assert d["success"] and d["t_mm"] == [1.0, -2.0, 500.0] and d["obj_id"] == 3 and d["score"] == 0.7
    pose[0, 3] = 99.0  # the result holds its own copy
    assert res.t[0] == 1.0


def test_failed_result_is_falsy_and_has_no_pose():
    res = PoseResult.failure("no hypothesis gave a valid pose", timings={"total": 0.1}, obj_id=5)
    assert not res and not res.success
    assert res.reason == "no hypothesis gave a valid pose" and res.score == 0.0 and res.obj_id == 5
    assert res.timings == {"total": 0.1} and res.coarse_cam_from_obj is None
    for name in ("R", "t", "rvec", "tvec", "cam_from_obj"):
        with pytest.raises(FailedEstimateError, match="no hypothesis gave a valid pose") as info:
            getattr(res, name)
        assert isinstance(info.value, RefPoseError) and isinstance(info.value, AttributeError)
        assert not hasattr(res, name)
    d = res.to_dict()
    assert d["success"] is False and "R" not in d and d["reason"] == res.reason
    assert "success=False" in repr(res)  # repr does not touch the missing pose


# -- parameters derived from the configuration ----------------------------------------------------
def test_stage_parameters_come_from_the_config():
    c = EstimatorConfig(contour_weight=3.0, contour_weight_box=0.5, candidate_limit=123, k=2, pnp_reproj_px=4.0,
                        n_templates=96)
    co = c.coarse_params()
    assert isinstance(co, CoarseParams)
    assert (co.candidate_limit, co.k, co.reproj_px, co.max_points) == (123, 2, 4.0, c.max_pnp_points)
    with_mask, box_only = c.refine_params(with_mask=True), c.refine_params(with_mask=False)
    assert isinstance(with_mask, RefineParams)
    assert with_mask.contour_weight == 3.0 and box_only.contour_weight == 0.5
    assert (with_mask.background, box_only.background) == ("mean", "query")  # "auto" resolved
    assert c.with_(reference_background="black").refine_params(with_mask=True).background == "black"
    tp = c.template_params()
    assert (tp.n_templates, tp.size, tp.enlarge, tp.distance_diameters) == (96, 256, 1.4, 3.0)
    assert TemplateParams() == EstimatorConfig().template_params()
    with pytest.raises(dataclasses.FrozenInstanceError):
        co.k = 3
    with pytest.raises(InputError):
        TemplateParams(n_templates=0)


# -- the template cache key -------------------------------------------------------------------------
def test_cache_key_hashes_what_the_templates_depend_on(box_mesh, monkeypatch):
    sel = ClassicalSelector()
    params = TemplateParams(n_templates=16)
    key = templates.cache_key(box_mesh, sel, params)
    assert key == templates.cache_key(box_mesh, sel, TemplateParams(n_templates=16))  # repeatable
    changed = {
        "n_templates": templates.cache_key(box_mesh, sel, TemplateParams(n_templates=17)),
        "distance": templates.cache_key(box_mesh, sel, dataclasses.replace(params, distance_diameters=3.5)),
        "enlarge": templates.cache_key(box_mesh, sel, dataclasses.replace(params, enlarge=1.5)),
        "size": templates.cache_key(box_mesh, sel, dataclasses.replace(params, size=128)),
        "selector": templates.cache_key(box_mesh, ClassicalSelector(cells=sel.cells + 1), params),
    }
    with monkeypatch.context() as m:
        m.setattr(templates, "TEMPLATE_LIGHT", Light(direction_cam=(0.3, 0.5, 1.0), ambient=0.6))
        changed["light"] = templates.cache_key(box_mesh, sel, params)
    with monkeypatch.context() as m:
        m.setattr(templates, "TEMPLATE_CROP_FOCAL_PX", 900.0)
        changed["crop focal"] = templates.cache_key(box_mesh, sel, params)
    with monkeypatch.context() as m:
        m.setattr(templates, "shader_digest", lambda: "another shader")
        changed["shaders"] = templates.cache_key(box_mesh, sel, params)
    with monkeypatch.context() as m:
        m.setattr(templates, "template_poses", lambda n, c, d: np.tile(np.eye(4), (n, 1, 1)))
        changed["viewpoints"] = templates.cache_key(box_mesh, sel, params)
    assert key not in changed.values(), {k: v for k, v in changed.items() if v == key}
    assert len(set(changed.values())) == len(changed)


# -- closed objects -----------------------------------------------------------------------------------
def test_used_after_close_is_one_error(box_mesh):
    from refpose_cv.estimator import PoseEstimator

    r = Renderer()
    other = Renderer()
    r.render(box_mesh, make_pose(np.eye(3), np.array([0.0, 0.0, 400.0])), np.diag([500.0, 500.0, 1.0]), (32, 32))
    r.close()
    r.close()  # twice is fine
    with pytest.raises(ClosedError, match="after close"):
        r.render(box_mesh, np.eye(4), np.diag([500.0, 500.0, 1.0]), (32, 32))
    # Closing one renderer leaves the others usable.
    out = other.render(box_mesh, make_pose(np.eye(3), np.array([0.0, 0.0, 400.0])),
                       np.array([[500.0, 0, 31.5], [0, 500.0, 31.5], [0, 0, 1]]), (64, 64))
    assert out.mask[32, 32]
    est = PoseEstimator(box_mesh, renderer=other, use_cache=False)
    est.close()
    with pytest.raises(ClosedError, match="PoseEstimator: used after close"):
        est.estimate(np.zeros((64, 64, 3), np.uint8), np.diag([50.0, 50.0, 1.0]), bbox=[10, 10, 20, 20])
    other.close()
    assert issubclass(ClosedError, InputError) and issubclass(ClosedError, ValueError)


# -- optional dependencies --------------------------------------------------------------------------
_NO_TORCH = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "dask", "distributed"):
            raise ImportError(name + " is blocked in this test")
sys.meta_path.insert(0, _Block())
import refpose_cv
import refpose_cv.estimator, refpose_cv.bop.run, refpose_cv.bop.cluster, refpose_cv.peers, refpose_cv.synth
import refpose_cv.training, refpose_cv.training.data, refpose_cv.training.recipe
import cli.main
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "dask", "distributed"))
assert not loaded, loaded
print("ok")
"""


def test_core_imports_no_torch():
    """The package, the estimator, the CLI, the dask runner's options and the torch-free parts of training import
    without torch or dask (optional extras, imported only inside their features)."""
    out = subprocess.run([sys.executable, "-c", _NO_TORCH], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_new_config_fields_are_checked():
    with pytest.raises(InputError, match="candidate_limit"):
        EstimatorConfig(candidate_limit=0)
    with pytest.raises(InputError, match="template_distance"):
        EstimatorConfig(template_distance=0.2)


# -- atomic writes ----------------------------------------------------------------------------------
def test_npz_is_written_atomically(tmp_path):
    """write_npz_atomic: the arrays read back; a write that fails halfway leaves the old file and no temporary."""
    from refpose_cv.atomic import write_npz_atomic

    path = tmp_path / "sub" / "a.npz"
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert write_npz_atomic(path, {"a": a, "n": np.array(3)}) == path
    with np.load(path) as z:
        np.testing.assert_array_equal(z["a"], a)
        assert int(z["n"]) == 3
    path.chmod(0o640)
    write_npz_atomic(path, {"a": a + 1})
    assert path.stat().st_mode & 0o777 == 0o640
    with pytest.raises(Exception):
        write_npz_atomic(path, {"a": a, "bad": (i for i in range(3))})  # a generator cannot be pickled
    with np.load(path) as z:
        np.testing.assert_array_equal(z["a"], a + 1)
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.npz"]
