"""Distractors with the target's own look: another mesh wearing the target's texture or vertex colours.

The box segmenter v2's hard clutter (:mod:`refpose_cv.training.seg_data`): in real photographs the box holds
clutter of the object's colours, which colour alone (GrabCut) and a network trained on differently coloured
clutter take into the object's region. :func:`look_alike_mesh` gives a distractor mesh the target's
appearance: the target's texture mapped onto the distractor by a spherical projection of its vertices, or the
target's vertex colours carried over vertex by vertex (nearest vertex after both meshes are scaled into the
unit cube). :func:`look_alike_pool` adds such distractors, and a twin of the target itself, to a pool.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..mesh import Mesh, mesh_from_arrays
from ..synth import SynthObject

__all__ = ["look_alike_mesh", "look_alike_pool"]


def _unit_cube(vertices: np.ndarray) -> np.ndarray:
    """(V, 3) float64: ``vertices`` (V, 3) mm moved and scaled into [0, 1]^3 per axis."""
    v = np.asarray(vertices, np.float64)
    lo = v.min(0)
    return (v - lo) / np.maximum(v.max(0) - lo, 1e-9)


def _spherical_uv(vertices: np.ndarray, rng) -> np.ndarray:
    """(V, 2) float32 texture coordinates in [0, 1] of ``vertices`` (V, 3) mm by the direction from their centre
    (a random rotation first, so that the seam falls anywhere)."""
    v = np.asarray(vertices, np.float64)
    v = v - 0.5 * (v.min(0) + v.max(0))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    v = v @ q
    r = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    u = np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi) + 0.5
    w = np.arcsin(np.clip(v[:, 2] / r, -1.0, 1.0)) / np.pi + 0.5
    return np.stack([u, w], 1).astype(np.float32)


def look_alike_mesh(mesh: Mesh, look: Mesh, rng) -> Mesh:
    """``mesh`` (its geometry) in the appearance of ``look``.

    Parameters
    ----------
    mesh : the distractor's Mesh (mm); look : the target's Mesh whose texture or vertex colours it takes.
    rng : numpy.random.Generator (the spherical projection's rotation).

    Returns
    -------
    Mesh: ``look``'s texture on a spherical uv of ``mesh`` when ``look`` is textured, else ``look``'s vertex
    colours by nearest vertex in the unit cube, else ``mesh`` uncoloured (as ``look``).
    """
    colors, uv, texture = None, None, None
    if look.is_textured:
        uv, texture = _spherical_uv(mesh.vertices, rng), look.texture
    elif look.vertex_colors is not None:
        from scipy.spatial import cKDTree

        _, idx = cKDTree(_unit_cube(look.vertices)).query(_unit_cube(mesh.vertices))
        colors = look.vertex_colors[idx]
    return mesh_from_arrays(mesh.vertices, mesh.faces, normals=mesh.normals, vertex_colors=colors, uv=uv,
                            texture=texture, name=f"{mesh.name}-as-{look.name}")


def look_alike_pool(obj: SynthObject, pool: list, n: int, rng, *, twin: bool = False) -> list:
    """``pool`` plus ``n`` of its meshes (drawn with replacement) in ``obj``'s look, plus ``obj`` itself when
    ``twin`` (a second instance of the target as clutter); a list of SynthObject."""
    if n < 0:
        raise InputError(f"n: expected a non-negative count, got {n}")
    extra = [SynthObject(look_alike_mesh(pool[int(i)].mesh, obj.mesh, rng)) for i in rng.integers(len(pool), size=n)]
    return list(pool) + extra + ([obj] if twin else [])
