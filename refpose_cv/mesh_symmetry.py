"""Symmetries of a mesh found from its surface: the rotations that map its shape *and* its appearance onto itself.

BOP scores a pose up to the object's declared symmetries (``models_info.json``, :mod:`refpose_cv.bop.symmetry`).
Procedural shapes know theirs (:mod:`refpose_cv.synth.procedural`); a mesh from a file does not, and a plain
bowl or tray written without them makes every equivalent pose count as an error. :func:`detect_symmetries` tests
candidate rotations about the surface's centroid and returns what BOP's format can hold:

* the candidate axes are the principal axes of the surface and the object frame's x, y and z (a cube's principal
  axes are arbitrary; most meshes are modelled along their frame's axes);
* a rotation is a symmetry when the surface samples it moves land on the surface and keep their colour: the mean
  distance to the nearest reference sample within ``SymmetryParams.tolerance`` of the diameter above the
  sampling's own (the identity's), and the 99.9th percentile within ``far_factor`` times the identity's largest
  (a hole or a knob on one face, a few tenths of a percent of the surface, is enough to fail); the mean absolute
  RGB difference below ``color_tolerance`` and its 99th percentile below four times that (vertex colours, the
  texture at the interpolated uv, or one colour for a plain mesh);
* an axis is continuous when rotations by every angle of ``SymmetryParams.probe_deg`` pass; then the discrete
  list holds a half turn about a perpendicular axis if one passes (a cylinder's end-over-end flip);
* otherwise the discrete list is the group the passing n-fold rotations (n in ``SymmetryParams.orders``) and
  half turns generate, each product checked, identity left out.

Frames: ``obj_from_obj_sym`` (4, 4) float64, t in mm, as BOP's ``symmetries_discrete``. At most one continuous
axis is reported (a sphere's full rotation group has no BOP form).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bop.symmetry import ContinuousSymmetry, rotations_about_axis
from .errors import InputError, InputTypeError
from .mesh import Mesh

__all__ = ["SymmetryParams", "detect_symmetries", "surface_samples"]

_SNAP_DEG = 5.0
"""A principal axis this close to one of the frame's axes, degrees, is taken to be it."""

_MAX_GROUP = 24
"""Most rotations a finite group of a modelled object holds here (a cube's); a larger closure is a tolerance
artefact (near-parallel axes compose into small turns), and only the largest cyclic group found is kept."""


@dataclass(frozen=True)
class SymmetryParams:
    """How :func:`detect_symmetries` decides.

    samples : surface points drawn to test each rotation; the reference set is ``reference_factor`` times more.
    tolerance : allowed mean distance of the moved samples to the surface, as a fraction of the diameter, above
        the sampling's own mean spacing.
    far_factor : allowed 99.9th percentile of those distances, in units of the identity's largest.
    color_tolerance : allowed mean absolute RGB difference at the moved samples, 0-255.
    orders : the n of the n-fold rotations tried about each axis.
    probe_deg : angles, degrees, that a continuous axis must all pass (none a multiple of 360/n for the orders).
    shape_only : ignore the colours: the symmetries of the shape alone (a printed box has its box's); the samples
        are drawn as with colours, so the shape tests are the same ones.
    """

    samples: int = 4000
    reference_factor: int = 4
    tolerance: float = 0.004
    far_factor: float = 1.5
    color_tolerance: float = 10.0
    orders: tuple = (2, 3, 4, 5, 6, 8)
    probe_deg: tuple = (17.0, 49.0, 103.0)
    shape_only: bool = False

    def __post_init__(self):
        for name in ("samples", "reference_factor"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"{name}: expected a positive integer, got {value!r}")
        for name in ("tolerance", "color_tolerance", "far_factor"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise InputError(f"{name}: expected a positive number, got {value!r}")
        if not self.orders or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2
                                  for n in self.orders):
            raise InputError(f"orders: expected integers >= 2, got {self.orders!r}")
        if not self.probe_deg or not all(np.isfinite(a) and 0 < a % 360 for a in self.probe_deg):
            raise InputError(f"probe_deg: expected angles that are not multiples of 360, got {self.probe_deg!r}")
        if not isinstance(self.shape_only, (bool, np.bool_)):
            raise InputError(f"shape_only: expected a bool, got {self.shape_only!r}")

    @property
    def color_bar(self) -> float:
        """The mean RGB difference a symmetry may have: ``color_tolerance``, or infinity with ``shape_only``."""
        return float("inf") if self.shape_only else float(self.color_tolerance)


