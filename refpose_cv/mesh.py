"""Loading object meshes (PLY, OBJ+MTL, GLB, STL) through trimesh, in millimetres."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np

from .errors import MeshError

__all__ = ["Mesh", "load_mesh", "mesh_from_arrays", "UNIT_SCALE_TO_MM"]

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


def _diameter(vertices: np.ndarray) -> float:
    """Max pairwise distance, computed on the convex hull's vertices when possible."""
    pts = np.unique(vertices.astype(np.float64), axis=0)
    if len(pts) > 64:
        try:
            import trimesh

            pts = trimesh.convex.convex_hull(pts).vertices
        except Exception:  # degenerate (flat) point sets: fall back to all points
            pass
    best = 0.0
    for i in range(0, len(pts), 1024):
        d = np.linalg.norm(pts[i : i + 1024, None, :] - pts[None, :, :], axis=2)
        best = max(best, float(d.max()))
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
    if mesh.diameter <= 0:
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
    path = os.fspath(path)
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
