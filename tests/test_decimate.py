"""Dense meshes are rendered from a clustered copy that looks the same at template scale."""

import numpy as np
import pytest
import trimesh

from refpose_cv.decimate import RENDER_MAX_FACES, cluster_decimate, for_rendering
from refpose_cv.geometry import make_pose
from refpose_cv.mesh import mesh_from_arrays
from refpose_cv.objects import ObjectCatalog

from helpers import random_rotation


@pytest.fixture(scope="module")
def dense_sphere():
    """An icosphere of 327,680 faces (radius 50 mm), coloured by position so that the shading is not uniform."""
    s = trimesh.creation.icosphere(subdivisions=7, radius=50.0)
    colors = 0.5 + 0.5 * s.vertices / 50.0
    return mesh_from_arrays(s.vertices, s.faces, vertex_colors=colors, name="dense")


def test_small_mesh_is_rendered_as_is(box_mesh):
    assert for_rendering(box_mesh) is box_mesh


def test_dense_mesh_copy_renders_the_same(renderer, dense_sphere):
    assert len(dense_sphere.faces) > RENDER_MAX_FACES
    light = for_rendering(dense_sphere)
    assert len(light.faces) <= RENDER_MAX_FACES
    assert len(light.faces) > RENDER_MAX_FACES // 4, "the grid should not be much coarser than needed"
    assert light.diameter == dense_sphere.diameter
    K = np.array([[1000.0, 0, 128.0], [0, 1000.0, 128.0], [0, 0, 1]])
    rng = np.random.default_rng(3)
    for _ in range(3):
        # the object spans about 230 px of the 256 px crop, as a template does
        pose = make_pose(random_rotation(rng), [0.0, 0.0, 440.0])
        a = renderer.render(dense_sphere, pose, K, (256, 256))
        b = renderer.render(light, pose, K, (256, 256))
        iou = (a.mask & b.mask).sum() / (a.mask | b.mask).sum()
        assert iou > 0.995
        both = a.mask & b.mask
        g_err = np.linalg.norm(a.geometry[both] - b.geometry[both], axis=1)
        assert np.median(g_err) < 0.002 * dense_sphere.diameter
        rgb_err = np.abs(a.rgb[both].astype(float) - b.rgb[both].astype(float))
        assert rgb_err.mean() < 2.0


def test_clustering_keeps_uv_seams():
    """Two squares meeting at an edge with different texture coordinates are not merged across the seam."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]] * 2, float) * 100.0
    v[4:, 0] += 100.0  # second square, right of the first; its left edge coincides with the first's right edge
    uv = np.array([[0, 0], [0.5, 0], [0.5, 1], [0, 1], [0.5, 0], [1, 0], [1, 1], [0.5, 1]], float)
    uv[4, 0] = uv[7, 0] = 0.9  # a seam: same positions as vertices 1 and 2, other uv
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    tex = np.zeros((8, 8, 3), np.uint8)
    m = mesh_from_arrays(v, f, uv=uv, texture=tex)
    out = cluster_decimate(m, 1.0)
    assert len(out.vertices) == 8 and len(out.faces) == 4
    assert out.uv is not None and np.array_equal(out.texture, tex)
    uv[4, 0] = uv[7, 0] = 0.5  # no seam: the shared edge's vertices merge
    out = cluster_decimate(mesh_from_arrays(v, f, uv=uv, texture=tex), 1.0)
    assert len(out.vertices) == 6 and len(out.faces) == 4


def test_cell_size_must_be_positive(box_mesh):
    with pytest.raises(ValueError, match="cell_mm"):
        cluster_decimate(box_mesh, 0.0)


def test_catalogue_serves_the_copy(dense_sphere):
    cat = ObjectCatalog({1: dense_sphere})
    assert len(cat.mesh(1).faces) <= RENDER_MAX_FACES