def surface_samples(mesh: Mesh, n: int, *, rng) -> tuple:
    """``n`` points drawn uniformly by area on the surface, with their colour.

    Returns
    -------
    points : ndarray (n, 3), float64, mm, object frame.
    colors : ndarray (n, 3), float64, RGB 0-255: the texture at the interpolated uv, else the interpolated
        vertex colours, else 204 (a plain mesh renders one colour).
    """
    rng = np.random.default_rng(rng)
    v = mesh.vertices.astype(np.float64)
    area = _face_areas(mesh)
    if not area.sum() > 0:
        raise InputError("mesh: expected a surface of positive area")
    face = rng.choice(len(area), size=n, p=area / area.sum())
    # Uniform barycentric coordinates: fold the unit square onto the triangle.
    a, b = rng.random(n), rng.random(n)
    fold = a + b > 1.0
    a[fold], b[fold] = 1.0 - a[fold], 1.0 - b[fold]
    w = np.stack([1.0 - a - b, a, b], axis=1)
    idx = mesh.faces[face]
    points = np.einsum("nk,nkd->nd", w, v[idx])
    return points, _colors(mesh, idx, w)


def _face_areas(mesh: Mesh) -> np.ndarray:
    """(F,) float64 mm^2, the area of each face."""
    tri = mesh.vertices.astype(np.float64)[mesh.faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _colors(mesh: Mesh, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(n, 3) float64 RGB 0-255 at the barycentric points ``w`` (n, 3) of the faces' vertices ``idx`` (n, 3)."""
    if mesh.texture is not None and mesh.uv is not None:
        uv = np.einsum("nk,nkd->nd", w, mesh.uv[idx].astype(np.float64)) % 1.0
        h, wd = mesh.texture.shape[:2]
        rows = np.clip(np.rint((1.0 - uv[:, 1]) * (h - 1)), 0, h - 1).astype(int)  # OpenGL v points up
        cols = np.clip(np.rint(uv[:, 0] * (wd - 1)), 0, wd - 1).astype(int)
        return mesh.texture[rows, cols].astype(np.float64)
    if mesh.vertex_colors is not None:
        return 255.0 * np.einsum("nk,nkd->nd", w, mesh.vertex_colors[idx].astype(np.float64))
    return np.full((len(w), 3), 204.0)


@dataclass(frozen=True)
class _Surface:
    """What every candidate rotation is tested against: probe samples (mm, RGB) and the reference's colours, the
    centroid c (3,) mm about which rotations turn, the bars of the mean and the 99.9th-percentile distance (mm)
    and the reference samples' grid (relative to the centroid)."""

    probe: np.ndarray
    probe_rgb: np.ndarray
    ref_rgb: np.ndarray
    centroid: np.ndarray
    limit_mm: float
    far_mm: float
    grid: "_Grid"

    def distances(self, R: np.ndarray, n: int = 0) -> tuple:
        """(n,) mm from each of the first ``n`` (0: all) probe samples turned by R (3, 3) about the centroid to
        the nearest reference sample (at most the grid's reach), and (n,) the absolute RGB difference to that
        sample's colour, mean over channels."""
        probe = self.probe[:n] if n else self.probe
        nn, d = self.grid.nearest((probe - self.centroid) @ R.T)
        rgb = np.abs(self.ref_rgb[nn] - self.probe_rgb[:len(probe)]).mean(axis=1)
        return d, rgb

    def keeps(self, R: np.ndarray, color_tolerance: float) -> bool:
        """Whether the rotation R (3, 3) maps the surface and its colours onto themselves."""
        # Most candidates fail by far: a few hundred samples (drawn at random, so any prefix is) reject them.
        d, rgb = self.distances(R, 256)
        if d.mean() > 2.0 * self.limit_mm or rgb.mean() > 2.0 * color_tolerance:
            return False
        d, rgb = self.distances(R)
        return bool(d.mean() < self.limit_mm and np.percentile(d, 99.9) < self.far_mm
                    and rgb.mean() < color_tolerance and np.percentile(rgb, 99) < 4.0 * color_tolerance)


class _Grid:
    """Reference points (m, 3) float64 mm bucketed in cubes of side ``reach`` mm, for exact nearest neighbours up
    to that distance (deterministic, unlike randomised trees, and far cheaper than brute force)."""

    def __init__(self, ref: np.ndarray, reach: float):
        self.reach = float(reach)
        cells = np.floor(ref / self.reach).astype(np.int64)
        # Two empty cells on every side: a point in the cells next to the samples' still has all 27 around it.
        self.low = cells.min(axis=0) - 2
        self.dims = cells.max(axis=0) - self.low + 3
        keys = self._keys(cells - self.low)
        self.order = np.argsort(keys, kind="stable")
        self.keys, self.ref = keys[self.order], ref[self.order]

    def _keys(self, c: np.ndarray) -> np.ndarray:
        return (c[:, 0] * self.dims[1] + c[:, 1]) * self.dims[2] + c[:, 2]

    def nearest(self, points: np.ndarray) -> tuple:
        """For ``points`` (n, 3) mm: the index (n,) of the nearest reference point and its distance (n,) mm;
        where none is within ``reach``, the distance is ``reach`` (and the index arbitrary)."""
        c = np.floor(points / self.reach).astype(np.int64) - self.low
        inside = np.all((c >= 1) & (c <= self.dims - 2), axis=1)  # the 27 cells around it exist
        best = np.full(len(points), self.reach ** 2)
        idx = np.zeros(len(points), dtype=np.int64)
        for offset in np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1]), -1).reshape(-1, 3):
            keys = self._keys(c + offset)
            lo = np.searchsorted(self.keys, keys, "left")
            count = np.where(inside, np.searchsorted(self.keys, keys, "right") - lo, 0)
            for j in range(int(count.max(initial=0))):
                sel = np.flatnonzero(count > j)
                d2 = np.sum((self.ref[lo[sel] + j] - points[sel]) ** 2, axis=1)
                closer = d2 < best[sel]
                best[sel[closer]], idx[sel[closer]] = d2[closer], lo[sel[closer]] + j
        return self.order[idx], np.sqrt(best)


