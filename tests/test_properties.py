"""Issue 8, item 10: property-based tests of the loaders and validators (hypothesis).

The property everywhere: a loader or validator either returns a valid result or raises a
``RefPoseError`` whose message names the argument or the file; never another exception.
Examples are bounded and derandomised (repeatable, well under a minute in all).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from hypothesis import HealthCheck, given, settings  # the dev extra installs it
from hypothesis import strategies as st

from refpose_cv.errors import RefPoseError

SETTINGS = dict(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

_PNG = b"\x89PNG\r\n\x1a\n"
_JPEG = b"\xff\xd8\xff\xe0"

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=6), inner, max_size=6),
    max_leaves=20,
)
numberish = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**4, 10**4), st.none(),
                      st.text(max_size=3), st.lists(st.floats(-1e3, 1e3), max_size=3))


def _scratch() -> Path:
    return Path(tempfile.mkdtemp(prefix="refpose-hyp-"))


def _expect_named(fn, *names):
    """Run ``fn``; a RefPoseError must name one of ``names``; any other exception fails the test."""
    try:
        return fn()
    except RefPoseError as exc:
        msg = str(exc)
        assert any(n in msg for n in names), f"error does not name {names}: {msg}"
        return None


# -- image files ---------------------------------------------------------------------------------

@settings(max_examples=60, **SETTINGS)
@given(ext=st.sampled_from([".png", ".jpg"]), prefix=st.sampled_from([b"", _PNG, _JPEG]),
       body=st.binary(max_size=300))
def test_random_bytes_as_images(ext, prefix, body):
    from refpose_cv.inputs import read_image

    folder = _scratch()
    try:
        p = folder / f"frame{ext}"
        p.write_bytes(prefix + body)
        img = _expect_named(lambda: read_image(p, name="image"), str(p))
        if img is not None:
            assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    finally:
        shutil.rmtree(folder)


@settings(max_examples=25, **SETTINGS)
@given(ext=st.sampled_from([".png", ".jpg"]), cut=st.floats(0.0, 1.0), flip=st.integers(0, 10**9))
def test_damaged_real_images(ext, cut, flip):
    """A real encoded image, cut short or with one byte flipped: a whole image or a named error."""
    import cv2

    from refpose_cv.inputs import read_image

    img = np.random.default_rng(0).integers(0, 255, (40, 50, 3), dtype=np.uint8)
    data = bytearray(cv2.imencode(ext, img)[1].tobytes())
    data = data[: max(1, int(len(data) * cut))]
    data[flip % len(data)] ^= 0x5A
    folder = _scratch()
    try:
        p = folder / f"frame{ext}"
        p.write_bytes(bytes(data))
        out = _expect_named(lambda: read_image(p), str(p))
        if out is not None:
            assert out.dtype == np.uint8 and out.ndim == 3
    finally:
        shutil.rmtree(folder)


# -- mesh files ----------------------------------------------------------------------------------

ply_headers = st.sampled_from([
    b"", b"ply\n", b"ply\nformat ascii 1.0\n", b"ply\nformat binary_little_endian 1.0\n",
    b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    b"element face 1\nproperty list uchar int vertex_indices\nend_header\n",
])
obj_lines = st.lists(st.sampled_from(["v 0 0 0", "v 10 0 0", "v 0 10 0", "v 1e400 0 0", "v nan 1 2", "f 1 2 3",
                                      "f 1 2 9", "f -1 -2 -3", "vt 0 1", "vn 0 0 1", "f 1/1 2/2 3/3", "mtllib x.mtl",
                                      "usemtl m", "o part", "g grp", "v a b c", "f"]), max_size=12)


@settings(max_examples=40, **SETTINGS)
@given(header=ply_headers, body=st.binary(max_size=200))
def test_random_ply_files(header, body):
    from refpose_cv.mesh import load_mesh

    folder = _scratch()
    try:
        p = folder / "obj.ply"
        p.write_bytes(header + body)
        m = _expect_named(lambda: load_mesh(p, argname="mesh"), "mesh")
        if m is not None:
            assert m.diameter > 0 and len(m.faces) > 0
    finally:
        shutil.rmtree(folder)


@settings(max_examples=40, **SETTINGS)
@given(lines=obj_lines, noise=st.binary(max_size=60))
def test_random_obj_files(lines, noise):
    from refpose_cv.mesh import load_mesh

    folder = _scratch()
    try:
        p = folder / "obj.obj"
        p.write_bytes("\n".join(lines).encode() + b"\n" + noise)
        m = _expect_named(lambda: load_mesh(p, argname="mesh"), "mesh")
        if m is not None:
            assert np.all(np.isfinite(m.vertices)) and len(m.faces) > 0
    finally:
        shutil.rmtree(folder)


# -- JSON files: camera.json, scene_gt.json, CNOS detections --------------------------------------

@pytest.fixture(scope="module")
def bop_copy(tmp_path_factory):
    from refpose_cv.samples import demo_dataset_dir

    root = tmp_path_factory.mktemp("bop") / "ds"
    shutil.copytree(demo_dataset_dir(), root)
    return root


camera_json = st.one_of(
    json_values,
    st.fixed_dictionaries({k: numberish for k in ("fx", "fy", "cx", "cy", "width", "height")},
                          optional={"depth_scale": numberish}),
)


@settings(max_examples=50, **SETTINGS)
@given(cam=camera_json)
def test_random_camera_json(bop_copy, cam):
    from refpose_cv.bop.dataset import read_bop_dataset

    (bop_copy / "camera.json").write_text(json.dumps(cam))
    ds = _expect_named(lambda: read_bop_dataset(bop_copy), "camera.json")
    if ds is not None:
        assert ds.camera.K.shape == (3, 3) and np.all(np.isfinite(ds.camera.K))


gt_entry = st.fixed_dictionaries({"obj_id": numberish,
                                  "cam_R_m2c": st.one_of(numberish, st.lists(numberish, min_size=9, max_size=9)),
                                  "cam_t_m2c": st.one_of(numberish, st.lists(numberish, min_size=3, max_size=3))})


@settings(max_examples=50, **SETTINGS)
@given(gt=st.one_of(json_values, st.dictionaries(st.sampled_from(["0", "1", "x"]),
                                                 st.one_of(json_values, st.lists(gt_entry, max_size=3)), max_size=3)))
def test_random_scene_gt_json(bop_copy, gt):
    from refpose_cv.bop.dataset import read_bop_dataset

    shutil.copy(_demo() / "camera.json", bop_copy / "camera.json")
    scene_dir = bop_copy / "test" / "000000"
    info = scene_dir / "scene_gt_info.json"
    info.unlink(missing_ok=True)  # scene_gt.json alone (the info file must agree with it otherwise)
    (scene_dir / "scene_gt.json").write_text(json.dumps(gt))
    ds = read_bop_dataset(bop_copy)
    scene = _expect_named(lambda: ds.load_scene(0), "scene_gt.json", "scene_camera.json")
    if scene is not None:
        for image in scene.images.values():
            for g in image.gt:
                assert g.R.shape == (3, 3) and g.t.shape == (3,) and isinstance(g.obj_id, int)


def _demo() -> Path:
    from refpose_cv.samples import demo_dataset_dir

    return demo_dataset_dir()


cnos_entry = st.fixed_dictionaries(
    {"scene_id": numberish, "image_id": numberish, "category_id": numberish,
     "bbox": st.one_of(numberish, st.lists(numberish, min_size=4, max_size=4))},
    optional={"score": numberish, "segmentation": json_values, "time": numberish},
)


@settings(max_examples=60, **SETTINGS)
@given(dets=st.one_of(json_values, st.lists(st.one_of(cnos_entry, json_values), max_size=4)))
def test_random_cnos_detections(dets):
    from refpose_cv.bop.detections import read_cnos_detections

    folder = _scratch()
    try:
        p = folder / "cnos.json"
        p.write_text(json.dumps(dets))
        out = _expect_named(lambda: read_cnos_detections(p), "cnos.json", "detections")
        if out is not None:
            for (scene_id, im_id), ds in out.items():
                assert isinstance(scene_id, int) and isinstance(im_id, int)
                for d in ds:
                    assert d.bbox.shape == (4,)
                    _expect_named(d.get_mask, "segmentation")
    finally:
        shutil.rmtree(folder)


# -- validate_query: random K, boxes and masks ------------------------------------------------------

K_values = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=9, max_size=9),
    st.lists(st.lists(st.floats(-1e8, 1e8), min_size=3, max_size=3), min_size=3, max_size=3),
    st.builds(lambda f, cx, cy: [[f, 0, cx], [0, f, cy], [0, 0, 1]], st.floats(-10, 1e9), st.floats(-100, 200),
              st.floats(-100, 200)),
    json_values,
)
box_values = st.one_of(st.lists(st.floats(-500, 500, allow_nan=False), min_size=4, max_size=4),
                       st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5), json_values)
mask_kinds = st.sampled_from(["none", "bool", "float_nan", "uint8", "wrong_shape", "empty", "strings"])


def _mask(kind, rng, shape):
    if kind == "none":
        return None
    if kind == "wrong_shape":
        return np.ones((shape[0] + 1, shape[1]), bool)
    if kind == "empty":
        return np.zeros(shape, bool)
    if kind == "strings":
        return np.full(shape, "a")
    m = rng.random(shape) > 0.7
    if kind == "uint8":
        return m.astype(np.uint8) * 255
    if kind == "float_nan":
        f = m.astype(np.float32)
        f[0, 0] = np.nan if rng.random() < 0.5 else 1.0
        return f
    return m


@settings(max_examples=150, **SETTINGS)
@given(K=K_values, bbox=box_values, mask_kind=mask_kinds, seed=st.integers(0, 2**16),
       hw=st.tuples(st.integers(1, 80), st.integers(1, 80)))
def test_random_queries_into_validate_query(K, bbox, mask_kind, seed, hw):
    from refpose_cv.estimator import validate_query

    rng = np.random.default_rng(seed)
    image = rng.integers(0, 255, (*hw, 3), dtype=np.uint8)
    mask = _mask(mask_kind, rng, hw)
    out = _expect_named(lambda: validate_query(image, K, bbox, mask), "image_bgr", "K", "bbox", "mask")
    if out is not None:
        img, K2, b, m = out
        assert img.shape[2] == 3 and K2.shape == (3, 3) and np.all(np.isfinite(K2)) and K2[0, 0] > 0
        assert b.shape == (4,) and np.all(np.isfinite(b)) and b[2] >= 2 and b[3] >= 2
        assert m is None or (m.dtype == bool and m.any())
