"""The objects an estimator knows: meshes keyed by object id, loaded on first use."""

from __future__ import annotations

import os
import time
from pathlib import Path

from .closing import Closing
from .errors import ClosedError, InputError, InputTypeError
from .decimate import for_rendering
from .mesh import UNIT_SCALE_TO_MM, Mesh, check_mesh_path, load_mesh

__all__ = ["ObjectCatalog", "CatalogEstimator", "bop_model_paths"]


def bop_model_paths(models_dir) -> dict:
    """``obj_id -> path`` of every ``obj_XXXXXX.ply`` in a BOP ``models`` folder."""
    models_dir = Path(models_dir)
    paths = sorted(models_dir.glob("obj_*.ply"))
    if not paths:
        raise InputError(f"models_dir: no obj_XXXXXX.ply files in {models_dir}")
    return {int(p.stem.split("_")[1]): p for p in paths}


def _check_source(src, argname: str):
    """A Mesh, or the path of an existing mesh file with a supported extension; raises naming ``argname``."""
    if isinstance(src, Mesh):
        return src
    if not isinstance(src, (str, os.PathLike)):
        raise InputTypeError(
            f"{argname}: expected a Mesh or a mesh file path (str or os.PathLike), got {type(src).__name__}"
        )
    check_mesh_path(src, argname=argname)
    return src


class ObjectCatalog:
    """Meshes by object id.

    Parameters
    ----------
    meshes : a Mesh, a mesh path (str or os.PathLike), or a dict ``obj_id -> Mesh | path``
        (one object: its id is None). Lists and tuples are refused with a :class:`InputTypeError`
        rather than numbered silently: pass ``dict(enumerate(paths, 1))`` to number them 1..n.
        Paths are checked (the file exists, its extension is supported) here; the files are read
        on first use.
    units : units of mesh files given by path ("mm", "cm" or "m").
    """

    def __init__(self, meshes, *, units: str = "mm"):
        if isinstance(meshes, (list, tuple)):
            raise InputTypeError(
                f"meshes: got a {type(meshes).__name__} of {len(meshes)}; pass a dict obj_id -> Mesh | path "
                "(for ids 1..n: dict(enumerate(paths, 1))), or a single Mesh or path"
            )
        if meshes is None or not isinstance(meshes, (dict, Mesh, str, os.PathLike)):
            raise InputTypeError(
                f"meshes: expected a Mesh, a mesh file path or a dict obj_id -> Mesh | path, got {type(meshes).__name__}"
            )
        items = dict(meshes) if isinstance(meshes, dict) else {None: meshes}
        if not items:
            raise InputError("meshes: expected at least one mesh, got an empty dict")
        self._sources = {k: _check_source(v, "meshes" if k is None else f"meshes[{k!r}]") for k, v in items.items()}
        if units not in UNIT_SCALE_TO_MM:
            raise InputError(f"mesh_units: expected one of {sorted(UNIT_SCALE_TO_MM)}, got {units!r}")
        self._units = units
        self._loaded: dict = {}

    @property
    def ids(self) -> list:
        return list(self._sources)

    def resolve(self, obj_id):
        """The catalogue key of ``obj_id`` (``None`` is fine with one object; "7" finds 7)."""
        if obj_id in self._sources:
            return obj_id
        if obj_id is None and len(self._sources) == 1:
            return next(iter(self._sources))
        if obj_id is not None and str(obj_id).isdigit() and int(obj_id) in self._sources:
            return int(obj_id)
        raise InputError(f"obj_id: {obj_id!r} is not one of the estimator's objects {list(self._sources)}")

    def mesh(self, obj_id=None) -> Mesh:
        """The mesh of ``obj_id`` (read from disk on first use)."""
        key = self.resolve(obj_id)
        m = self._loaded.get(key)
        if m is None:
            src = self._sources[key]
            m = src if isinstance(src, Mesh) else load_mesh(src, units=self._units, argname=f"mesh of obj_id {key}")
            m = for_rendering(m)  # dense scans: a clustered copy, far below a pixel at template scale
            self._loaded[key] = m
        return m


class CatalogEstimator(Closing):
    """What every estimator of this project shares: its objects and its renderer.

    Subclasses call :meth:`_init_catalog` from their constructor and may extend :meth:`close`.
    Usable as a context manager; ``close()`` frees the GL context when the estimator owns it.
    """

    def _init_catalog(self, meshes, *, mesh_units: str, renderer) -> None:
        from .render import Renderer

        self._objects = ObjectCatalog(meshes, units=mesh_units)
        self._own_renderer = renderer is None
        self._renderer = renderer or Renderer()

    @classmethod
    def from_bop_models(cls, models_dir, **kwargs):
        """All ``obj_XXXXXX.ply`` of a BOP ``models`` folder, keyed by integer obj_id (loaded lazily)."""
        return cls(bop_model_paths(models_dir), **kwargs)

    def close(self) -> None:
        """Free the GL context (when owned). Safe to call twice."""
        if self._own_renderer and self._renderer is not None:
            self._renderer.close()
        self._renderer = None

    @property
    def renderer(self):
        """The estimator's :class:`~refpose_cv.render.Renderer` (for overlays and evaluation in the same GL context)."""
        return self._renderer

    @property
    def object_ids(self) -> list:
        return self._objects.ids

    def mesh(self, obj_id=None) -> Mesh:
        """The mesh of ``obj_id`` (loaded on first use)."""
        return self._objects.mesh(obj_id)

    def _resolve_id(self, obj_id):
        return self._objects.resolve(obj_id)

    def _check_open(self) -> None:
        """:class:`~refpose_cv.errors.ClosedError` once :meth:`close` has run."""
        if self._renderer is None:
            raise ClosedError(f"{type(self).__name__}: used after close()")

    def _object(self, obj_id) -> tuple:
        """(key, mesh, templates, seconds spent) of ``obj_id``: loading and template building happen on first use,
        and the subclass' ``template_bank`` says what its templates are."""
        key = self._resolve_id(obj_id)
        t0 = time.perf_counter()
        mesh, bank = self.mesh(key), self.template_bank(key)
        return key, mesh, bank, time.perf_counter() - t0
