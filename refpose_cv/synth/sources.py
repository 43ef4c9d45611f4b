"""Where the objects of a synthetic dataset come from: mesh files and pybullet_data.

An object of a synthetic dataset is a :class:`SynthObject`: a mesh in millimetres whose
origin is the centre of its 3D bounding box (BOP's convention), plus the symmetries that
``models_info.json`` will list. Procedural shapes are made in :mod:`.procedural`.

pybullet is a development extra only: :func:`pybullet_mesh_paths` is the one function that
needs it, and it raises :class:`~refpose_cv.errors.InputError` when it is absent. Everything
else takes mesh paths or :class:`~refpose_cv.mesh.Mesh` objects.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Literal, Optional, Sequence

import numpy as np

from ..bop.symmetry import ContinuousSymmetry
from ..constants import SYNTH_DIAMETER_RANGE_MM
from ..errors import InputError, InputTypeError, MeshError
from ..mesh import Mesh, Units, load_mesh, mesh_from_arrays
from ..mesh_symmetry import detect_symmetries

__all__ = [
    "ContinuousSymmetry",
    "SynthObject",
    "prepare_mesh",
    "random_vertex_colors",
    "load_mesh_objects",
    "pybullet_mesh_paths",
    "pybullet_objects",
    "PYBULLET_OBJECTS",
]

_log = logging.getLogger(__name__)

#: Everyday-object meshes of pybullet_data (paths relative to ``pybullet_data.getDataPath()``).
PYBULLET_OBJECTS = (
    "duck.obj",
    "teddy2_VHACD_CHs.obj",
    "objects/mug.obj",
    "lego/lego.obj",
    "soccerball.obj",
    "domino/domino.obj",
    "jenga/jenga.obj",
    "torus/torus_textured.obj",
    "bunny.obj",
    "toys/shape_sorter.obj",
    "toys/prism.obj",
    "toys/concave_box.obj",
    "tray/tray_textured.obj",
    "table/table.obj",
)

_MESH_EXTENSIONS = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")


@dataclass(frozen=True, eq=False)
class SynthObject:
    """One object of a synthetic dataset (written as ``models/obj_{id:06d}.ply``).

    Symmetries are those of the shape *and* its appearance: a textured cylinder has none.
    """

    mesh: Mesh
    """The mesh, mm, origin at the centre of its 3D bounding box."""
    symmetries_discrete: tuple = ()
    """Non-identity ``obj_from_obj`` transformations, each a (4, 4) float64 array, t in mm."""
    symmetries_continuous: tuple = ()
    """:class:`ContinuousSymmetry` entries."""
    source: str = ""
    """Where it came from: a file path or ``procedural:SHAPE``."""


def random_vertex_colors(vertices: np.ndarray, rng, *, uniform: Optional[bool] = None) -> np.ndarray:
    """Random vertex colours: one uniform colour, or a smooth two-colour field over the surface.

    Parameters
    ----------
    vertices : ndarray of shape (V, 3), mm.
    rng : numpy.random.Generator or seed.
    uniform : bool, optional
        One colour for every vertex (keeps the shape's symmetries); by default chosen at random.

    Returns
    -------
    ndarray of shape (V, 3), float32 RGB in [0, 1], quantised to 1/255 so that a PLY round trip
    (uchar colours) is exact.
    """
    rng = np.random.default_rng(rng)
    v = np.asarray(vertices, dtype=np.float64)
    if uniform is None:
        uniform = bool(rng.random() < 0.5)
    c1, c2 = _random_rgb(rng), _random_rgb(rng)
    if uniform:
        colors = np.tile(c1, (len(v), 1))
    else:
        # Why a sum of random plane waves: cheap, smooth, and it breaks the shape's symmetries.
        extent = max(float(np.ptp(v, axis=0).max()), 1e-9)
        p = (v - v.mean(axis=0)) / extent
        field = np.zeros(len(v))
        for _ in range(3):
            k = rng.normal(size=3) * rng.uniform(2.0, 8.0)
            field += np.sin(p @ k + rng.uniform(0, 2 * np.pi))
        w = (np.tanh(2.0 * field) + 1.0)[:, None] / 2.0
        colors = (1.0 - w) * c1 + w * c2
    return (np.round(np.clip(colors, 0.0, 1.0) * 255.0) / 255.0).astype(np.float32)


def _random_rgb(rng) -> np.ndarray:
    """A random, fairly saturated colour, (3,) float64 RGB in [0, 1]."""
    import colorsys

    h, s, v = rng.uniform(0, 1), rng.uniform(0.25, 1.0), rng.uniform(0.3, 1.0)
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def prepare_mesh(mesh: Mesh, *, diameter: Optional[float] = None, recenter: bool = True,
                 vertex_colors: Optional[np.ndarray] = None) -> Mesh:
    """Move a mesh's origin to its bounding-box centre and scale it to a diameter.

    Parameters
    ----------
    mesh : Mesh, mm.
    diameter : float, optional
        Target diameter in mm (largest vertex distance); unchanged by default.
    recenter : bool
        Put the origin at the centre of the 3D bounding box (BOP's model convention).
    vertex_colors : ndarray of shape (V, 3), float in [0, 1], optional
        Colours to give the mesh (replacing its own; ignored when it is textured).

    Returns
    -------
    Mesh
        A new mesh; the input is not modified.
    """
    if diameter is not None and not diameter > 0:
        raise InputError(f"diameter: expected a positive number of mm, got {diameter!r}")
    v = mesh.vertices.astype(np.float64)
    if recenter:
        v = v - mesh.center
    if diameter is not None:
        v = v * (float(diameter) / mesh.diameter)
    colors = mesh.vertex_colors if vertex_colors is None or mesh.is_textured else vertex_colors
    if colors is not None:
        # Quantised as a PLY stores them, so that the written model renders like this one.
        colors = np.round(np.clip(colors, 0.0, 1.0) * 255.0) / 255.0
    uv = mesh.uv if mesh.is_textured else None
    # Vertices no face uses are dropped: mesh readers drop them and would renumber the rest.
    used = np.unique(mesh.faces)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return mesh_from_arrays(
        v[used], remap[mesh.faces], vertex_colors=None if colors is None else colors[used],
        uv=None if uv is None else uv[used], texture=mesh.texture if mesh.is_textured else None,
        normals=mesh.normals[used], name=mesh.name,
    )


def _expand_paths(paths: Sequence, argname: str) -> list:
    """Mesh files named by ``paths``; a directory contributes its mesh files, sorted."""
    out = []
    for p in paths:
        p = os.fspath(p)
        if os.path.isdir(p):
            found = sorted(os.path.join(p, f) for f in os.listdir(p) if f.lower().endswith(_MESH_EXTENSIONS))
            if not found:
                raise MeshError(f"{argname}: the folder {p} holds no mesh files ({', '.join(_MESH_EXTENSIONS)})")
            out.extend(found)
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise MeshError(f"{argname}: mesh file not found: {p}")
    return out


def load_mesh_objects(
    paths: Sequence,
    *,
    units: Units = "mm",
    diameter_range: Optional[tuple] = None,
    colorize: bool = True,
    rng=None,
    argname: str = "meshes",
    symmetries: bool = True,
) -> list:
    """Load mesh files as :class:`SynthObject` s, recentred and optionally rescaled.

    Parameters
    ----------
    paths : sequence of str or os.PathLike
        Mesh files (PLY, OBJ, GLB, STL, OFF) or folders of them.
    units : {"mm", "cm", "m"}
        Units of the files.
    diameter_range : (float, float), optional
        ``(min, max)`` in mm: each mesh is rescaled to a diameter drawn uniformly from it
        (for meshes with arbitrary units, such as pybullet_data's). No rescaling by default.
    colorize : bool
        Give meshes without texture or colours random vertex colours (else they render grey).
    rng : numpy.random.Generator or seed
        Source of the diameters and colours.
    symmetries : bool
        Declare each mesh's symmetries of shape and appearance, as found by
        :func:`~refpose_cv.mesh_symmetry.detect_symmetries` on the prepared mesh (its own fixed sample stream,
        so ``rng`` draws the same whether or not they are looked for; ~0.3 s per mesh). False: none declared.

    Returns
    -------
    list of SynthObject
        In the order of ``paths``.

    Raises
    ------
    MeshError
        A missing, unreadable or degenerate file (the message names ``argname`` and the path).
    """
    rng = np.random.default_rng(rng)
    lo_hi = _check_diameter_range(diameter_range)
    objects = []
    for path in _expand_paths(paths, argname):
        mesh = load_mesh(path, units=units, argname=argname)
        diameter = float(rng.uniform(*lo_hi)) if lo_hi is not None else None
        colors = None
        if colorize and not mesh.is_textured and mesh.vertex_colors is None:
            colors = random_vertex_colors(mesh.vertices, rng)
        prepared = prepare_mesh(mesh, diameter=diameter, vertex_colors=colors)
        # The detection's samples come from a stream of their own: the caller's draws stay as they were.
        discrete, continuous = detect_symmetries(prepared, rng=0) if symmetries else ((), ())
        objects.append(SynthObject(mesh=prepared, symmetries_discrete=discrete, symmetries_continuous=continuous,
                                   source=path))
        _log.debug("loaded %s: %d vertices, diameter %.1f mm", path, len(mesh.vertices), objects[-1].mesh.diameter)
    return objects


def _check_diameter_range(diameter_range) -> Optional[tuple]:
    if diameter_range is None:
        return None
    try:
        lo, hi = (float(x) for x in diameter_range)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"diameter_range: expected (min, max) in mm, got {diameter_range!r}") from exc
    if not (0 < lo <= hi and np.isfinite(hi)):
        raise InputError(f"diameter_range: expected 0 < min <= max (mm), got ({lo:g}, {hi:g})")
    return lo, hi


def pybullet_mesh_paths(subset: Literal["objects", "random_urdfs", "all"] = "all") -> list:
    """Mesh files shipped with pybullet_data (needs the optional ``pybullet`` package).

    Parameters
    ----------
    subset : {"objects", "random_urdfs", "all"}
        ``"objects"``: everyday objects (:data:`PYBULLET_OBJECTS`: duck, teddy, mug, ...);
        ``"random_urdfs"``: the 1000 random shapes ``random_urdfs/NNN/NNN.obj``; ``"all"``: both,
        objects first.

    Returns
    -------
    list of str
        Absolute paths of the files that exist. Their units are arbitrary: rescale them
        (``diameter_range``).

    Raises
    ------
    InputError
        pybullet is not installed, or ``subset`` is unknown.
    """
    if subset not in ("objects", "random_urdfs", "all"):
        raise InputError(f"subset: expected 'objects', 'random_urdfs' or 'all', got {subset!r}")
    try:
        import pybullet_data
    except ImportError as exc:
        raise InputError(
            "pybullet meshes requested but pybullet is not installed "
            "(pip install pybullet, or the refpose-cv[dev] extra); pass mesh files instead"
        ) from exc
    root = pybullet_data.getDataPath()
    paths = []
    if subset in ("objects", "all"):
        paths += [os.path.join(root, p) for p in PYBULLET_OBJECTS]
    if subset in ("random_urdfs", "all"):
        folder = os.path.join(root, "random_urdfs")
        names = sorted(os.listdir(folder)) if os.path.isdir(folder) else []
        paths += [os.path.join(folder, n, f"{n}.obj") for n in names]
    return [p for p in paths if os.path.isfile(p)]


def pybullet_objects(
    n: int,
    rng=None,
    *,
    subset: Literal["objects", "random_urdfs", "all"] = "all",
    diameter_range: tuple = SYNTH_DIAMETER_RANGE_MM,
    colorize: bool = True,
    symmetries: bool = True,
) -> list:
    """``n`` pybullet_data meshes as :class:`SynthObject` s, chosen and rescaled by ``rng``.

    The everyday objects come first (in a random order), then random_urdfs shapes; the
    meshes are read as metres and rescaled to a diameter drawn from ``diameter_range`` (mm).
    ``symmetries``: as :func:`load_mesh_objects`.
    """
    rng = np.random.default_rng(rng)
    if n < 0:
        raise InputError(f"n: expected a non-negative number of meshes, got {n}")
    paths = pybullet_mesh_paths(subset)
    curated = [p for p in paths if "random_urdfs" not in p]
    shapes = [p for p in paths if "random_urdfs" in p]
    ordered = [curated[i] for i in rng.permutation(len(curated))] + [shapes[i] for i in rng.permutation(len(shapes))]
    if n > len(ordered):
        raise InputError(f"n: asked for {n} pybullet meshes, the subset {subset!r} has {len(ordered)}")
    return load_mesh_objects(ordered[:n], units="m", diameter_range=diameter_range, colorize=colorize,
                             rng=rng, argname="pybullet", symmetries=symmetries)