def _surface(mesh: Mesh, params: SymmetryParams, rng) -> _Surface:
    ref, ref_rgb = surface_samples(mesh, params.samples * params.reference_factor, rng=rng)
    probe, probe_rgb = surface_samples(mesh, params.samples, rng=rng)
    centroid = ref.mean(axis=0)
    # A first reach of several sample spacings (sqrt(area / m)) finds the identity's distances: the sampling's
    # own spacing, which the bars are set above; the grid then reaches twice the far bar.
    spacing = np.sqrt(_face_areas(mesh).sum() / len(ref))
    own = _Surface(probe, probe_rgb, ref_rgb, centroid, 0.0, 0.0, _Grid(ref - centroid, 8.0 * spacing)) \
        .distances(np.eye(3))[0]
    limit = own.mean() + params.tolerance * float(mesh.diameter)
    far = params.far_factor * float(own.max())
    return _Surface(probe, probe_rgb, ref_rgb, centroid, limit, far, _Grid(ref - centroid, 2.0 * max(far, limit)))


def _candidate_axes(surface: _Surface) -> np.ndarray:
    """(m, 3) unit axes: the principal axes of the reference samples, each snapped to the frame's x, y or z within
    ``_SNAP_DEG`` (meshes are modelled along their frame's axes, and a square's principal axes in its plane are
    arbitrary), then those of x, y, z not already there."""
    centred = surface.grid.ref  # the reference samples, relative to the centroid: four times the probes
    _, vecs = np.linalg.eigh(centred.T @ centred)
    near = np.cos(np.radians(_SNAP_DEG))
    axes: list = []
    for a in list(vecs.T) + list(np.eye(3)):
        frame = np.eye(3)[int(np.argmax(np.abs(a)))]
        a = frame if abs(float(a @ frame)) > near else a
        if all(abs(float(a @ b)) < near for b in axes):
            axes.append(a)
    return np.array(axes)


