"""A lighter copy of a dense mesh for rendering: vertex clustering on a regular grid.

Why: templates, references and scores are rendered at 256 x 256 or less, where an object spans a
few hundred pixels. A scanned mesh of a million faces then puts many triangles in every pixel, and
llvmpipe spends most of the template build rasterising them (a 1.3M-face sphere: over 100 s for
N = 128 templates on 2 cores). Merging the vertices that fall into one grid cell, with a cell far
below a pixel, changes no rendered pixel noticeably and bounds the cost.

The copy keeps the original's diameter (metrics and plausibility checks use it). Vertices are merged
only when their texture coordinates also agree to 1/1024, so uv seams survive.
"""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from .mesh import Mesh, mesh_from_arrays

__all__ = ["RENDER_MAX_FACES", "cluster_decimate", "for_rendering"]

log = logging.getLogger(__name__)

RENDER_MAX_FACES = 250_000
"""Meshes with more faces are rendered from a clustered copy (see :func:`for_rendering`)."""

_UV_STEP = 1.0 / 1024.0  # texture coordinates closer than this may merge
_START_CELL = 1.0 / 2000.0  # first grid cell, as a fraction of the diameter (well below a pixel at 256 px)


def _cluster_ids(vertices: np.ndarray, uv: Optional[np.ndarray], cell: float) -> tuple:
    """(labels (V,) int64 cluster of every vertex, number of clusters) for grid cell ``cell`` mm."""
    q = np.floor((vertices - vertices.min(axis=0)) / cell).astype(np.int64)
    side = int(q.max()) + 1
    key = (q[:, 0] * side + q[:, 1]) * side + q[:, 2]  # one integer per cell: a 1-D unique is fast
    if uv is not None:
        _, labels = np.unique(key, return_inverse=True)
        quv = np.floor(uv / _UV_STEP).astype(np.int64)
        quv -= quv.min(axis=0)
        key = (labels.ravel() * (int(quv[:, 0].max()) + 1) + quv[:, 0]) * (int(quv[:, 1].max()) + 1) + quv[:, 1]
    _, labels = np.unique(key, return_inverse=True)
    labels = labels.ravel()
    return labels, int(labels.max()) + 1


def _cluster_mean(values: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """(n, C) float64 mean of ``values`` (V, C) over each cluster."""
    counts = np.bincount(labels, minlength=n).astype(np.float64)
    return np.stack([np.bincount(labels, weights=values[:, c], minlength=n) for c in range(values.shape[1])],
                    axis=1) / counts[:, None]


def _merged_faces(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(F', 3) the faces on cluster indices, without collapsed or repeated triangles."""
    f = labels[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    # the same triangle may appear twice with the same winding: keep one (orientation preserved)
    first = np.argmin(f, axis=1)
    idx = (first[:, None] + np.arange(3)[None, :]) % 3
    canon = np.take_along_axis(f, idx, axis=1)
    _, unique_rows = np.unique(canon, axis=0, return_index=True)
    return f[np.sort(unique_rows)]


def cluster_decimate(mesh: Mesh, cell_mm: float) -> Mesh:
    """The mesh with vertices merged on a grid of ``cell_mm`` millimetres.

    Parameters
    ----------
    mesh : Mesh in mm.
    cell_mm : float > 0, grid cell side in mm.

    Returns
    -------
    Mesh with cluster-mean positions, colours and uv, the original's texture and name, and the
    original's diameter.
    """
    if not cell_mm > 0:
        raise ValueError(f"cell_mm: expected a positive cell size, got {cell_mm!r}")
    v = mesh.vertices.astype(np.float64)
    labels, n = _cluster_ids(v, mesh.uv, cell_mm)
    faces = _merged_faces(mesh.faces.astype(np.int64), labels)
    if len(faces) == 0:
        return mesh
    colors = None if mesh.vertex_colors is None else _cluster_mean(mesh.vertex_colors, labels, n)
    uv = None if mesh.uv is None else _cluster_mean(mesh.uv, labels, n)
    out = mesh_from_arrays(_cluster_mean(v, labels, n), faces, vertex_colors=colors, uv=uv, texture=mesh.texture,
                           name=mesh.name, argname=f"decimated {mesh.name}")
    out._diameter[:] = [mesh.diameter]  # the original's, exact (and not recomputed)
    return out


def for_rendering(mesh: Mesh, max_faces: int = RENDER_MAX_FACES) -> Mesh:
    """``mesh`` itself when it has at most ``max_faces`` faces, else a clustered copy with at most that many.

    The grid cell starts where the surface area predicts ``max_faces`` triangles (at least 1/2000 of the
    diameter) and grows by 25 % until the copy is small enough.
    """
    if len(mesh.faces) <= max_faces:
        return mesh
    # a surface of area A cut into cells of side c keeps about 2 A / c^2 triangles: start there
    tri = mesh.vertices[mesh.faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    cell = max(np.sqrt(2.0 * area / max_faces), _START_CELL * mesh.diameter)
    out = mesh
    while len(out.faces) > max_faces:
        out = cluster_decimate(mesh, cell)
        cell *= 1.25
    log.info("%s: %d faces rendered from a clustered copy of %d faces (grid cell %.3f mm)",
             mesh.name, len(mesh.faces), len(out.faces), cell / 1.25)
    return out
