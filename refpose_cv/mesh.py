"""Loading object meshes (PLY, OBJ+MTL, GLB, STL) through trimesh, in millimetres."""

from __future__ import annotations

import hashlib
import logging
import os
import re
from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np

from .errors import MeshError

__all__ = ["Mesh", "load_mesh", "mesh_from_arrays", "check_mesh_path", "MESH_EXTENSIONS", "UNIT_SCALE_TO_MM"]

log = logging.getLogger(__name__)

MESH_EXTENSIONS = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")
"""File extensions load_mesh reads (case-insensitive)."""

UNIT_SCALE_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_MAX_DIAMETER_MM = 50_000.0  # larger "objects" almost always mean a units mistake
Units = Literal["mm", "cm", "m"]


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh in the object frame, in millimetres.

    Attributes
    ----------
    vertices : ndarray (V, 3), float32, mm.
    faces : ndarray (F, 3), int32, indices into ``vertices``.
    normals : ndarray (V, 3), float32, unit vertex normals.
    vertex_colors : ndarray (V, 3), float32 in [0, 1], RGB, or None.
    uv : ndarray (V, 2), float32 texture coordinates (OpenGL: v up), or None.
    texture : ndarray (H, W, 3), uint8 RGB, or None; used with ``uv``.
    name : str, a label (file stem by default).
    content_hash : str, hex digest of the geometry, colours and texture (template cache key).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    vertex_colors: Optional[np.ndarray] = None
    uv: Optional[np.ndarray] = None
    texture: Optional[np.ndarray] = None
    name: str = "object"
    content_hash: str = ""
    _diameter: list = field(default_factory=list, repr=False)

    @property
    def bbox_min(self) -> np.ndarray:
        """(3,) float64, mm."""
        return self.vertices.min(axis=0).astype(np.float64)

    @property
    def bbox_max(self) -> np.ndarray:
        """(3,) float64, mm."""
        return self.vertices.max(axis=0).astype(np.float64)

    @property
    def center(self) -> np.ndarray:
        """Centre of the axis-aligned bounding box, (3,) float64, mm."""
        return 0.5 * (self.bbox_min + self.bbox_max)

    @property
    def diameter(self) -> float:
        """Largest distance between two vertices, mm (as BOP's ``models_info.json``)."""
        if not self._diameter:
            self._diameter.append(_diameter(self.vertices))
        return self._diameter[0]

    @property
    def is_textured(self) -> bool:
        return self.uv is not None and self.texture is not None


_DIAMETER_ALL_PAIRS_MAX = 2048
"""Up to this many vertices the diameter is the maximum over all pairs."""
_DIAMETER_PAIR_BUDGET = 5e7
"""Candidate pairs the exact band search may test before the bounded estimate is returned instead."""
_DIAMETER_SUBDIVISIONS = 5
"""Geodesic sphere of the search directions: 5121 directions, covering radius 1.37 deg."""
_DIRECTION_GROUP = 32
"""Directions (ordered by latitude, then longitude) whose bands are tested together."""
_CALL_COST_PAIRS = 20_000
"""The overhead of one block call, in pairs (chooses between grouped and separate tests)."""
_BLOCK_ELEMENTS = 1 << 21
"""Elements (float64) of one block of projections or distances: 16 MB, whatever the mesh size."""


def _directions(subdivisions: int) -> tuple:
    """Unit directions of a geodesic icosphere, one per antipodal pair, and their covering radius.

    Returns (U (n, 3) float64, theta): every unit vector d has a direction u in U with
    angle(d, u) <= theta or angle(-d, u) <= theta (radians; the largest circumradius of the
    sphere's triangles, computed, not assumed).
    """
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    V = np.array(ico.vertices, dtype=np.float64)  # a plain array: trimesh's tracked arrays are slow
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    A, B, C = (V[np.asarray(ico.faces)[:, k]] for k in range(3))
    centre = np.cross(B - A, C - A)
    centre /= np.linalg.norm(centre, axis=1, keepdims=True)
    theta = float(np.arccos(np.clip(np.abs(np.sum(centre * A, axis=1)).min(), -1.0, 1.0)))
    # The icosphere is symmetric under x -> -x: keep one direction of each pair.
    key = np.where(np.abs(V[:, 0]) > 1e-9, V[:, 0], np.where(np.abs(V[:, 1]) > 1e-9, V[:, 1], V[:, 2]))
    U = V[key > 0]
    # Latitude rings of ~2 deg, then longitude: consecutive directions are neighbours.
    ring = np.round(np.degrees(np.arccos(np.clip(U[:, 2], -1.0, 1.0))) / 2.0)
    return U[np.lexsort((np.arctan2(U[:, 1], U[:, 0]), ring))], theta


