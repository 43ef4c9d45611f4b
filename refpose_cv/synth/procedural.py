"""Procedural objects: boxes, cylinders, cones, tori, capsules, lathed vases, blobs and extrusions.

Each shape is a reproducible function of an ``rng``: the same generator state gives the same
mesh, texture and colours. Surfaces are built as parametric patches (a grid of vertices with
texture coordinates), so every shape can carry a texture; vertex normals are smooth inside a
patch and sharp between patches (box faces, cylinder rims). Meshes are in mm with the origin
at the centre of the 3D bounding box (BOP's convention).

Appearance is one of: a texture (procedural pattern or photo crop), one uniform colour, or a
smooth colour field. Symmetries are declared (for ``models_info.json``) only for the uniform
colour, because a texture breaks them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional, Sequence

import cv2
import numpy as np

from ..constants import SYNTH_DIAMETER_RANGE_MM
from ..errors import InputError
from ..mesh import mesh_from_arrays
from .backgrounds import procedural_texture, random_crop
from .sources import ContinuousSymmetry, SynthObject, random_vertex_colors

__all__ = [
    "SHAPES",
    "procedural_object",
    "procedural_objects",
    "box",
    "cylinder",
    "cone",
    "torus",
    "capsule",
    "lathe",
    "blob",
    "extrusion",
    "box_symmetries",
]

#: Shapes :func:`procedural_object` can make.
SHAPES = ("box", "cylinder", "cone", "torus", "capsule", "lathe", "blob", "extrusion")

Appearance = Literal["random", "texture", "uniform", "field"]


@dataclass(frozen=True, eq=False)
class _Surface:
    """Triangle patches before scaling: vertices (V, 3), faces (F, 3), uv (V, 2), patch id (V,)."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    patch: np.ndarray


# -- patches ---------------------------------------------------------------------------------------


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    """Two triangles per cell of a ``rows`` x ``cols`` vertex grid (row-major), (F, 3) int64."""
    r, c = np.mgrid[0 : rows - 1, 0 : cols - 1]
    a = (r * cols + c).ravel()
    b, d, e = a + 1, a + cols, a + cols + 1
    return np.concatenate([np.stack([a, b, e], 1), np.stack([a, e, d], 1)])


def _concat(patches: Sequence[tuple]) -> _Surface:
    """Join patches given as (points (R, C, 3), uv (R, C, 2)) grids or (vertices, faces, uv) triples."""
    vs, fs, uvs, ids, offset = [], [], [], [], 0
    for pid, p in enumerate(patches):
        if len(p) == 2:
            pts, uv = p
            rows, cols = pts.shape[:2]
            v, f, t = pts.reshape(-1, 3), _grid_faces(rows, cols), uv.reshape(-1, 2)
        else:
            v, f, t = p
        vs.append(v)
        fs.append(f + offset)
        uvs.append(t)
        ids.append(np.full(len(v), pid))
        offset += len(v)
    v, f = np.concatenate(vs), np.concatenate(fs)
    # Drop the zero-area triangles that grids produce at poles and apexes.
    tri = v[f]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = f[area > 1e-12 * max(float(area.max()), 1e-30)]
    # Then the vertices no face uses (mesh readers drop them, which would renumber the rest).
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return _Surface(v[used], remap[f], np.concatenate(uvs)[used], np.concatenate(ids)[used])


def _revolve(rho: np.ndarray, z: np.ndarray, n_around: int = 48) -> tuple:
    """Surface of revolution about z of the profile (rho, z): a grid patch; v follows the profile's arc length."""
    u = np.linspace(0.0, 1.0, n_around + 1)
    ang = 2 * np.pi * u
    pts = np.stack([rho[:, None] * np.cos(ang)[None], rho[:, None] * np.sin(ang)[None],
                    np.broadcast_to(z[:, None], (len(z), len(u)))], axis=2)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(rho), np.diff(z)))])
    v = arc / max(arc[-1], 1e-12)
    uv = np.stack(np.broadcast_arrays(u[None, :], v[:, None]), axis=2)
    return pts, uv


def _disk(radius: float, z: float, n_around: int = 48, n_rings: int = 4) -> tuple:
    """A flat disk at height z as a polar grid patch, planar texture coordinates."""
    r = np.linspace(0.0, radius, n_rings + 1)
    pts, _ = _revolve(r, np.full_like(r, z), n_around)
    uv = 0.5 + 0.5 * pts[..., :2] / max(radius, 1e-12)
    return pts, uv