def _perpendicular(axis: np.ndarray, axes: np.ndarray) -> list:
    """Candidate axes perpendicular to ``axis`` (within 2 degrees), the frame's first, else one made
    perpendicular."""
    out = sorted((a for a in axes if abs(float(a @ axis)) < np.sin(np.radians(2.0))),
                 key=lambda a: -float(np.abs(a).max()))
    if not out:
        helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
        p = np.cross(axis, helper)
        out = [p / np.linalg.norm(p)]
    return out


def _pose(R: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    """``obj_from_obj_sym`` (4, 4): the rotation R (3, 3) about the point ``centroid`` (3,) mm."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centroid - R @ centroid
    return T


def _group(generators: list, surface: _Surface, params: SymmetryParams) -> list:
    """The non-identity rotations (3, 3) the ``generators`` generate, each checked on the surface; when the
    closure outgrows :data:`_MAX_GROUP`, only the cyclic group of the first generator (the highest order)."""
    def known(R, group):
        return any(np.abs(R - G).max() < 1e-3 for G in group)

    group = [np.eye(3)]
    frontier = list(generators)
    while frontier:
        R = frontier.pop()
        if known(R, group) or not surface.keeps(R, params.color_bar):
            continue
        group.append(R)
        if len(group) > _MAX_GROUP:
            return _cyclic(generators[0])
        frontier += [R @ G for G in group] + [G @ R for G in group]
    return group[1:]


def _cyclic(R: np.ndarray) -> list:
    """R, R^2, ... up to (not including) the identity, (3, 3) each (R of finite order up to 12)."""
    out, P = [], R.copy()
    while np.abs(P - np.eye(3)).max() > 1e-6 and len(out) < 12:
        out.append(P)
        P = P @ R
    return out


def detect_symmetries(mesh: Mesh, params: SymmetryParams = SymmetryParams(), *, rng) -> tuple:
    """The symmetries of ``mesh`` (shape and appearance, or the shape alone with ``params.shape_only``), in BOP's
    form.

    Parameters
    ----------
    mesh : Mesh, mm.
    params : SymmetryParams.
    rng : numpy.random.Generator or seed, for the surface samples.

    Returns
    -------
    discrete : tuple of ndarray (4, 4), float64, t in mm (``symmetries_discrete``, identity excluded).
    continuous : tuple of :class:`~refpose_cv.bop.symmetry.ContinuousSymmetry` (at most one).
    """
    if not isinstance(mesh, Mesh):
        raise InputTypeError(f"mesh: expected a Mesh, got {type(mesh).__name__}")
    if not isinstance(params, SymmetryParams):
        raise InputTypeError(f"params: expected SymmetryParams, got {type(params).__name__}")
    surface = _surface(mesh, params, np.random.default_rng(rng))  # one stream: probe and reference differ
    axes = _candidate_axes(surface)
    c = surface.centroid
    for axis in axes:
        turns = rotations_about_axis(np.radians(np.asarray(params.probe_deg, dtype=np.float64)), axis)
        if all(surface.keeps(R, params.color_bar) for R in turns):
            flips = [rotations_about_axis(np.array([np.pi]), p)[0] for p in _perpendicular(axis, axes)]
            flip = next((R for R in flips if surface.keeps(R, params.color_bar)), None)
            discrete = () if flip is None else (_pose(flip, c),)
            return discrete, (ContinuousSymmetry(axis=tuple(axis.tolist()), offset=tuple(c.tolist())),)
    generators = []
    for axis in axes:  # the highest orders first, so that generators[0] is a best cyclic group
        for n in sorted(params.orders, reverse=True):
            R = rotations_about_axis(np.array([2.0 * np.pi / n]), axis)[0]
            if surface.keeps(R, params.color_bar):
                generators.append(R)
                break  # the largest order found about this axis generates the smaller ones it contains
    generators.sort(key=lambda R: -_order(R))
    return tuple(_pose(R, c) for R in _group(generators, surface, params)), ()


def _order(R: np.ndarray) -> int:
    """n of a rotation by 360/n degrees (3, 3)."""
    angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    return int(round(2.0 * np.pi / max(angle, 1e-9)))