def _row_blocks(n_rows: int, n_cols: int):
    step = max(1, _BLOCK_ELEMENTS // max(n_cols, 1))
    for i in range(0, n_rows, step):
        yield slice(i, min(i + step, n_rows))


def _max_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """max |p - q| over P (n, 3) x Q (m, 3), float64, in blocks of bounded size."""
    qq = np.einsum("ij,ij->i", Q, Q)
    best = 0.0
    for rows in _row_blocks(len(P), len(Q)):
        p = P[rows]
        d2 = np.einsum("ij,ij->i", p, p)[:, None] + qq[None, :] - 2.0 * (p @ Q.T)
        i, j = np.unravel_index(int(np.argmax(d2)), d2.shape)
        best = max(best, float(np.linalg.norm(p[i] - Q[j])))  # the winner recomputed exactly
    return best


class _Cells:
    """Vertices sorted into a grid of at most 24^3 cells (~2000 on a closed surface), with each cell's box.

    A cell's box bounds the projection of its vertices on any direction, so a search over
    directions looks inside a cell only where the box says it can matter.
    """

    def __init__(self, pts: np.ndarray):
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        side = int(np.clip(np.ceil(np.sqrt(len(pts) / 100.0)), 1, 24))  # surfaces: ~3 side^2 cells
        size = np.maximum((hi - lo) / side, 1e-12)
        ijk = np.minimum(((pts - lo) / size).astype(np.int64), side - 1)
        key = (ijk[:, 0] * side + ijk[:, 1]) * side + ijk[:, 2]
        self.order = np.argsort(key, kind="stable")
        self.pts = pts[self.order]
        k = key[self.order]
        self.starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
        self.ends = np.r_[self.starts[1:], len(k)]
        self.lo = np.minimum.reduceat(self.pts, self.starts, axis=0)
        self.hi = np.maximum.reduceat(self.pts, self.starts, axis=0)

    def support_blocks(self, U: np.ndarray):
        """(cell slice, upper (cells, dirs) bound of max p.u, lower bound of min p.u) in blocks.

        Bounds from each cell's box as a ball: centre . u +- half-diagonal.
        """
        centre, radius = 0.5 * (self.lo + self.hi), 0.5 * np.linalg.norm(self.hi - self.lo, axis=1)
        for rows in _row_blocks(len(self.starts), len(U)):
            proj = centre[rows] @ U.T
            r = radius[rows, None]
            yield rows, proj + r, proj - r


def _extremes(cells: _Cells, U: np.ndarray) -> tuple:
    """Per direction u: min and max of p . u over the vertices, and the (sorted) vertices attaining them."""
    first = cells.pts[cells.starts]  # any vertex gives a bound the true extremes cannot be worse than
    hi, lo = np.full(len(U), -np.inf), np.full(len(U), np.inf)
    for rows in _row_blocks(len(first), len(U)):
        proj = first[rows] @ U.T
        hi, lo = np.maximum(hi, proj.max(axis=0)), np.minimum(lo, proj.min(axis=0))
    hi_i, lo_i = np.zeros(len(U), np.int64), np.zeros(len(U), np.int64)
    for rows, up, down in cells.support_blocks(U):
        for c in range(rows.start, rows.stop):
            d_hi, d_lo = np.flatnonzero(up[c - rows.start] >= hi), np.flatnonzero(down[c - rows.start] <= lo)
            if len(d_hi) == 0 and len(d_lo) == 0:
                continue
            p = cells.pts[cells.starts[c]:cells.ends[c]]
            for dirs, best, best_i, sign in ((d_hi, hi, hi_i, 1.0), (d_lo, lo, lo_i, -1.0)):
                if len(dirs):
                    proj = sign * (p @ U[dirs].T)
                    j = proj.argmax(axis=0)
                    v = proj[j, np.arange(len(dirs))]
                    better = v >= sign * best[dirs]
                    best[dirs[better]] = sign * v[better]
                    best_i[dirs[better]] = cells.starts[c] + j[better]
    return lo, hi, lo_i, hi_i


def _bands(cells: _Cells, U: np.ndarray, top_above: np.ndarray, bottom_below: np.ndarray) -> tuple:
    """Per direction, the (sorted) vertices projecting above ``top_above`` and below ``bottom_below``."""
    found = {1.0: ([], []), -1.0: ([], [])}
    for rows, up, down in cells.support_blocks(U):
        for c in range(rows.start, rows.stop):
            p = None
            for sign, bound, limit in ((1.0, up, top_above), (-1.0, down, bottom_below)):
                dirs = np.flatnonzero(sign * bound[c - rows.start] > sign * limit)
                if len(dirs):
                    p = cells.pts[cells.starts[c]:cells.ends[c]] if p is None else p
                    r, k = np.nonzero(sign * (p @ U[dirs].T) > sign * limit[dirs])
                    found[sign][0].append(dirs[k])
                    found[sign][1].append(r + cells.starts[c])
    out = []
    for sign in (1.0, -1.0):
        d = np.concatenate(found[sign][0]) if found[sign][0] else np.zeros(0, np.int64)
        r = np.concatenate(found[sign][1]) if found[sign][1] else np.zeros(0, np.int64)
        order = np.argsort(d, kind="stable")
        d, r = d[order], r[order]
        bounds = np.searchsorted(d, np.arange(len(U) + 1))
        out.append([r[bounds[k]:bounds[k + 1]] for k in range(len(U))])
    return out[0], out[1]


def _diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (mm), in memory bounded by ``_BLOCK_ELEMENTS``, not O(V^2).

    Exact on the meshes met in practice; on a worst case (every vertex on a sphere) within
    0.03 % below the true value. Widths along the 5121 directions U of a geodesic sphere
    (covering radius theta = 1.37 deg) give a lower bound L, the distance of each direction's two
    extreme vertices, and L >= cos(theta) D = 0.99971 D. A longer pair (a, b) has a direction u in U
    within theta of a - b, so (a - b) . u > L cos(theta): a lies in the top band
    {p . u > min_u + L cos(theta)} and b in the bottom band of that u. Only the top x bottom pairs of
    these bands are tested, which makes the result exact; when they number more than
    ``_DIAMETER_PAIR_BUDGET`` (all vertices on a sphere: every direction has a band), L is returned.
    Vertices are visited through a grid of cells whose boxes bound their projections.
    """
    pts = np.asarray(vertices, dtype=np.float64)
    pts = pts - pts.mean(axis=0)  # distances are unchanged; the |p|^2 expansion stays precise
    if len(pts) <= _DIAMETER_ALL_PAIRS_MAX:
        return _max_distance(pts, pts)
    U, theta = _directions(_DIAMETER_SUBDIVISIONS)
    cells = _Cells(pts)
    lo, hi, lo_i, hi_i = _extremes(cells, U)
    L = float(np.linalg.norm(cells.pts[hi_i] - cells.pts[lo_i], axis=1).max())
    reach = L * np.cos(theta) * (1.0 - 1e-9)  # a hair lower: rounding never drops the true pair
    active = np.flatnonzero(hi - lo > reach)
    tops, bottoms = _bands(cells, U[active], lo[active] + reach, hi[active] - reach)
    if sum(len(t) * len(b) for t, b in zip(tops, bottoms)) > _DIAMETER_PAIR_BUDGET:
        return L
    best = L
    for g in range(0, len(tops), _DIRECTION_GROUP):
        # Neighbouring directions share band vertices: one block for the group when that is cheaper.
        ts, bs = tops[g:g + _DIRECTION_GROUP], bottoms[g:g + _DIRECTION_GROUP]
        t, b = np.unique(np.concatenate(ts)), np.unique(np.concatenate(bs))
        if len(t) * len(b) <= sum(len(x) * len(y) + _CALL_COST_PAIRS for x, y in zip(ts, bs)):
            ts, bs = [t], [b]
        for x, y in zip(ts, bs):
            if len(x) and len(y):
                best = max(best, _max_distance(cells.pts[x], cells.pts[y]))
    return best


def _hash_arrays(*arrays) -> str:
    h = hashlib.sha1()
    for a in arrays:
        if a is None:
            h.update(b"none")
        else:
            a = np.ascontiguousarray(a)
            h.update(str(a.shape).encode() + str(a.dtype).encode())
            h.update(a.tobytes())
    return h.hexdigest()[:16]


def mesh_from_arrays(
    vertices,
    faces,
    *,
    vertex_colors=None,
    uv=None,
    texture=None,
    normals=None,
    name: str = "object",
    argname: str = "mesh",
) -> Mesh:
    """Build a :class:`Mesh` from arrays, validating them.

    ``vertices`` (V, 3) mm, ``faces`` (F, 3) int, ``vertex_colors`` (V, 3|4) in [0, 1]
    or 0..255, ``uv`` (V, 2), ``texture`` (H, W, 3) uint8 RGB.
    The diameter is computed on first use.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise MeshError(f"{argname}: expected vertices of shape (V, 3) with V > 0, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise MeshError(f"{argname}: the mesh has no triangle faces (faces shape {f.shape}); a point cloud cannot be rendered")
    if not np.all(np.isfinite(v)):
        raise MeshError(f"{argname}: vertices contain NaN or infinite values")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(f"{argname}: face indices outside [0, {len(v)})")
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if area.sum() <= 1e-12:
        raise MeshError(f"{argname}: all faces have zero area (degenerate mesh)")
    if normals is None or len(normals) != len(v):
        normals = _vertex_normals(v, f)
    normals = np.asarray(normals, dtype=np.float64)
    n = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(n > 1e-12, normals / np.maximum(n, 1e-12), [0.0, 0.0, 1.0])
    if vertex_colors is not None:
        c = np.asarray(vertex_colors, dtype=np.float64)[:, :3]
        if c.max() > 1.0 + 1e-6:
            c = c / 255.0
        vertex_colors = np.clip(c, 0, 1).astype(np.float32)
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float32)[:, :2]
        if len(uv) != len(v) or texture is None:
            uv, texture = None, None
    if texture is not None:
        texture = np.ascontiguousarray(np.asarray(texture, dtype=np.uint8)[..., :3])
    mesh = Mesh(
        vertices=v.astype(np.float32),
        faces=f.astype(np.int32),
        normals=normals.astype(np.float32),
        vertex_colors=vertex_colors,
        uv=uv,
        texture=texture,
        name=name,
        content_hash=_hash_arrays(v.astype(np.float32), f.astype(np.int32), vertex_colors, uv, texture),
    )
    if not np.ptp(v, axis=0).max() > 0:  # the diameter is 0 exactly when every vertex is the same point
        raise MeshError(f"{argname}: the mesh has zero extent")
    return mesh


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn


def _texture_from_visual(visual):
    """(uv (V,2), texture (H,W,3) uint8 RGB) of a trimesh TextureVisuals, or (None, None)."""
    uv = getattr(visual, "uv", None)
    material = getattr(visual, "material", None)
    image = None
    if material is not None:
        image = getattr(material, "image", None)
        if image is None:
            image = getattr(material, "baseColorTexture", None)
    if uv is None or image is None:
        return None, None
    img = np.asarray(image.convert("RGB"))
    return np.asarray(uv, dtype=np.float32), img


def _colors_from_visual(visual, n_vertices: int):
    """(V, 3) float colours in [0, 1] from vertex colours or a material's main colour, or None."""
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        c = np.asarray(visual.vertex_colors)
        if len(c) == n_vertices:
            return c[:, :3] / 255.0
    if kind == "face":
        try:
            c = np.asarray(visual.to_color().vertex_colors)
            if len(c) == n_vertices:
                return c[:, :3] / 255.0
        except Exception:
            return None
    material = getattr(visual, "material", None)
    if material is not None:
        for attr in ("main_color", "baseColorFactor", "diffuse"):
            col = getattr(material, attr, None)
            if col is not None:
                col = np.asarray(col, dtype=np.float64).ravel()[:3]
                if col.max() > 1.0:
                    col = col / 255.0
                return np.tile(col, (n_vertices, 1))
    return None


def check_mesh_path(path, *, argname: str = "mesh") -> str:
    """The path as str if it names an existing file with a supported extension; :class:`MeshError` otherwise."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MeshError(f"{argname}: mesh file not found: {path}")
    ext = os.path.splitext(path)[1].lower()
    if ext not in MESH_EXTENSIONS:
        raise MeshError(
            f"{argname}: unsupported mesh file extension {ext or '(none)'!r} of {path}; "
            f"supported: {', '.join(MESH_EXTENSIONS)}"
        )
    return path


def _referenced_files(path: str) -> list:
    """(kind, referenced path) pairs an OBJ (mtllib, and the MTL's map_* textures) or a PLY (TextureFile) names."""
    folder = os.path.dirname(path)
    ext = os.path.splitext(path)[1].lower()
    try:
        with open(path, "rb") as fh:
            head = fh.read(1 << 20).decode("utf-8", errors="replace")  # references sit in the header
    except OSError:
        return []
    refs = []
    if ext == ".obj":
        for name in re.findall(r"^[ \t]*mtllib[ \t]+(.+?)[ \t]*$", head, flags=re.M):
            mtl = os.path.join(folder, name)
            refs.append(("material library", mtl))
            try:
                with open(mtl, "rb") as fh:
                    text = fh.read(1 << 20).decode("utf-8", errors="replace")
            except OSError:
                continue  # missing or unreadable: reported as missing below
            for args in re.findall(r"^[ \t]*map_\w+[ \t]+(.+?)[ \t]*$", text, flags=re.M):
                # Options (-s 1 1 1, -bm 0.5, ...) come first; the file name is the last word.
                refs.append(("texture", os.path.join(os.path.dirname(mtl), args.split()[-1])))
    elif ext == ".ply" and head.startswith("ply"):
        header = head.split("end_header", 1)[0]
        for name in re.findall(r"^comment[ \t]+TextureFile[ \t]+(.+?)[ \t]*$", header, flags=re.M):
            refs.append(("texture", os.path.join(folder, name)))
    return refs


def _warn_missing_references(path: str) -> None:
    """Log a warning for each material library or texture the mesh file names but that does not exist."""
    for kind, ref in _referenced_files(path):
        if not os.path.isfile(ref):
            log.warning("mesh %s: its %s %s is missing; the mesh is rendered without it", path, kind, ref)


def _read_triangle_parts(path: str, argname: str) -> list:
    """The non-empty ``trimesh.Trimesh`` parts of a mesh file (a scene is flattened); MeshError otherwise."""
    import trimesh

    if not os.path.isfile(path):
        raise MeshError(f"{argname}: mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many kinds of errors on bad files
        raise MeshError(f"{argname}: could not read mesh {path}: {exc}") from exc
    geoms = list(loaded.dump()) if isinstance(loaded, trimesh.Scene) else [loaded]
    geoms = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    if not geoms:
        raise MeshError(f"{argname}: {path} contains no triangle faces (a point cloud or empty file?)")
    return geoms


def _merge_parts(geoms: list, scale: float, *, name: str, argname: str) -> Mesh:
    """One mesh of several parts, each with its own material baked to vertex colours (textures are dropped)."""
    vs, fs, cs, offset = [], [], [], 0
    for g in geoms:
        try:
            c = np.asarray(g.visual.to_color().vertex_colors)[:, :3] / 255.0
        except Exception:
            c = _colors_from_visual(g.visual, len(g.vertices))
        if c is None or len(c) != len(g.vertices):
            c = np.full((len(g.vertices), 3), 0.7)
        vs.append(np.asarray(g.vertices))
        fs.append(np.asarray(g.faces) + offset)
        cs.append(c)
        offset += len(g.vertices)
    return mesh_from_arrays(np.concatenate(vs) * scale, np.concatenate(fs), vertex_colors=np.concatenate(cs),
                            name=name, argname=argname)


def load_mesh(path, *, units: Units = "mm", name: Optional[str] = None, argname: str = "mesh") -> Mesh:
    """Load a mesh file and convert it to millimetres.

    Parameters
    ----------
    path : str or os.PathLike
        PLY (BOP: vertex colours, or a ``TextureFile`` comment with uv), OBJ (+MTL and
        texture), GLB/GLTF, STL, OFF.
    units : {"mm", "cm", "m"}
        Units of the file; BOP and MegaPose meshes are in mm (the default).
    name : str, optional
        Label; the file stem by default.

    Raises
    ------
    MeshError
        Missing or unreadable file, no faces, degenerate geometry, or a size that
        suggests the wrong ``units`` (diameter under 1 mm or over 50 m once converted).
    """
    if units not in UNIT_SCALE_TO_MM:
        raise MeshError(f"units: expected one of {sorted(UNIT_SCALE_TO_MM)}, got {units!r}")
    path = check_mesh_path(path, argname=argname)
    _warn_missing_references(path)
    geoms = _read_triangle_parts(path, argname)
    label = name or os.path.splitext(os.path.basename(path))[0]
    scale = UNIT_SCALE_TO_MM[units]
    if len(geoms) == 1:
        g = geoms[0]
        uv, tex = _texture_from_visual(g.visual)
        colors = None if tex is not None else _colors_from_visual(g.visual, len(g.vertices))
        mesh = mesh_from_arrays(
            np.asarray(g.vertices) * scale, g.faces, vertex_colors=colors, uv=uv, texture=tex,
            name=label, argname=argname,
        )
    else:
        mesh = _merge_parts(geoms, scale, name=label, argname=argname)
    if mesh.diameter > _MAX_DIAMETER_MM:
        raise MeshError(
            f"{argname}: the mesh is {mesh.diameter / 1000.0:.4g} m across once read as {units!r}; "
            f"objects over {_MAX_DIAMETER_MM / 1000:g} m are not expected: is the file in millimetres? "
            "pass units='mm' (CLI: --mesh-units mm)"
        )
    if mesh.diameter < 1.0:
        raise MeshError(
            f"{argname}: the mesh is {mesh.diameter:.4g} mm across once read as {units!r}; "
            "the file is probably in metres: pass units='m' (CLI: --mesh-units m)"
        )
    return mesh
