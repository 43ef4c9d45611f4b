"""Issue 8, items 3-5: no absurd success, degenerate inputs, constructor validation, damaged images."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import CameraError, DetectionError, ImageError, InputError, InputTypeError, MeshError
from refpose_cv.estimator import validate_query
from refpose_cv.geometry import validate_K
from refpose_cv.inputs import read_image
from refpose_cv.plausibility import box_distance_mm, pose_implausibility

from helpers import synthetic_query

K0 = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])


def _image(h=480, w=640):
    return np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)


# -- 3. plausibility of the final pose -----------------------------------------------------------

@pytest.fixture(scope="module")
def truth(renderer, box_mesh):
    """A rendered query: (K, box, true cam_from_obj)."""
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(3))
    return K, bbox_from_mask(mask), T


def test_the_true_pose_is_plausible(renderer, box_mesh, truth):
    K, bbox, T = truth
    assert pose_implausibility(T, K, bbox, box_mesh, renderer) == ""


@pytest.mark.parametrize("change, words", [
    (lambda T: T.__setitem__((0, 3), np.nan), "not finite"),
    (lambda T: T.__setitem__((2, 3), -T[2, 3]), "behind the camera"),
    (lambda T: T.__setitem__((2, 3), 0.0), "behind the camera"),
    (lambda T: T.__setitem__((2, 3), T[2, 3] * 500.0), "outside"),
    (lambda T: T.__setitem__((2, 3), T[2, 3] / 50.0), "outside"),
    (lambda T: T.__setitem__((0, 3), T[0, 3] + 0.6 * T[2, 3]), "does not overlap"),
])
def test_absurd_poses_are_failures_with_a_reason(renderer, box_mesh, truth, change, words):
    K, bbox, T = truth
    T = T.copy()
    change(T)
    assert words in pose_implausibility(T, K, bbox, box_mesh, renderer)


def test_box_distance_is_focal_times_diameter_over_box_side():
    assert box_distance_mm([0, 0, 60, 30], K0, 120.0) == pytest.approx(600.0 * 120.0 / 60.0)


def test_estimate_runs_the_plausibility_check(renderer, box_mesh, truth, tmp_path):
    """A successful estimate passes the same check it is gated by."""
    img, K, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(3))
    est = PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path,
                        config=EstimatorConfig(n_templates=32, hypotheses=1, refine_iterations=1))
    res = est.estimate(img, K, bbox=bbox_from_mask(mask), mask=mask)
    assert res.success, res.reason
    assert pose_implausibility(res.cam_from_obj, K, bbox_from_mask(mask), box_mesh, renderer) == ""


# -- 3. degenerate inputs ----------------------------------------------------------------------

@pytest.mark.parametrize("f", [1e-4, 0.1, 1e11])
def test_focal_length_outside_1e_3_to_1e7_image_sizes_is_rejected(f):
    K = K0.copy()
    K[0, 0] = f
    with pytest.raises(CameraError, match="fx"):
        validate_K(K, image_size=(480, 640))
    with pytest.raises(CameraError, match="implausible"):
        validate_query(_image(), K, [100, 100, 50, 50], None)


def test_plausible_focal_lengths_pass():
    for f in (1.0, 600.0, 5e6):
        K = K0.copy()
        K[0, 0] = K[1, 1] = f
        validate_K(K, image_size=(480, 640))


def test_box_far_larger_than_the_image_is_rejected():
    with pytest.raises(DetectionError, match="over 4 x"):
        validate_query(_image(), K0, [0, 0, 640 * 5, 100], None)
    with pytest.raises(DetectionError, match="bbox"):
        validate_query(_image(), K0, [-1000, -1000, 100, 480 * 4.5], None)
    # Up to 4x the image is accepted (an object close to the camera, mostly outside the image).
    validate_query(_image(), K0, [-600, -400, 2000, 1500], None)


def test_mask_entirely_outside_its_box_is_rejected():
    mask = np.zeros((480, 640), bool)
    mask[400:450, 500:600] = True
    with pytest.raises(DetectionError, match="no pixel of the mask lies inside bbox"):
        validate_query(_image(), K0, [10, 10, 100, 100], mask)
    validate_query(_image(), K0, [450, 380, 100, 100], mask)  # overlapping: fine


def test_nan_in_a_float_mask_is_an_error():
    mask = np.zeros((480, 640), np.float32)
    mask[100:200, 100:200] = 1.0
    mask[150, 150] = np.nan
    with pytest.raises(DetectionError, match="mask: contains NaN"):
        validate_query(_image(), K0, None, mask)


def test_non_numeric_mask_is_a_type_error():
    with pytest.raises(InputTypeError, match="mask"):
        validate_query(_image(), K0, [10, 10, 50, 50], np.full((480, 640), "x"))


# -- 4. constructor validation -------------------------------------------------------------------

@pytest.mark.parametrize("meshes", [None, 123, 4.5, object()])
def test_estimator_rejects_non_mesh_arguments_at_construction(meshes, renderer):
    with pytest.raises(InputTypeError, match="meshes: expected a Mesh, a mesh file path or a dict"):
        PoseEstimator(meshes, renderer=renderer)


def test_a_list_of_paths_is_refused_with_the_dict_spelling(renderer, tmp_path):
    p = tmp_path / "a.ply"
    p.write_text("ply\n")
    with pytest.raises(InputTypeError, match=r"dict\(enumerate\(paths, 1\)\)"):
        PoseEstimator([p, p], renderer=renderer)


def test_mesh_units_are_checked_at_construction(renderer, box_mesh):
    with pytest.raises(InputError, match="mesh_units"):
        PoseEstimator(box_mesh, renderer=renderer, mesh_units="inch")


def test_dict_values_are_checked_at_construction(renderer, tmp_path):
    with pytest.raises(InputTypeError, match=r"meshes\[7\]"):
        PoseEstimator({7: 3.0}, renderer=renderer)
    with pytest.raises(MeshError, match="not found"):
        PoseEstimator({7: tmp_path / "missing.ply"}, renderer=renderer)
    with pytest.raises(InputError, match="empty dict"):
        PoseEstimator({}, renderer=renderer)


def test_unsupported_mesh_extension_lists_the_supported_ones(renderer, tmp_path):
    p = tmp_path / "cloud.xyz"
    p.write_text("0 0 0\n1 1 1\n")
    with pytest.raises(MeshError, match=r"unsupported mesh file extension '\.xyz'.*\.ply, \.obj"):
        PoseEstimator(p, renderer=renderer)


@pytest.mark.parametrize("field, value", [
    ("n_templates", 8.7), ("n_templates", True), ("k", "4"), ("seed", 1.5), ("hypotheses", None),
    ("crop_enlarge", float("nan")), ("fb_threshold_px", float("inf")), ("converge_deg", -float("inf")),
    ("contour_weight", True), ("crop_size", 4097), ("crop_size", 100000), ("crop_size", 8),
    ("pnp_reproj_px", 0.0), ("reference_background", "white"),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(InputError, match=f"^{field}:"):
        EstimatorConfig(**{field: value})


def test_config_accepts_numpy_integers_and_ints_for_floats():
    c = EstimatorConfig(n_templates=np.int64(64), crop_enlarge=2, crop_size=4096)
    assert c.n_templates == 64 and c.crop_enlarge == 2


def _triangle_obj(folder, mtl_line):
    p = folder / "tri.obj"
    p.write_text(f"{mtl_line}\nusemtl m\nv 0 0 0\nv 30 0 0\nv 0 30 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    return p


def test_missing_mtl_is_a_warning_naming_the_file(tmp_path, caplog):
    from refpose_cv.mesh import load_mesh

    p = _triangle_obj(tmp_path, "mtllib gone.mtl")
    with caplog.at_level(logging.WARNING, logger="refpose_cv.mesh"):
        m = load_mesh(p)
    assert m.diameter > 0
    assert any("gone.mtl" in r.getMessage() and "missing" in r.getMessage() for r in caplog.records)


def test_missing_texture_is_a_warning_naming_the_file(tmp_path, caplog):
    from refpose_cv.mesh import load_mesh

    (tmp_path / "tri.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd -s 1 1 1 skin.png\n")
    p = _triangle_obj(tmp_path, "mtllib tri.mtl")
    with caplog.at_level(logging.WARNING, logger="refpose_cv.mesh"):
        load_mesh(p)
    assert any(r.getMessage().endswith(f"{tmp_path / 'skin.png'} is missing; the mesh is rendered without it")
               for r in caplog.records)


def test_missing_ply_texture_file_is_a_warning(tmp_path, caplog):
    from refpose_cv.mesh import load_mesh

    p = tmp_path / "t.ply"
    p.write_text("ply\nformat ascii 1.0\ncomment TextureFile absent.png\nelement vertex 3\nproperty float x\n"
                 "property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0\n30 0 0\n0 30 0\n3 0 1 2\n")
    with caplog.at_level(logging.WARNING, logger="refpose_cv.mesh"):
        load_mesh(p)
    assert any("absent.png" in r.getMessage() for r in caplog.records)


# -- 5. damaged image files ----------------------------------------------------------------------

def _photo():
    from skimage import data

    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)


@pytest.mark.parametrize("ext", [".png", ".jpg"])
@pytest.mark.parametrize("keep", [0.3, 0.7, 0.98])
def test_truncated_images_are_reported_as_damaged(tmp_path, ext, keep):
    ok, buf = cv2.imencode(ext, _photo())
    data = buf.tobytes()
    p = tmp_path / f"cut{ext}"
    p.write_bytes(data[: int(len(data) * keep)])
    assert cv2.imread(str(p)) is not None or ext == ".png"  # OpenCV alone often decodes the stump
    with pytest.raises(ImageError, match="damaged"):
        read_image(p)


def test_corrupt_png_chunk_is_reported(tmp_path):
    ok, buf = cv2.imencode(".png", _photo())
    data = bytearray(buf.tobytes())
    data[len(data) // 2] ^= 0xFF
    p = tmp_path / "flip.png"
    p.write_bytes(bytes(data))
    with pytest.raises(ImageError, match="CRC"):
        read_image(p)


def test_whole_images_read_as_before(tmp_path):
    img = _photo()
    for ext in (".png", ".jpg", ".bmp"):
        ok, buf = cv2.imencode(ext, img)
        p = tmp_path / f"whole{ext}"
        p.write_bytes(buf.tobytes() + (b"trailer" if ext == ".jpg" else b""))
        out = read_image(p)
        assert out.shape == img.shape and out.dtype == np.uint8


def test_empty_file_is_reported(tmp_path):
    p = tmp_path / "zero.png"
    p.write_bytes(b"")
    with pytest.raises(ImageError, match="empty"):
        read_image(p)


def test_bop_loader_uses_the_checked_reader(tmp_path):
    """A truncated rgb file of a BOP scene is reported as damaged by ``BopImage.load_rgb``."""
    import shutil

    from refpose_cv.bop.dataset import read_bop_dataset
    from refpose_cv.samples import demo_dataset_dir

    root = tmp_path / "ds"
    shutil.copytree(demo_dataset_dir(), root)
    ds = read_bop_dataset(root)
    scene = ds.load_scene(ds.scene_ids[0])
    image = next(iter(scene.images.values()))
    data = image.rgb_path.read_bytes()
    image.rgb_path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError, match="damaged"):
        image.load_rgb()
