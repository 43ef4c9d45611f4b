"""Symmetries found from a mesh's surface (refpose_cv.mesh_symmetry), against shapes whose symmetries are known."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from refpose_cv.bop.dataset import _read_models_info
from refpose_cv.bop.symmetry import rotations_about_axis
from refpose_cv.errors import InputError, InputTypeError
from refpose_cv.mesh import mesh_from_arrays
from refpose_cv.mesh_symmetry import SymmetryParams, detect_symmetries, surface_samples
from refpose_cv.synth.procedural import box_symmetries, procedural_object
from refpose_cv.synth.sources import random_vertex_colors
from refpose_cv.synth.writer import write_ply

from helpers import box_with_a_red_top


def _moved(mesh, R):
    """The mesh turned by R (3, 3) about its bounding-box centre (the origin)."""
    return mesh_from_arrays(mesh.vertices @ R.T, mesh.faces, vertex_colors=mesh.vertex_colors,
                            normals=mesh.normals @ R.T)


def _same_rotations(found, expected, tol=1e-2):
    """Whether two lists of (4, 4) hold the same rotations (any order)."""
    if len(found) != len(expected):
        return False
    return all(any(np.abs(F[:3, :3] - E[:3, :3]).max() < tol for F in found) for E in expected)


def _maps_onto_itself(mesh, T):
    """Mean distance, mm, from the mesh's surface samples moved by T (4, 4) to the nearest vertex-dense sample."""
    ref, _ = surface_samples(mesh, 20000, rng=1)
    pts, _ = surface_samples(mesh, 500, rng=2)
    moved = pts @ T[:3, :3].T + T[:3, 3]
    return float(np.mean([np.min(np.linalg.norm(ref - p, axis=1)) for p in moved]))


def test_plain_cylinder_has_its_axis_and_the_end_over_end_flip():
    obj = procedural_object(3, shape="cylinder", appearance="uniform")
    R = rotations_about_axis(np.array([0.7]), [1.0, 2.0, 0.5])[0]  # tilted: the axis is not the frame's z
    mesh = _moved(obj.mesh, R)
    discrete, continuous = detect_symmetries(mesh, rng=0)
    assert len(continuous) == 1
    axis = np.asarray(continuous[0].axis)
    assert np.degrees(np.arccos(abs(axis @ (R @ [0.0, 0.0, 1.0])))) < 1.0
    assert np.linalg.norm(np.cross(np.asarray(continuous[0].offset), axis)) < 0.01 * mesh.diameter  # through the centre
    assert len(discrete) == 1 and abs(float(np.trace(discrete[0][:3, :3])) + 1.0) < 1e-6  # a half turn
    assert abs(float(axis @ _rotation_axis(discrete[0][:3, :3]))) < 0.05  # about an axis across the cylinder
    assert _maps_onto_itself(mesh, discrete[0]) < 0.01 * mesh.diameter


def _rotation_axis(R):
    w, v = np.linalg.eig(R)
    return np.real(v[:, np.argmin(np.abs(w - 1.0))])


@pytest.mark.parametrize("size, expected", [((60.0, 90.0, 130.0), 3), ((80.0, 80.0, 130.0), 7)])
def test_plain_box_gives_the_box_group(size, expected):
    """Three distinct sides: the three half turns; a square base: the dihedral group of order 8."""
    obj = procedural_object(5, shape="box", appearance="uniform")
    scale = np.asarray(size) / np.ptp(obj.mesh.vertices, axis=0)
    mesh = mesh_from_arrays(obj.mesh.vertices * scale, obj.mesh.faces, vertex_colors=obj.mesh.vertex_colors)
    discrete, continuous = detect_symmetries(mesh, rng=0)
    assert continuous == ()
    truth = box_symmetries(np.ptp(mesh.vertices, axis=0), rtol=1e-3)
    assert len(truth) == expected
    assert _same_rotations(discrete, truth)


def test_colours_that_break_the_shape_symmetry_leave_none():
    obj = procedural_object(5, shape="box", appearance="uniform")
    colors = random_vertex_colors(obj.mesh.vertices, np.random.default_rng(4), uniform=False)
    mesh = mesh_from_arrays(obj.mesh.vertices, obj.mesh.faces, vertex_colors=colors)
    assert detect_symmetries(mesh, rng=0) == ((), ())


def test_a_textured_cylinder_has_none():
    obj = procedural_object(11, shape="cylinder", appearance="texture", texture_size=128)
    assert detect_symmetries(obj.mesh, rng=0) == ((), ())


