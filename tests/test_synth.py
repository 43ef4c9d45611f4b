"""Round-trip and sanity tests of the synthetic BOP dataset generator (refpose_cv.synth, ``refpose synth``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from refpose_cv.errors import InputError, MeshError
from refpose_cv.geometry import make_pose
from refpose_cv.mesh import load_mesh
from refpose_cv.render import Renderer
from refpose_cv.synth import (
    SHAPES,
    SynthConfig,
    apply_sensor_effects,
    generate_dataset,
    load_mesh_objects,
    load_photos,
    procedural_object,
    procedural_texture,
    random_background,
    random_rotation,
)
from refpose_cv.synth.backgrounds import TEXTURE_KINDS

SIZE = (240, 320)  # (height, width)
N_IMAGES = 3
PER_IMAGE = 3


def _objects(tmp_dir: Path, seed: int = 5) -> list:
    """A small object set: textured cylinder, uniform (symmetric) box, a mesh file (metres), colour-field blob."""
    import trimesh

    rng = np.random.default_rng(seed)
    path = tmp_dir / "capsule_m.ply"
    if not path.exists():
        trimesh.creation.capsule(height=0.08, radius=0.03).export(path)
    return [
        procedural_object(rng, shape="cylinder", appearance="texture", texture_size=128, diameter_range=(80, 150)),
        procedural_object(rng, shape="box", appearance="uniform", diameter_range=(80, 150)),
        *load_mesh_objects([path], units="m", diameter_range=(80.0, 120.0), rng=rng),
        procedural_object(rng, shape="blob", appearance="field", diameter_range=(80, 150)),
    ]


def _config(**kw) -> SynthConfig:
    base = dict(width=SIZE[1], height=SIZE[0], images_per_scene=N_IMAGES, n_scenes=1, objects_per_image=PER_IMAGE,
                distractors=1)
    base.update(kw)
    return SynthConfig(**base)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("synth")
    objects = _objects(tmp)
    summary = generate_dataset(tmp / "ds", objects, _config(), 123)
    return tmp / "ds", objects, summary


def _read_json(path):
    with open(path) as f:
        return json.load(f)


def _gt_iter(root: Path):
    """(scene_dir, im_id, gt_id, gt, info, K, depth_scale) of every annotated instance."""
    for scene in sorted((root / "test").iterdir()):
        gts, infos, cams = (_read_json(scene / f"{n}.json") for n in ("scene_gt", "scene_gt_info", "scene_camera"))
        for key in gts:
            K = np.array(cams[key]["cam_K"]).reshape(3, 3)
            for gt_id, (gt, info) in enumerate(zip(gts[key], infos[key])):
                yield scene, int(key), gt_id, gt, info, K, cams[key]["depth_scale"]


def _pose(gt) -> np.ndarray:
    return make_pose(np.array(gt["cam_R_m2c"]).reshape(3, 3), gt["cam_t_m2c"])


def _read_mask(scene, folder, im_id, gt_id) -> np.ndarray:
    m = cv2.imread(str(scene / folder / f"{im_id:06d}_{gt_id:06d}.png"), cv2.IMREAD_UNCHANGED)
    assert m is not None and m.dtype == np.uint8 and m.ndim == 2
    assert set(np.unique(m)) <= {0, 255}
    return m > 0


# -- layout and fields -----------------------------------------------------------------------------------


def test_layout_file_names(dataset):
    root, objects, summary = dataset
    assert summary.n_images == N_IMAGES and summary.n_instances == N_IMAGES * PER_IMAGE
    assert summary.n_objects == len(objects)
    assert (root / "camera.json").is_file() and (root / "test_targets_bop19.json").is_file()
    models = root / "models"
    assert sorted(p.name for p in models.glob("*.ply")) == [f"obj_{i:06d}.ply" for i in range(1, len(objects) + 1)]
    assert (models / "obj_000001.png").is_file()  # the textured cylinder's texture, beside its PLY
    header = (models / "obj_000001.ply").read_bytes()[:600].decode("ascii", "replace")
    assert "comment TextureFile obj_000001.png" in header
    scene = root / "test" / "000000"
    for name in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"):
        assert (scene / name).is_file()
    for folder in ("rgb", "depth"):
        assert sorted(p.name for p in (scene / folder).iterdir()) == [f"{i:06d}.png" for i in range(N_IMAGES)]
    expected = [f"{i:06d}_{g:06d}.png" for i in range(N_IMAGES) for g in range(PER_IMAGE)]
    for folder in ("mask", "mask_visib"):
        assert sorted(p.name for p in (scene / folder).iterdir()) == expected
    assert not list(root.rglob(".*tmp*"))  # atomic writes leave no temporary files
    rgb = cv2.imread(str(scene / "rgb" / "000000.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(scene / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == SIZE + (3,) and rgb.dtype == np.uint8
    assert depth.shape == SIZE and depth.dtype == np.uint16


def test_json_fields(dataset):
    root, objects, _ = dataset
    cam = _read_json(root / "camera.json")
    assert set(cam) == {"cx", "cy", "fx", "fy", "width", "height", "depth_scale"}
    assert (cam["width"], cam["height"], cam["depth_scale"]) == (SIZE[1], SIZE[0], 0.1)
    assert 500 <= cam["fx"] <= 700
    for scene, im_id, gt_id, gt, info, K, depth_scale in _gt_iter(root):
        assert set(gt) == {"cam_R_m2c", "cam_t_m2c", "obj_id"}
        assert 1 <= gt["obj_id"] <= len(objects)
        R = np.array(gt["cam_R_m2c"]).reshape(3, 3)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0 and gt["cam_t_m2c"][2] > 0
        assert set(info) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                             "visib_fract"}
        assert all(isinstance(v, int) for v in info["bbox_obj"] + info["bbox_visib"])
        assert depth_scale == 0.1
        assert K[0, 0] > 0 and abs(K[0, 2] - (SIZE[1] - 1) / 2) < 0.05 * SIZE[1] and K[2].tolist() == [0, 0, 1]


def test_models_info(dataset):
    root, objects, _ = dataset
    info = _read_json(root / "models" / "models_info.json")
    assert sorted(info, key=int) == [str(i) for i in range(1, len(objects) + 1)]
    for k, obj in enumerate(objects):
        rec = info[str(k + 1)]
        assert rec["diameter"] == pytest.approx(obj.mesh.diameter, rel=1e-6)
        np.testing.assert_allclose([rec["min_x"], rec["min_y"], rec["min_z"]], obj.mesh.bbox_min, atol=1e-4)
        np.testing.assert_allclose([rec["size_x"], rec["size_y"], rec["size_z"]], obj.mesh.bbox_max - obj.mesh.bbox_min,
                                   atol=1e-4)
        # Origin at the 3D box centre (BOP's model convention).
        np.testing.assert_allclose(obj.mesh.center, 0.0, atol=1e-3 * obj.mesh.diameter)
    # Textured cylinder, file mesh, colour-field blob: no symmetry declared.
    for k in (1, 3, 4):
        assert "symmetries_discrete" not in info[str(k)] and "symmetries_continuous" not in info[str(k)]
    # The uniform box: its 180-degree turns (4x4 row-major, mm) map its vertices onto the box.
    sym = info["2"]["symmetries_discrete"]
    assert len(sym) >= 3 and all(len(s) == 16 for s in sym)
    v = objects[1].mesh.vertices.astype(np.float64)
    for s in sym:
        T = np.array(s).reshape(4, 4)
        w = v @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(w.min(axis=0), v.min(axis=0), atol=1e-3)
        np.testing.assert_allclose(w.max(axis=0), v.max(axis=0), atol=1e-3)


def test_symmetries_of_uniform_revolution_shapes():
    cyl = procedural_object(np.random.default_rng(0), shape="cylinder", appearance="uniform")
    assert [s.axis for s in cyl.symmetries_continuous] == [(0.0, 0.0, 1.0)]
    assert len(cyl.symmetries_discrete) == 1  # the end-over-end flip
    cone = procedural_object(np.random.default_rng(0), shape="cone", appearance="uniform")
    assert len(cone.symmetries_continuous) == 1 and not cone.symmetries_discrete
    textured = procedural_object(np.random.default_rng(0), shape="cylinder", appearance="texture", texture_size=64)
    assert not textured.symmetries_continuous and not textured.symmetries_discrete


def test_models_read_back_with_texture_and_colours(dataset):
    root, objects, _ = dataset
    for k, obj in enumerate(objects):
        m = load_mesh(root / "models" / f"obj_{k + 1:06d}.ply")
        np.testing.assert_array_equal(m.vertices, obj.mesh.vertices)
        np.testing.assert_array_equal(m.faces, obj.mesh.faces)
        assert m.is_textured == obj.mesh.is_textured
        if obj.mesh.is_textured:
            np.testing.assert_array_equal(m.texture, obj.mesh.texture)
            np.testing.assert_allclose(m.uv, obj.mesh.uv, atol=1e-6)
        else:
            assert m.vertex_colors is not None
            np.testing.assert_allclose(m.vertex_colors, obj.mesh.vertex_colors, atol=1e-6)


# -- annotations agree with the renderer -----------------------------------------------------------------


def test_masks_and_depth_agree_with_renderer(dataset):
    root, objects, _ = dataset
    meshes = {k + 1: load_mesh(root / "models" / f"obj_{k + 1:06d}.ply") for k in range(len(objects))}
    union = {}
    with Renderer() as renderer:
        for scene, im_id, gt_id, gt, info, K, depth_scale in _gt_iter(root):
            mask = _read_mask(scene, "mask", im_id, gt_id)
            visib = _read_mask(scene, "mask_visib", im_id, gt_id)
            depth = cv2.imread(str(scene / "depth" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED) * depth_scale
            out = renderer.render(meshes[gt["obj_id"]], _pose(gt), K, SIZE, color=False)
            assert np.count_nonzero(out.mask != mask) <= 3
            assert not np.any(visib & ~mask)
            # The visible part is where this object is the nearest surface: the depth png holds its depth.
            err = np.abs(depth[visib] - out.depth[visib])
            assert err.size == 0 or err.max() <= depth_scale / 2 + 1e-3
            # Where it is hidden, something nearer is there.
            hidden = mask & ~visib & out.mask
            assert np.all(depth[hidden] <= out.depth[hidden] + depth_scale)
            union.setdefault((scene, im_id), []).append(visib)
    for (scene, im_id), masks in union.items():
        depth = cv2.imread(str(scene / "depth" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
        stack = np.stack(masks)
        assert stack.sum(axis=0).max() <= 1  # a pixel is visible for one instance at most
        assert np.all(depth[stack.any(axis=0)] > 0)


def test_gt_info_consistent_with_masks(dataset):
    root, _, _ = dataset
    for scene, im_id, gt_id, gt, info, K, depth_scale in _gt_iter(root):
        mask = _read_mask(scene, "mask", im_id, gt_id)
        visib = _read_mask(scene, "mask_visib", im_id, gt_id)
        depth = cv2.imread(str(scene / "depth" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert info["px_count_all"] == mask.sum() > 0
        assert info["px_count_visib"] == visib.sum()
        assert info["px_count_valid"] == np.count_nonzero(depth[mask])
        assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])
        ys, xs = np.nonzero(visib)
        if len(xs):
            assert info["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
        else:
            assert info["bbox_visib"] == [-1, -1, -1, -1]
        x, y, w, h = info["bbox_obj"]
        ys, xs = np.nonzero(mask)
        assert x <= xs.min() and y <= ys.min() and x + w >= xs.max() and y + h >= ys.max()


def test_projected_vertices_inside_bbox_obj(dataset):
    root, objects, _ = dataset
    for scene, im_id, gt_id, gt, info, K, depth_scale in _gt_iter(root):
        v = objects[gt["obj_id"] - 1].mesh.vertices.astype(np.float64)
        rvec, _ = cv2.Rodrigues(np.array(gt["cam_R_m2c"]).reshape(3, 3))
        uv, _ = cv2.projectPoints(v, rvec, np.array(gt["cam_t_m2c"]), K, None)
        uv = uv.reshape(-1, 2)
        x, y, w, h = info["bbox_obj"]
        assert uv[:, 0].min() >= x - 1 and uv[:, 0].max() <= x + w + 1
        assert uv[:, 1].min() >= y - 1 and uv[:, 1].max() <= y + h + 1
        # ... and the box is tight around them.
        assert uv[:, 0].min() <= x + 1 and uv[:, 0].max() >= x + w - 1


def test_bbox_obj_of_truncated_object_extends_past_the_image():
    from refpose_cv.synth.scene import _bbox_obj

    obj = procedural_object(np.random.default_rng(1), shape="box", appearance="uniform", diameter_range=(100, 100))
    K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    pose = make_pose(np.eye(3), [0.0, -60.0, 400.0])  # centre near the top edge
    with Renderer() as r:
        out = r.render(obj.mesh, pose, K, SIZE, color=False)
        x, y, w, h = _bbox_obj(r, obj.mesh, pose, K, SIZE, out.mask)
    uv = cv2.projectPoints(obj.mesh.vertices.astype(np.float64), np.zeros(3), pose[:3, 3], K, None)[0].reshape(-1, 2)
    assert out.mask[0].any() and y < 0
    assert abs(y - uv[:, 1].min()) <= 1 and abs(y + h - uv[:, 1].max()) <= 1


def test_test_targets_match_visibility(dataset):
    root, _, summary = dataset
    targets = _read_json(root / "test_targets_bop19.json")
    expected = {}
    for scene, im_id, gt_id, gt, info, K, depth_scale in _gt_iter(root):
        if info["visib_fract"] >= 0.1:
            key = (int(scene.name), im_id, gt["obj_id"])
            expected[key] = expected.get(key, 0) + 1
    got = {(t["scene_id"], t["im_id"], t["obj_id"]): t["inst_count"] for t in targets}
    assert all(set(t) == {"scene_id", "im_id", "obj_id", "inst_count"} for t in targets)
    assert got == expected and summary.n_targets == sum(expected.values())


def test_reads_back_with_the_project_bop_reader(dataset):
    from refpose_cv.bop import read_bop_dataset
    from refpose_cv.bop.dataset import read_targets, targets_from_gt

    root, objects, summary = dataset
    ds = read_bop_dataset(root, "test")
    assert (ds.camera.width, ds.camera.height) == (SIZE[1], SIZE[0])
    assert sorted(ds.models_info) == list(range(1, len(objects) + 1))
    assert ds.models_info[2].is_symmetric and not ds.models_info[1].is_symmetric
    n = 0
    for scene in ds.iter_scenes():
        for im_id, im in scene.images.items():
            assert im.load_rgb().shape == SIZE + (3,)
            for g in im.gt:
                assert im.load_mask_visib(g.gt_id).shape == SIZE
                n += 1
    assert n == summary.n_instances
    assert read_targets(root / "test_targets_bop19.json") == targets_from_gt(ds)


# -- determinism ---------------------------------------------------------------------------------------


def test_same_seed_identical_files(dataset, tmp_path):
    root, _, _ = dataset
    objects = _objects(tmp_path)  # rebuilt from the same seed
    generate_dataset(tmp_path / "again", objects, _config(), 123)
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    again = sorted(p.relative_to(tmp_path / "again") for p in (tmp_path / "again").rglob("*") if p.is_file())
    assert files == again
    for rel in files:
        assert (root / rel).read_bytes() == (tmp_path / "again" / rel).read_bytes(), rel


def test_other_seed_other_images(dataset, tmp_path):
    root, objects, _ = dataset
    generate_dataset(tmp_path / "other", objects, _config(images_per_scene=1, distractors=0), 124)
    a = (root / "test" / "000000" / "rgb" / "000000.png").read_bytes()
    assert a != (tmp_path / "other" / "test" / "000000" / "rgb" / "000000.png").read_bytes()


def test_procedural_shapes_reproducible_and_sized():
    for shape in SHAPES:
        a = procedural_object(np.random.default_rng(7), shape=shape, texture_size=64, diameter_range=(50, 60))
        b = procedural_object(np.random.default_rng(7), shape=shape, texture_size=64, diameter_range=(50, 60))
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
        assert a.mesh.content_hash == b.mesh.content_hash
        assert 45 <= a.mesh.diameter <= 66, shape
        np.testing.assert_allclose(a.mesh.center, 0.0, atol=1e-3 * a.mesh.diameter)
        assert len(np.unique(a.mesh.faces)) == len(a.mesh.vertices)  # no unused vertices
    with pytest.raises(InputError, match="shape"):
        procedural_object(0, shape="teapot")


# -- building blocks -------------------------------------------------------------------------------------


def test_backgrounds_and_textures():
    rng = np.random.default_rng(0)
    for kind in TEXTURE_KINDS:
        t = procedural_texture((40, 60), rng, kind=kind)
        assert t.shape == (40, 60, 3) and t.dtype == np.uint8 and t.std() > 0
    photos = load_photos(("astronaut", "camera", "no_such_image"))
    assert len(photos) == 2 and all(p.ndim == 3 and p.shape[2] == 3 and p.dtype == np.uint8 for p in photos)
    bg = random_background((50, 70), rng, photos=photos, photo_prob=1.0)
    assert bg.shape == (50, 70, 3) and bg.dtype == np.uint8
    a = procedural_texture((32, 32), np.random.default_rng(3))
    np.testing.assert_array_equal(a, procedural_texture((32, 32), np.random.default_rng(3)))
    with pytest.raises(InputError, match="kind"):
        procedural_texture((8, 8), rng, kind="plaid")


def test_random_rotation_uniform():
    rng = np.random.default_rng(0)
    Rs = np.array([random_rotation(rng) for _ in range(3000)])
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", Rs, Rs), np.broadcast_to(np.eye(3), Rs.shape), atol=1e-9)
    assert np.all(np.linalg.det(Rs) > 0)
    np.testing.assert_allclose(Rs.mean(axis=0), 0.0, atol=0.05)  # E[R] = 0 under the Haar measure


def test_sensor_effects_shape_and_determinism():
    img = np.full((30, 40, 3), 128, np.uint8)
    cfg = SynthConfig(blur_prob=1.0, noise_sigma=(3.0, 3.0))
    a = apply_sensor_effects(img, cfg, 1)
    assert a.shape == img.shape and a.dtype == np.uint8 and a.std() > 0
    np.testing.assert_array_equal(a, apply_sensor_effects(img, cfg, 1))


def test_config_and_input_errors(tmp_path):
    with pytest.raises(InputError, match="width"):
        SynthConfig(width=0)
    with pytest.raises(InputError, match="size_fraction"):
        SynthConfig(size_fraction=(0.5, 0.1))
    with pytest.raises(InputError, match="split"):
        SynthConfig(split="../x")
    with pytest.raises(InputError, match="objects"):
        generate_dataset(tmp_path / "none", [], _config())
    with pytest.raises(MeshError, match="not found"):
        load_mesh_objects([tmp_path / "missing.ply"])
    with pytest.raises(InputError, match="diameter_range"):
        load_mesh_objects([], diameter_range=(10, 1))


def test_existing_dataset_needs_overwrite(tmp_path):
    obj = procedural_object(0, shape="box", appearance="uniform")
    cfg = _config(images_per_scene=1, objects_per_image=1, distractors=0, photo_background_prob=0.0)
    generate_dataset(tmp_path / "d", [obj.mesh], cfg, 0)  # a bare Mesh is accepted too
    from refpose_cv.errors import DatasetError

    with pytest.raises(DatasetError, match="already"):
        generate_dataset(tmp_path / "d", [obj], cfg, 0)
    generate_dataset(tmp_path / "d", [obj], cfg, 0, overwrite=True)


def test_pybullet_sources(monkeypatch):
    from refpose_cv.synth import pybullet_mesh_paths

    monkeypatch.setitem(sys.modules, "pybullet_data", None)  # as if pybullet were not installed
    with pytest.raises(InputError, match="pybullet is not installed"):
        pybullet_mesh_paths()
    monkeypatch.undo()
    pytest.importorskip("pybullet_data")
    objs = pybullet_mesh_paths("objects")
    assert any(p.endswith("duck.obj") for p in objs) and all(Path(p).is_file() for p in objs)
    assert len(pybullet_mesh_paths("random_urdfs")) >= 100


# -- command line --------------------------------------------------------------------------------------


def test_cli_synth(tmp_path):
    from click.testing import CliRunner

    from cli.main import cli

    runner = CliRunner()
    out = tmp_path / "cli_ds"
    args = ["synth", str(out), "--procedural", "2", "--images", "2", "--width", "160", "--height", "120",
            "--objects-per-image", "2", "--seed", "1"]
    res = runner.invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert "wrote 2 images" in res.output
    assert len(list((out / "test" / "000000" / "rgb").glob("*.png"))) == 2
    assert _read_json(out / "camera.json")["width"] == 160

    res = runner.invoke(cli, args)  # the folder now holds a dataset
    assert res.exit_code == 2 and "--overwrite" in res.output
    assert runner.invoke(cli, args + ["--overwrite"]).exit_code == 0

    res = runner.invoke(cli, ["synth", str(tmp_path / "x")])
    assert res.exit_code == 2 and "no objects" in res.output
    res = runner.invoke(cli, ["synth", str(tmp_path / "x"), "--meshes", str(tmp_path / "nope.ply")])
    assert res.exit_code == 2 and "--meshes" in res.output
    res = runner.invoke(cli, ["synth", str(tmp_path / "x"), "--procedural", "1", "--diameter-range", "50", "10"])
    assert res.exit_code == 2 and "--diameter-range" in res.output
    res = runner.invoke(cli, ["synth", str(tmp_path / "x"), "--procedural", "1", "--width", "4"])
    assert res.exit_code == 2 and "--width" in res.output
    bad = tmp_path / "bad.ply"
    bad.write_text("not a mesh")
    res = runner.invoke(cli, ["synth", str(tmp_path / "x"), "--meshes", str(bad)])
    assert res.exit_code == 2 and "--meshes" in res.output