def _smooth_normals(s: _Surface) -> np.ndarray:
    """Area-weighted vertex normals, shared by coincident vertices of the same patch (hides uv seams)."""
    v, f = s.vertices, s.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    q = np.round(v / max(float(np.ptp(v, axis=0).max()), 1e-12) * 1e6).astype(np.int64)
    _, group = np.unique(np.column_stack([s.patch, q]), axis=0, return_inverse=True)
    acc = np.zeros((group.max() + 1, 3))
    for k in range(3):
        np.add.at(acc, group.ravel()[f[:, k]], fn)
    return acc[group.ravel()]


# -- shapes (unit scale; scaled to a diameter afterwards) -------------------------------------------
# Each builder returns (surface, symmetry family): "box" (discrete, from the side lengths),
# "flip" (continuous about z and 180 degrees about x), "axis" (continuous about z only), "none".


def _box_surface(rng):
    dims = rng.uniform(0.3, 1.0, size=3)
    half = dims / 2
    patches, n = [], 6
    s = np.linspace(-1.0, 1.0, n + 1)
    for axis in range(3):
        a1, a2 = [k for k in range(3) if k != axis]
        for sign in (-1.0, 1.0):
            g1, g2 = np.meshgrid(s, s, indexing="ij")
            pts = np.zeros((n + 1, n + 1, 3))
            pts[..., axis] = sign * half[axis]
            pts[..., a1], pts[..., a2] = g1 * half[a1], g2 * half[a2]
            # Each face shows its own window of the texture, so that faces are told apart.
            off, scale = rng.uniform(0.0, 0.5, size=2), 0.5
            uv = np.stack([off[0] + scale * (g1 + 1) / 2, off[1] + scale * (g2 + 1) / 2], axis=2)
            patches.append((pts, uv))
    return _concat(patches), "box"


def _cylinder_surface(rng):
    r, h = 0.5, rng.uniform(0.3, 2.0)
    side = _revolve(np.full(5, r), np.linspace(-h / 2, h / 2, 5))
    return _concat([side, _disk(r, -h / 2), _disk(r, h / 2)]), "flip"


def _cone_surface(rng):
    r0, h = 0.5, rng.uniform(0.5, 1.8)
    r1 = 0.0 if rng.random() < 0.5 else rng.uniform(0.1, 0.35)
    t = np.linspace(0.0, 1.0, 9)
    patches = [_revolve(r0 + (r1 - r0) * t, h * (t - 0.5)), _disk(r0, -h / 2)]
    if r1 > 0:
        patches.append(_disk(r1, h / 2))
    return _concat(patches), "axis"


def _torus_surface(rng):
    R, r = 0.5, rng.uniform(0.08, 0.3)
    a = np.linspace(0.0, 2 * np.pi, 25)
    return _concat([_revolve(R + r * np.cos(a), r * np.sin(a), 64)]), "flip"


def _capsule_surface(rng):
    r, length = 0.5, rng.uniform(0.3, 2.5)
    a = np.linspace(-np.pi / 2, 0.0, 9)
    rho = np.concatenate([r * np.cos(a), r * np.cos(a[::-1])])
    z = np.concatenate([-length / 2 + r * np.sin(a), length / 2 - r * np.sin(a[::-1])])
    return _concat([_revolve(rho, z)]), "flip"


def _lathe_surface(rng):
    h = rng.uniform(0.8, 2.0)
    t = np.linspace(0.0, 1.0, 25)
    rho = 0.5 + 0.0 * t
    for _ in range(3):
        rho = rho + rng.uniform(-0.12, 0.12) * np.sin(np.pi * rng.uniform(0.5, 3.0) * t + rng.uniform(0, np.pi))
    rho = np.clip(rho, 0.12, 0.8)
    z = h * (t - 0.5)
    return _concat([_revolve(rho, z), _disk(rho[0], z[0]), _disk(rho[-1], z[-1])]), "axis"


def _blob_surface(rng):
    nu, nv = 64, 32
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1))
    theta, phi = np.pi * v, 2 * np.pi * u
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)], axis=2)
    # Low-frequency random bumps on a sphere, then an anisotropic stretch.
    radius = np.ones(d.shape[:2])
    for _ in range(5):
        k = rng.normal(size=3)
        amp, freq = rng.uniform(0.03, 0.12), rng.uniform(1.0, 3.5)
        radius += amp * np.sin(freq * (d @ (k / np.linalg.norm(k))) + rng.uniform(0, 2 * np.pi))
    pts = d * radius[..., None] * rng.uniform([1.0, 0.6, 0.4], [1.0, 1.0, 0.9])
    return _concat([(pts, np.stack([u, v], axis=2))]), "none"