def test_a_knob_on_one_face_breaks_the_turn():
    """A cube with a small box stuck on one face (0.5 % of the surface): no rotation moves the knob onto itself
    except the turns about the axis through it (4-fold)."""
    cube = procedural_object(5, shape="box", appearance="uniform").mesh
    v = cube.vertices * (100.0 / np.ptp(cube.vertices, axis=0))
    knob = v * 0.07 + np.array([0.0, 0.0, 53.0])
    mesh = mesh_from_arrays(np.vstack([v, knob]), np.vstack([cube.faces, cube.faces + len(v)]),
                            vertex_colors=np.vstack([cube.vertex_colors, cube.vertex_colors]))
    discrete, continuous = detect_symmetries(mesh, rng=0)
    assert continuous == ()
    assert len(discrete) == 3
    assert all(np.allclose(T[:3, :3] @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-6) for T in discrete)


def test_detection_is_deterministic_and_leaves_no_trace_on_a_stream():
    obj = procedural_object(3, shape="cylinder", appearance="uniform")
    a, b = detect_symmetries(obj.mesh, rng=0), detect_symmetries(obj.mesh, rng=0)
    assert np.array_equal(a[0][0], b[0][0]) and a[1] == b[1]


def test_bad_arguments():
    obj = procedural_object(3, shape="cylinder", appearance="uniform")
    with pytest.raises(InputTypeError, match="mesh"):
        detect_symmetries("mesh.ply", rng=0)
    with pytest.raises(InputTypeError, match="params"):
        detect_symmetries(obj.mesh, {"tolerance": 0.01}, rng=0)
    for bad in (dict(samples=0), dict(tolerance=-1.0), dict(color_tolerance=float("nan")), dict(orders=(1,)),
                dict(probe_deg=(360.0,)), dict(far_factor=0.0)):
        with pytest.raises(InputError, match=next(iter(bad))):
            SymmetryParams(**bad)


def test_cli_declares_what_it_finds_and_keeps_what_is_declared(tmp_path):
    from cli.main import cli as main

    models = tmp_path / "models"
    models.mkdir()
    plain = procedural_object(3, shape="cylinder", appearance="uniform")
    coloured = procedural_object(5, shape="box", appearance="field")
    write_ply(models / "obj_000001.ply", plain.mesh)
    write_ply(models / "obj_000002.ply", coloured.mesh)
    declared = {"diameter": 1.0, "symmetries_discrete": [np.eye(4).reshape(16).tolist()]}
    (models / "models_info.json").write_text(json.dumps({"1": {"diameter": float(plain.mesh.diameter)},
                                                         "2": declared}))
    runner = CliRunner()
    shown = runner.invoke(main, ["bop", "symmetries", str(tmp_path)])
    assert shown.exit_code == 0, shown.output
    assert "0 + 0      1 + 1" in shown.output  # object 1: none declared, a flip and an axis found
    assert json.loads((models / "models_info.json").read_text())["1"] == {"diameter": float(plain.mesh.diameter)}
    written = runner.invoke(main, ["bop", "symmetries", str(tmp_path), "--write"])
    assert written.exit_code == 0, written.output
    info = _read_models_info(models / "models_info.json")
    assert len(info[1].symmetries_continuous) == 1 and len(info[1].symmetries_discrete) == 1
    assert json.loads((models / "models_info.json").read_text())["2"] == declared  # declared: kept
    replaced = runner.invoke(main, ["bop", "symmetries", str(tmp_path), "--write", "--replace"])
    assert replaced.exit_code == 0
    assert "symmetries_discrete" not in json.loads((models / "models_info.json").read_text())["2"]
    assert runner.invoke(main, ["bop", "symmetries", str(tmp_path), "--replace"]).exit_code != 0
    assert runner.invoke(main, ["bop", "symmetries", str(tmp_path / "models" / "none")]).exit_code != 0


def test_meshes_from_files_declare_their_symmetries_without_moving_the_stream(tmp_path):
    from refpose_cv.synth import load_mesh_objects

    path = tmp_path / "plain_cylinder.ply"
    write_ply(path, procedural_object(3, shape="cylinder", appearance="uniform").mesh)
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    found, = load_mesh_objects([path], rng=rng_a, colorize=False)
    none, = load_mesh_objects([path], rng=rng_b, colorize=False, symmetries=False)
    assert len(found.symmetries_continuous) == 1 and len(found.symmetries_discrete) == 1
    assert none.symmetries_continuous == () and none.symmetries_discrete == ()
    assert rng_a.random() == rng_b.random()  # the detection drew from a stream of its own


def test_shape_only_ignores_the_colours_that_break_a_symmetry():
    mesh = box_with_a_red_top()
    discrete, continuous = detect_symmetries(mesh, rng=0)
    assert continuous == () and len(discrete) == 1
    assert np.allclose(discrete[0][:3, :3] @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-6)  # the turn about z
    shape, shape_cont = detect_symmetries(mesh, SymmetryParams(shape_only=True), rng=0)
    assert shape_cont == ()
    assert _same_rotations(shape, box_symmetries(np.ptp(mesh.vertices, axis=0), rtol=1e-3))
    with pytest.raises(InputError, match="shape_only"):
        SymmetryParams(shape_only="yes")
