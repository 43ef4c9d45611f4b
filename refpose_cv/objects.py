"""The objects an estimator knows: meshes keyed by object id, loaded on first use."""

from __future__ import annotations

import time
from pathlib import Path

from .errors import ClosedError, InputError
from .mesh import Mesh, load_mesh

__all__ = ["ObjectCatalog", "CatalogEstimator", "bop_model_paths"]


def bop_model_paths(models_dir) -> dict:
    """``obj_id -> path`` of every ``obj_XXXXXX.ply`` in a BOP ``models`` folder."""
    models_dir = Path(models_dir)
    paths = sorted(models_dir.glob("obj_*.ply"))
    if not paths:
        raise InputError(f"models_dir: no obj_XXXXXX.ply files in {models_dir}")
    return {int(p.stem.split("_")[1]): p for p in paths}


class ObjectCatalog:
    """Meshes by object id.

    Parameters
    ----------
    meshes : a Mesh, a mesh path, or a dict ``obj_id -> Mesh | path`` (one object: its id is None).
    units : units of mesh files given by path ("mm", "cm" or "m").
    """

    def __init__(self, meshes, *, units: str = "mm"):
        items = dict(meshes) if isinstance(meshes, dict) else {None: meshes}
        if not items:
            raise InputError("meshes: expected at least one mesh")
        self._sources = items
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
            self._loaded[key] = m
        return m


class CatalogEstimator:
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

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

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
