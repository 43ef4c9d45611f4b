"""Box segmenter v2: its harder training data (look-alike clutter, loose boxes) and the setting that picks it."""

from types import SimpleNamespace

import numpy as np
import pytest

from refpose_cv.boxseg import default_segmenter_path
from refpose_cv.config import EstimatorConfig
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import InputError
from refpose_cv.mesh import mesh_from_arrays
from refpose_cv.synth import SynthObject
from refpose_cv.training.head_data import HeadDataConfig
from refpose_cv.training.look_alike import look_alike_mesh, look_alike_pool
from refpose_cv.training.seg_data import V2_DATA, SegDataConfig, _query_box


def _cube(colors=None, uv=None, texture=None, scale=10.0):
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float64) * scale
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return mesh_from_arrays(v, f, vertex_colors=colors, uv=uv, texture=texture)


def test_look_alike_mesh_takes_the_targets_texture_or_colours():
    """A distractor keeps its geometry and wears the target's texture (on new uv in [0, 1]) or its vertex
    colours (the colour of the target's vertex at the same place of the unit cube), else stays uncoloured."""
    rng = np.random.default_rng(0)
    src = _cube(scale=30.0)
    tex = np.random.default_rng(1).integers(0, 255, (8, 8, 3), dtype=np.uint8)
    textured = _cube(uv=np.random.default_rng(2).random((8, 2)), texture=tex)
    out = look_alike_mesh(src, textured, rng)
    assert np.array_equal(out.vertices, src.vertices) and np.array_equal(out.texture, tex)
    assert out.uv.shape == (8, 2) and 0.0 <= out.uv.min() <= out.uv.max() <= 1.0
    assert out.content_hash != src.content_hash
    colours = np.random.default_rng(3).random((8, 3))
    out = look_alike_mesh(src, _cube(colors=colours), rng)
    assert out.texture is None and np.allclose(out.vertex_colors, colours, atol=1 / 255)  # same corners
    assert look_alike_mesh(src, _cube(), rng).vertex_colors is None


def test_look_alike_pool_adds_look_alikes_and_a_twin():
    """``n`` recoloured pool meshes and the object itself are added after the pool; a negative n raises."""
    rng = np.random.default_rng(0)
    obj = SynthObject(_cube(colors=np.full((8, 3), 0.5)))
    pool = [SynthObject(_cube(scale=20.0)), SynthObject(_cube(scale=40.0))]
    out = look_alike_pool(obj, pool, 3, rng, twin=True)
    assert len(out) == 6 and out[:2] == pool and out[-1] is obj
    assert all(np.allclose(o.mesh.vertex_colors, 0.5, atol=1 / 255) for o in out[2:5])
    assert len(look_alike_pool(obj, pool, 0, rng)) == 2
    with pytest.raises(InputError, match="n"):
        look_alike_pool(obj, pool, -1, rng)


def test_query_box_loosens_and_stays_in_the_image():
    """With ``loose_box_prob`` 1 every extra box holds the tight box (jitter 0) and grows; all stay inside."""
    mask = np.zeros((60, 80), bool)
    mask[20:40, 30:50] = True
    inst = SimpleNamespace(mask_visib=mask)
    hc = HeadDataConfig(box_jitter=0.0)
    rng = np.random.default_rng(0)
    cfg = SegDataConfig(loose_box_prob=1.0, loose_box_grow=(0.1, 0.5))
    for _ in range(20):
        x, y, w, h = _query_box(inst, rng, hc, cfg, mask.shape)
        assert x <= 30 and y <= 20 and x + w >= 50 and y + h >= 40 and w * h > 20 * 20 * 1.2
        assert x >= 0 and y >= 0 and x + w <= 79 and y + h <= 59
    tight = _query_box(inst, rng, hc, SegDataConfig(), mask.shape)
    assert np.allclose(tight, bbox_from_mask(mask))


def test_seg_data_config_validation_and_v2():
    """V2_DATA is a valid configuration; bad counts and probabilities raise naming the class."""
    cfg = SegDataConfig(**V2_DATA)
    assert cfg.look_alikes > 0 and cfg.twin and cfg.crops_per_render == 2
    for bad in (dict(crops_per_render=0), dict(look_alikes=-1), dict(loose_box_prob=1.5)):
        with pytest.raises(InputError, match="SegDataConfig"):
            SegDataConfig(**bad)


def test_box_segmenter_model_setting_is_checked_and_picks_the_file(tmp_path):
    """Default: the first segmenter's file; a bare name is a shipped file, else a path; a missing shipped name
    or a non-string raises naming the field."""
    assert EstimatorConfig().box_segmenter_path() == default_segmenter_path()
    assert EstimatorConfig(box_segmenter_model="box_segmenter_v2.onnx").box_segmenter_path().name == \
        "box_segmenter_v2.onnx"
    assert EstimatorConfig(box_segmenter_model=str(tmp_path / "s.onnx")).box_segmenter_path() == tmp_path / "s.onnx"
    with pytest.raises(InputError, match="box_segmenter_model.*'box_segmenter_v9.onnx'"):
        EstimatorConfig(box_segmenter_model="box_segmenter_v9.onnx")
    for bad in ("", None, 3):
        with pytest.raises(TypeError, match="box_segmenter_model"):
            EstimatorConfig(box_segmenter_model=bad)


def test_estimator_opens_the_configured_segmenter(renderer, box_mesh, tmp_path):
    """A box-only query opens the ``box_segmenter_model`` file (v2 here), not the default one."""
    from refpose_cv import PoseEstimator

    from helpers import synthetic_query

    from models_onnx import model_path

    if not model_path("box_segmenter_v2.onnx").is_file():
        pytest.skip("models_onnx/box_segmenter_v2.onnx missing")
    v2 = EstimatorConfig(box_segmenter_model="box_segmenter_v2.onnx")
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(4))
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=v2) as est:
        query, estimated = est._full_query(img, K, bbox_from_mask(mask).astype(float), None, {})
        assert estimated and est._segmenter.model_path == v2.box_segmenter_path()
        assert est._segmenter.model_path != default_segmenter_path()


def test_training_data_of_several_files_of_one_object_list(tmp_path):
    """Two data files of the same object list are concatenated (their seconds summed); files of other object
    lists raise naming ``data_path``."""
    pytest.importorskip("torch")
    import json

    from refpose_cv.training.seg_train import _load

    def write(name, n, seed=0, n_objects=3):
        arrays = dict(crop=np.zeros((n, 16, 16, 3), np.uint8), prior=np.ones((n, 16, 16), np.uint8),
                      target=np.zeros((n, 16, 16), np.uint8), feat8=np.zeros((n, 32, 2, 2), np.float16),
                      feat16=np.zeros((n, 96, 1, 1), np.float16), query_object=np.arange(n) % n_objects,
                      seconds=np.array(float(n)), config=np.array(json.dumps({"seed": seed, "n_objects": n_objects})))
        np.savez(tmp_path / name, **arrays)
        return tmp_path / name

    a, b = write("a.npz", 4), write("b.npz", 6)
    data = _load([a, b])
    assert data["crop"].shape[0] == 10 and data["data_seconds"] == 10.0
    assert np.array_equal(data["query_object"], np.r_[np.arange(4) % 3, np.arange(6) % 3])
    assert _load(a)["crop"].shape[0] == 4
    with pytest.raises(InputError, match="data_path"):
        _load([a, write("c.npz", 2, n_objects=5)])
