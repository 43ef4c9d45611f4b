import cv2
import numpy as np
import pytest

from refpose_cv.errors import MeshError
from refpose_cv.geometry import make_pose, rvec_tvec_from_pose
from refpose_cv.mesh import load_mesh, mesh_from_arrays
from refpose_cv.render import gl_clip_from_cv_cam

from helpers import SHARED, random_rotation


def _pose(seed):
    rng = np.random.default_rng(seed)
    return make_pose(random_rotation(rng), [rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(300, 600)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_render_agrees_with_projectPoints(renderer, box_mesh, seed):
    """Every rendered pixel's G projects back onto that pixel, and the silhouette matches cv2.projectPoints."""
    T = _pose(seed)
    K = np.array([[612.0, 0.0, 317.3], [0.0, 608.0, 243.9], [0.0, 0.0, 1.0]])
    out = renderer.render(box_mesh, T, K, (480, 640))
    vs, us = np.nonzero(out.mask)
    assert len(us) > 1000
    rvec, tvec = rvec_tvec_from_pose(T)
    uv, _ = cv2.projectPoints(out.geometry[vs, us].astype(np.float64), rvec, tvec, K, None)
    err = np.abs(uv.reshape(-1, 2) - np.stack([us, vs], 1))
    assert err.max() < 0.5, "G at pixel p must project within half a pixel of p"
    assert np.median(err) < 0.01
    # Silhouette: convex hull of the projected vertices vs the rendered mask.
    proj, _ = cv2.projectPoints(box_mesh.vertices.astype(np.float64), rvec, tvec, K, None)
    hull = cv2.convexHull(proj.reshape(-1, 2).astype(np.float32))
    inside = np.array([cv2.pointPolygonTest(hull, (float(u), float(v)), True) for u, v in zip(us[::37], vs[::37])])
    assert inside.min() > -0.5, "no rendered pixel centre lies more than half a pixel outside the projection"
    m = cv2.moments(hull)
    cx, cy = m["m10"] / m["m00"], m["m01"] / m["m00"]
    assert abs(us.mean() - cx) < 0.5 and abs(vs.mean() - cy) < 0.5
    assert abs(len(us) - m["m00"]) / m["m00"] < 0.02
    # Depth is the camera-frame z of G, computed on first use, in float32 as before it was lazy, 0 off the mask.
    assert out._depth is None
    z = (out.geometry[vs, us] @ T[2, :3] + T[2, 3])
    assert np.allclose(out.depth[vs, us], z, atol=1e-2)
    want = out.geometry @ T[2, :3].astype(np.float32) + np.float32(T[2, 3])
    want[~out.mask] = 0.0
    assert out.depth.dtype == np.float32 and np.array_equal(out.depth, want) and out.depth is out.depth


def test_render_many_matches_single(renderer, box_mesh):
    poses = [_pose(3), _pose(4)]
    K = np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])
    many = renderer.render_many(box_mesh, poses, K, (128, 128))
    for T, o in zip(poses, many):
        single = renderer.render(box_mesh, T, K, (128, 128))
        assert np.array_equal(single.mask, o.mask)
        assert np.array_equal(single.rgb, o.rgb)


def test_gl_clip_maps_pixel_centres():
    K = np.array([[500.0, 0, 100.0], [0, 400.0, 50.0], [0, 0, 1]])
    P = gl_clip_from_cv_cam(K, 200, 100, 10.0, 1000.0)
    x = np.array([0.0, 0.0, 100.0, 1.0])  # on the optical axis -> pixel (cx, cy)
    c = P @ x
    ndc = c[:3] / c[3]
    # window x = (ndc + 1) / 2 * W must equal cx + 0.5 (pixel centre of column cx).
    assert (ndc[0] + 1) / 2 * 200 == pytest.approx(100.5)
    assert (ndc[1] + 1) / 2 * 100 == pytest.approx(50.5)
    assert ndc[2] == pytest.approx(-1 + 2 * (1 / 10 - 1 / 100) / (1 / 10 - 1 / 1000), abs=1e-9)


def test_textured_ply_from_shared_example(renderer):
    path = SHARED / "data/examples/barbecue-sauce/meshes/hope-obj_000002.ply"
    if not path.is_file():
        pytest.skip("shared example not present")
    mesh = load_mesh(path)
    assert mesh.is_textured and 140 < mesh.diameter < 170  # a ~15 cm bottle, in mm
    out = renderer.render(mesh, make_pose(np.eye(3), [0, 0, 400.0]), np.array([[500.0, 0, 128], [0, 500, 128], [0, 0, 1]]), (256, 256))
    colours = out.rgb[out.mask]
    assert colours.std(axis=0).mean() > 10, "the texture must show up as varied colour"


def test_mesh_errors(tmp_path):
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_text("this is not a ply file")
    with pytest.raises(MeshError):
        load_mesh(bad)
    with pytest.raises(MeshError, match="no triangle faces"):
        mesh_from_arrays(np.random.rand(10, 3), np.zeros((0, 3), int))
    with pytest.raises(MeshError, match="zero area"):
        mesh_from_arrays(np.zeros((3, 3)), [[0, 1, 2]])
    pc = tmp_path / "points.ply"
    pc.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                  "end_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(MeshError, match="no triangle faces"):
        load_mesh(pc)


def test_mesh_units(tmp_path):
    import trimesh

    path = tmp_path / "small.ply"
    trimesh.creation.box(extents=(0.1, 0.05, 0.02)).export(path)  # metres
    with pytest.raises(MeshError, match="units='m'"):
        load_mesh(path)
    m = load_mesh(path, units="m")
    assert m.diameter == pytest.approx(np.linalg.norm([100, 50, 20]), rel=1e-5)
    big = tmp_path / "big.ply"
    trimesh.creation.box(extents=(100.0, 50.0, 20.0)).export(big)  # millimetres read as metres
    with pytest.raises(MeshError, match="units='mm'"):
        load_mesh(big, units="m")


def test_two_renderers_in_one_process(renderer, box_mesh):
    """A second GL context must not disturb the first (each renderer makes its own context current)."""
    from refpose_cv.render import Renderer

    T = _pose(7)
    K = np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])
    before = renderer.render(box_mesh, T, K, (128, 128))
    with Renderer() as other:
        mid = other.render(box_mesh, T, K, (128, 128))
        after = renderer.render(box_mesh, T, K, (128, 128))
    last = renderer.render(box_mesh, T, K, (128, 128))
    for o in (mid, after, last):
        assert np.array_equal(o.mask, before.mask) and np.array_equal(o.rgb, before.rgb)


def test_obj_and_glb_with_texture(tmp_path, renderer):
    """OBJ+MTL+texture and GLB load with their texture and render it."""
    import trimesh
    from PIL import Image

    box = trimesh.creation.box(extents=(60.0, 40.0, 20.0))
    rng = np.random.default_rng(0)
    tex = (rng.random((64, 64, 3)) * 255).astype(np.uint8)
    uv = rng.random((len(box.vertices), 2))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    for name in ("box.obj", "box.glb"):
        path = tmp_path / name
        box.export(path)
        mesh = load_mesh(path)
        assert len(mesh.faces) == 12
        assert mesh.is_textured or mesh.vertex_colors is not None, name
        assert mesh.diameter == pytest.approx(np.linalg.norm([60, 40, 20]), rel=1e-4)
        out = renderer.render(mesh, make_pose(np.eye(3), [0, 0, 300.0]),
                              np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]]), (128, 128))
        assert out.mask.sum() > 500 and out.rgb[out.mask].std() > 5, name
