"""Symmetry transformations of an object model, as the BOP toolkit expands them.

A symmetry transformation ``obj_from_obj_sym = (R_s, t_s)`` maps the model onto itself:
the model at pose ``cam_from_obj`` looks the same as at ``cam_from_obj @ obj_from_obj_sym``.
``models_info.json`` lists them per object (Hodan et al., "BOP Challenge 2019"):

* ``symmetries_discrete``: a list of 4x4 matrices, row-major, t in mm;
* ``symmetries_continuous``: a list of ``{"axis": [x, y, z], "offset": [x, y, z] mm}``,
  a rotation by any angle about the line through ``offset`` along ``axis``.

Continuous symmetries are discretised the way the toolkit does it (``misc.get_symmetry_transformations``):
``n = ceil(pi / max_sym_disc_step)`` angles ``i * 2 pi / n``, ``i = 0..n-1``, so that the vertex furthest
from the axis travels at most ``max_sym_disc_step`` of the diameter between steps (n = 315 for 0.01).
The result is every product ``continuous @ discrete`` with the identity included in the discrete set,
in the toolkit's order (outer loop: identity then each discrete symmetry; inner loop: continuous steps).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..errors import DatasetError, InputError

__all__ = ["ContinuousSymmetry", "get_symmetry_transformations", "rotations_about_axis"]


@dataclass(frozen=True)
class ContinuousSymmetry:
    """A continuous rotational symmetry, one entry of BOP's ``symmetries_continuous``: rotation by any angle
    about the line through ``offset`` along ``axis``. Used by the BOP reader and the synthetic objects alike."""

    axis: tuple = (0.0, 0.0, 1.0)
    """Rotation axis (3,) in the object frame (BOP does not require unit length)."""
    offset: tuple = (0.0, 0.0, 0.0)
    """A point on the axis (3,), object frame, mm."""

    def __post_init__(self):
        for name in ("axis", "offset"):
            value = tuple(float(x) for x in np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
            if len(value) != 3:
                raise InputError(f"{name}: expected 3 numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)


def rotations_about_axis(angles: np.ndarray, axis) -> np.ndarray:
    """Rotation matrices about one axis through the origin (Rodrigues' formula).

    Parameters
    ----------
    angles : ndarray of shape (n,), radians.
    axis : array-like of shape (3,), any non-zero length.

    Returns
    -------
    ndarray of shape (n, 3, 3), float64.
    """
    d = np.asarray(axis, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(d)
    if not np.isfinite(norm) or norm == 0.0:
        raise DatasetError(f"symmetries_continuous: axis must be a non-zero 3-vector, got {d.tolist()}")
    d = d / norm
    a = np.asarray(angles, dtype=np.float64).reshape(-1)
    c, s = np.cos(a), np.sin(a)
    cross = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    return (
        c[:, None, None] * np.eye(3)
        + (1.0 - c)[:, None, None] * np.outer(d, d)
        + s[:, None, None] * cross
    )


def _field(model_info, name):
    if isinstance(model_info, Mapping):
        return model_info.get(name)
    return getattr(model_info, name, None)


def _discrete(model_info) -> tuple[np.ndarray, np.ndarray]:
    """Identity followed by the discrete symmetries: R (D, 3, 3), t (D, 3) mm."""
    Rs, ts = [np.eye(3)], [np.zeros(3)]
    for k, sym in enumerate(_field(model_info, "symmetries_discrete") or ()):
        try:
            m = np.asarray(sym, dtype=np.float64).reshape(4, 4)
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"symmetries_discrete[{k}]: expected 16 numbers (a 4x4 matrix), got {sym!r}") from exc
        Rs.append(m[:3, :3])
        ts.append(m[:3, 3])
    return np.stack(Rs), np.stack(ts)


def _continuous(model_info, max_sym_disc_step: float) -> tuple[np.ndarray, np.ndarray]:
    """All discretised continuous symmetries: R (C, 3, 3), t (C, 3) mm; C = 0 when there are none."""
    syms = _field(model_info, "symmetries_continuous") or ()
    if not syms:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    # Arc of the furthest vertex per step <= max_sym_disc_step * diameter: pi * diam / (step * diam) steps
    # over half a turn, i.e. this many steps over the full turn (the toolkit's rule, kept as is).
    n = int(np.ceil(np.pi / max_sym_disc_step))
    angles = np.arange(n) * (2.0 * np.pi / n)
    Rs, ts = [], []
    for k, sym in enumerate(syms):
        try:
            if isinstance(sym, Mapping):
                axis, offset = sym["axis"], sym["offset"]
            else:  # a ContinuousSymmetry
                axis, offset = sym.axis, sym.offset
            offset = np.asarray(offset, dtype=np.float64).reshape(3)
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise DatasetError(
                f"symmetries_continuous[{k}]: expected {{'axis': [3 numbers], 'offset': [3 numbers]}}, got {sym!r}"
            ) from exc
        R = rotations_about_axis(angles, axis)
        # Rotation about the line through `offset`: x -> R (x - o) + o.
        Rs.append(R)
        ts.append(offset - R @ offset)
    return np.concatenate(Rs), np.concatenate(ts)


def get_symmetry_transformations(model_info, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Set of symmetry transformations of an object model (the BOP toolkit's expansion).

    Parameters
    ----------
    model_info : mapping or :class:`~refpose_cv.bop.dataset.ModelInfo`
        One entry of ``models_info.json`` (keys ``symmetries_discrete`` and/or ``symmetries_continuous``,
        both optional) or a ``ModelInfo`` with the same attributes.
    max_sym_disc_step : float
        Largest fraction of the diameter that the vertex furthest from a continuous symmetry axis
        travels between consecutive discretised rotations (BOP default 0.01 -> 315 rotations).

    Returns
    -------
    R : ndarray of shape (S, 3, 3), float64
        Rotations of ``obj_from_obj_sym``; ``R[0]`` is the identity.
    t : ndarray of shape (S, 3), float64, mm
        Translations of ``obj_from_obj_sym``.

    ``S = (1 + n_discrete) * max(1, n_continuous_steps)``, in the toolkit's order.
    """
    if not (np.isfinite(max_sym_disc_step) and max_sym_disc_step > 0):
        raise InputError(f"max_sym_disc_step: expected a positive number, got {max_sym_disc_step!r}")
    R_d, t_d = _discrete(model_info)
    R_c, t_c = _continuous(model_info, max_sym_disc_step)
    if len(R_c) == 0:
        return R_d, t_d
    # Continuous after discrete: (R_c, t_c) o (R_d, t_d) = (R_c R_d, R_c t_d + t_c), discrete in the outer loop.
    R = np.einsum("cij,djk->dcik", R_c, R_d).reshape(-1, 3, 3)
    t = (np.einsum("cij,dj->dci", R_c, t_d) + t_c[None]).reshape(-1, 3)
    return R, t