def _extrusion_surface(rng):
    n = int(rng.integers(3, 11))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n)) if rng.random() < 0.5 else np.arange(n) * 2 * np.pi / n
    ang = ang + rng.uniform(0, 2 * np.pi)
    if rng.random() < 0.4 and n >= 5:  # a star
        rad = np.where(np.arange(n) % 2 == 0, 1.0, rng.uniform(0.35, 0.7))
    else:
        rad = rng.uniform(0.55, 1.0, n)
    poly = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1) * 0.5
    h = rng.uniform(0.15, 1.0)
    patches = []
    perim = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(np.vstack([poly, poly[:1]]), axis=0), axis=1))])
    for i in range(n):  # one flat patch per side: sharp edges between sides
        p0, p1 = poly[i], poly[(i + 1) % n]
        s = np.linspace(0, 1, 3)
        zs = np.linspace(-h / 2, h / 2, 3)
        xy = p0[None] + s[:, None] * (p1 - p0)[None]
        pts = np.stack([np.broadcast_to(xy[None, :, 0], (3, 3)), np.broadcast_to(xy[None, :, 1], (3, 3)),
                        np.broadcast_to(zs[:, None], (3, 3))], axis=2)
        uu = (perim[i] + s * (perim[i + 1] - perim[i])) / perim[-1]
        uv = np.stack(np.broadcast_arrays(uu[None, :], (zs[:, None] + h / 2) / h * 0.3), axis=2)
        patches.append((pts, uv))
    for z in (-h / 2, h / 2):  # caps: a fan from the centre (the polygon is star-shaped about it)
        v = np.vstack([[0.0, 0.0], poly])
        verts = np.column_stack([v, np.full(len(v), z)])
        faces = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)])
        patches.append((verts, faces, 0.5 + v))
    return _concat(patches), "none"


_BUILDERS = {
    "box": _box_surface, "cylinder": _cylinder_surface, "cone": _cone_surface, "torus": _torus_surface,
    "capsule": _capsule_surface, "lathe": _lathe_surface, "blob": _blob_surface, "extrusion": _extrusion_surface,
}


# -- symmetries -------------------------------------------------------------------------------------


def _cube_rotations() -> np.ndarray:
    """The 24 proper rotations that permute the coordinate axes (signed permutation matrices), (24, 3, 3)."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((-1.0, 1.0), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return np.array(out)


def box_symmetries(size: np.ndarray, *, rtol: float = 1e-6) -> tuple:
    """Non-identity rotations mapping a centred box of ``size`` (3,) onto itself, as BOP 4x4 poses.

    Returns
    -------
    tuple of ndarray (4, 4), float64 (translation 0 mm).
    """
    size = np.asarray(size, dtype=np.float64)
    out = []
    for R in _cube_rotations():
        if np.allclose(R, np.eye(3)):
            continue
        if np.allclose(np.abs(R) @ size, size, rtol=rtol, atol=0.0):
            T = np.eye(4)
            T[:3, :3] = R
            out.append(T)
    return tuple(out)


def _symmetries(kind: str, size: np.ndarray) -> tuple:
    """(discrete, continuous) symmetries of a shape family with uniform appearance; ``size`` (3,) mm."""
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # 180 degrees about x: swaps the two ends of the z axis
    if kind == "box":
        return box_symmetries(size), ()
    if kind == "flip":
        return (flip,), (ContinuousSymmetry(),)
    if kind == "axis":
        return (), (ContinuousSymmetry(),)
    return (), ()


def _approx_diameter(v: np.ndarray) -> float:
    """Largest distance within an evenly strided subset of at most 800 vertices (the exact one is costly)."""
    sub = v[:: max(1, len(v) // 800)]
    return float(max(np.linalg.norm(sub[i : i + 200, None] - sub[None], axis=2).max() for i in range(0, len(sub), 200)))


# -- appearance -------------------------------------------------------------------------------------


def _texture_rgb(rng, size: int, photos: Sequence[np.ndarray]) -> np.ndarray:
    """A square texture, (size, size, 3) uint8 RGB (the :class:`~refpose_cv.mesh.Mesh` convention)."""
    if len(photos) and rng.random() < 0.3:
        bgr = random_crop(photos[int(rng.integers(len(photos)))], (size, size), rng, zoom_range=(1.0, 3.0))
    else:
        bgr = procedural_texture((size, size), rng)
        if rng.random() < 0.5:  # a second pattern blended in, for detail at two scales
            other = procedural_texture((size, size), rng)
            bgr = cv2.addWeighted(bgr, 0.6, other, 0.4, 0.0)
    return np.ascontiguousarray(bgr[..., ::-1])


def _checked_choice(rng, shape: Optional[str], diameter_range: tuple, appearance: str) -> tuple:
    """(shape, min diameter, max diameter) after checking the arguments; a random shape when None.

    The shape is drawn first, so that the stream of ``rng`` is the same whatever is checked.
    """
    if shape is None:
        shape = SHAPES[int(rng.integers(len(SHAPES)))]
    if shape not in _BUILDERS:
        raise InputError(f"shape: expected one of {SHAPES}, got {shape!r}")
    lo, hi = (float(x) for x in diameter_range)
    if not 0 < lo <= hi:
        raise InputError(f"diameter_range: expected 0 < min <= max (mm), got ({lo:g}, {hi:g})")
    if appearance not in ("random", "texture", "uniform", "field"):
        raise InputError(f"appearance: expected 'random', 'texture', 'uniform' or 'field', got {appearance!r}")
    return shape, lo, hi


def procedural_object(
    rng,
    *,
    shape: Optional[str] = None,
    diameter_range: tuple = SYNTH_DIAMETER_RANGE_MM,
    appearance: Appearance = "random",
    texture_size: int = 512,
    photos: Sequence[np.ndarray] = (),
) -> SynthObject:
    """One procedural object.

    Parameters
    ----------
    rng : numpy.random.Generator or seed.
    shape : one of :data:`SHAPES`, optional
        Random by default.
    diameter_range : (float, float)
        Its diameter in mm is drawn uniformly from this range.
    appearance : {"random", "texture", "uniform", "field"}
        A texture (procedural pattern or photo crop), one colour, or a smooth colour field;
        random by default (texture 60 %, uniform 20 %, field 20 %).
    texture_size : int
        Side of the square texture, pixels.
    photos : sequence of ndarray (h, w, 3), uint8 BGR
        Photographs textures may be cropped from (:func:`~refpose_cv.synth.backgrounds.load_photos`).

    Returns
    -------
    SynthObject
        Mesh in mm, origin at its bounding-box centre; symmetries declared only for uniform colour.
    """
    rng = np.random.default_rng(rng)
    shape, lo, hi = _checked_choice(rng, shape, diameter_range, appearance)
    surface, kind = _BUILDERS[shape](rng)
    diameter = rng.uniform(lo, hi)
    if appearance == "random":
        p = rng.random()
        appearance = "texture" if p < 0.6 else ("uniform" if p < 0.8 else "field")

    normals = _smooth_normals(surface)
    v = surface.vertices
    center = 0.5 * (v.min(axis=0) + v.max(axis=0))
    vertices = (v - center) * (diameter / _approx_diameter(v))
    colors = uv = texture = None
    if appearance == "texture":
        uv, texture = surface.uv, _texture_rgb(rng, int(texture_size), photos)
    else:
        colors = random_vertex_colors(vertices, rng, uniform=appearance == "uniform")
    discrete, continuous = _symmetries(kind, np.ptp(vertices, axis=0)) if appearance == "uniform" else ((), ())
    mesh = mesh_from_arrays(vertices, surface.faces, vertex_colors=colors, uv=uv, texture=texture,
                            normals=normals, name=f"procedural_{shape}")
    return SynthObject(mesh=mesh, symmetries_discrete=discrete, symmetries_continuous=continuous,
                       source=f"procedural:{shape}")


def procedural_objects(n: int, rng, *, shapes: Sequence[str] = SHAPES, **kwargs) -> list:
    """``n`` procedural objects cycling through ``shapes`` (default :data:`SHAPES`) from a random start
    (variety even for small n).

    Keyword arguments are those of :func:`procedural_object` (except ``shape``).
    """
    rng = np.random.default_rng(rng)
    if n < 0:
        raise InputError(f"n: expected a non-negative number of objects, got {n}")
    shapes = tuple(shapes)
    bad = [s for s in shapes if s not in SHAPES]
    if not shapes or bad:
        raise InputError(f"shapes: expected a non-empty selection of {SHAPES}, got {shapes!r}")
    order = rng.permutation(len(shapes))
    return [procedural_object(rng, shape=shapes[order[i % len(shapes)]], **kwargs) for i in range(n)]


def _shape_function(shape: str):
    def make(rng, **kwargs) -> SynthObject:
        return procedural_object(rng, shape=shape, **kwargs)

    make.__name__ = shape
    make.__qualname__ = shape
    make.__doc__ = (f"A procedural {shape}; keyword arguments as :func:`procedural_object` "
                    f"(``diameter_range``, ``appearance``, ``texture_size``, ``photos``).")
    return make


box = _shape_function("box")
cylinder = _shape_function("cylinder")
cone = _shape_function("cone")
torus = _shape_function("torus")
capsule = _shape_function("capsule")
lathe = _shape_function("lathe")
blob = _shape_function("blob")
extrusion = _shape_function("extrusion")
