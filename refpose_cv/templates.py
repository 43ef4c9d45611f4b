"""The template bank: N viewpoints of one mesh, rendered once and cached on disk.

Paper (Sec. 3, templates): N pre-rendered templates; N = 128 is the paper's best trade-off
(64 -> 33.9 AR, 128 -> 38.1, 256 -> 38.3); this project's default is N = 192 (``EstimatorConfig.n_templates``). Each template is a square crop of the render
around the object's silhouette, framed exactly as query crops are framed around their
detection, so that template and query are at the same scale. In-plane rotation is not in
the bank: the selector searches it explicitly on the query side.

What is cached is what selection needs (template poses, crop cameras and the selector's
features, a few MB). RGB and geometry G of the k selected templates are re-rendered on
demand (a few ms each), which keeps the cache small.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .atomic import write_npz_atomic
from .config import TemplateParams
from .constants import TEMPLATE_CROP_FOCAL_PX, TEMPLATE_CROP_MAX_VERTICES
from .crop import make_crop
from .errors import InputTypeError
from .geometry import project_points
from .mesh import Mesh
from .render import Light, Renderer, RenderOutput, shader_digest
from .viewpoints import template_poses

__all__ = ["TemplateBank", "build_template_bank", "level_features", "cache_key", "default_cache_dir", "TEMPLATE_LIGHT"]

log = logging.getLogger(__name__)

_RENDER_MEMO = 24  # template renders kept per bank (about 1 MB each)
_BUILD_BATCH = 16  # templates rendered at a time when a bank is built (bounds the peak memory)
TEMPLATE_LIGHT = Light(direction_cam=(0.3, 0.5, 1.0), ambient=0.5, diffuse=0.55, specular=0.05)


def default_cache_dir() -> Path:
    """The user's cache folder for template banks (``$XDG_CACHE_HOME/refpose-cv`` or ``~/.cache/refpose-cv``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "refpose-cv" / "templates"


@dataclass
class TemplateBank:
    """N templates of one mesh.

    cam_from_obj : (N, 4, 4) float64, template poses (mm).
    K : (N, 3, 3) float64, each template crop's camera.
    size : int, crop side S in pixels.
    features : dict of arrays from the selector (its ``template_features``).
    selector : str, the selector those features belong to.
    mesh_hash : str, the mesh's content hash.
    build_seconds : float, time spent rendering and featurising (0 when loaded from cache).
    """

    cam_from_obj: np.ndarray
    K: np.ndarray
    size: int
    features: dict
    selector: str
    mesh_hash: str
    build_seconds: float = 0.0
    from_cache: bool = False
    _renders: dict = field(default_factory=dict, repr=False)

    @property
    def n(self) -> int:
        """Number of templates N."""
        return len(self.cam_from_obj)

    def render(self, renderer: Renderer, mesh: Mesh, index: int) -> RenderOutput:
        """RGB, G, depth and mask of template ``index`` (re-rendered on demand, memoised)."""
        out = self._renders.pop(index, None)
        if out is None:
            out = renderer.render(mesh, self.cam_from_obj[index], self.K[index], (self.size, self.size), light=TEMPLATE_LIGHT)
            if len(self._renders) >= _RENDER_MEMO:
                self._renders.pop(next(iter(self._renders)))  # least recently used
        self._renders[index] = out
        return out


def cache_key(mesh: Mesh, selector, params: TemplateParams) -> str:
    """The cache key of a template bank: a hash of every value the cached poses, cameras and features depend on.

    The mesh's content, the bank's parameters, the template light, the crop-framing constants, the
    viewpoints themselves (unit distance), the shaders and the selector's name (its ``cache_name`` where its
    features are another selector's) and ``cache_params()`` (its features' version). Changing any of them changes
    the key; nothing is bumped by hand.
    """
    viewpoints = template_poses(int(params.n_templates), np.zeros(3), 1.0)
    inputs = {
        "mesh": mesh.content_hash,
        "params": asdict(params),
        "light": asdict(TEMPLATE_LIGHT),
        "crop_focal_px": float(TEMPLATE_CROP_FOCAL_PX),
        "crop_max_vertices": int(TEMPLATE_CROP_MAX_VERTICES),
        "viewpoints": hashlib.sha1(np.ascontiguousarray(viewpoints.round(9)).tobytes()).hexdigest(),
        "shaders": shader_digest(),
        "selector": getattr(selector, "cache_name", selector.name),
        "selector_params": getattr(selector, "cache_params", lambda: {})(),
        "stored": ["cam_from_obj", "K", "feat_*"],
    }
    text = json.dumps(inputs, sort_keys=True, default=repr)
    return hashlib.sha1(text.encode()).hexdigest()[:20]


def _template_crops(mesh: Mesh, poses: np.ndarray, *, size: int, enlarge: float) -> np.ndarray:
    """Per-template crop cameras (N, 3, 3), framing each silhouette as a query crop frames its box."""
    f0 = TEMPLATE_CROP_FOCAL_PX
    K0 = np.array([[f0, 0.0, 0.0], [0.0, f0, 0.0], [0.0, 0.0, 1.0]])
    Ks = np.empty((len(poses), 3, 3))
    pts = mesh.vertices.astype(np.float64)
    if len(pts) > TEMPLATE_CROP_MAX_VERTICES:
        pts = pts[:: len(pts) // TEMPLATE_CROP_MAX_VERTICES + 1]
    for i, pose in enumerate(poses):
        uv = project_points(pts, pose, K0)
        lo, hi = uv.min(0), uv.max(0)
        bbox = [lo[0], lo[1], hi[0] - lo[0] + 1.0, hi[1] - lo[1] + 1.0]
        Ks[i] = make_crop(bbox, K0, size=size, enlarge=enlarge).K
    return Ks


def build_template_bank(
    mesh: Mesh,
    renderer: Renderer,
    selector,
    params: TemplateParams = TemplateParams(),
    *,
    cache_dir: Optional[os.PathLike] = None,
    use_cache: bool = True,
    on_render: Optional[Callable[[int, RenderOutput], None]] = None,
) -> TemplateBank:
    """Render and featurise N templates of ``mesh``, or load them from the cache.

    Parameters
    ----------
    mesh : Mesh (mm).
    renderer : Renderer, reused.
    selector : a :class:`~refpose_cv.selection.TemplateSelector`; its features are cached.
    params : :class:`~refpose_cv.config.TemplateParams`: N (paper: 128), crop side S (paper: 256), enlarge
        (must match the query crops), camera distance in diameters; ``EstimatorConfig.template_params()``.
    cache_dir : folder of the cache; :func:`default_cache_dir` when None.
    use_cache : read and write the cache.
    on_render : called with (template index, its :class:`~refpose_cv.render.RenderOutput`) for every template
        rendered while the bank is built (never for a bank read from the cache), so that another product of the
        templates (their keypoints, :class:`~refpose_cv.keypoints.TemplateKeypointCollector`) reuses the renders.
    """
    if not isinstance(params, TemplateParams):
        raise InputTypeError(f"params: expected TemplateParams, got {type(params).__name__}")
    key = cache_key(mesh, selector, params)
    size = int(params.size)
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"{mesh.name}-{key}.npz"
    if use_cache and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                feats = {k[5:]: z[k] for k in z.files if k.startswith("feat_")}
                return TemplateBank(z["cam_from_obj"], z["K"], size, feats, selector.name, mesh.content_hash,
                                    from_cache=True)
        except (OSError, ValueError, KeyError) as exc:
            log.warning("template cache %s unreadable (%s); rebuilding", path, exc)
    t0 = time.perf_counter()
    distance = float(params.distance_diameters) * mesh.diameter
    poses = template_poses(int(params.n_templates), mesh.center, distance)
    Ks = _template_crops(mesh, poses, size=size, enlarge=params.enlarge)
    rgbs, masks = _render_templates(mesh, renderer, poses, Ks, size, on_render)
    feats = selector.template_features(rgbs, masks)
    bank = TemplateBank(poses, Ks, size, feats, selector.name, mesh.content_hash,
                        build_seconds=time.perf_counter() - t0)
    if use_cache:
        _save_atomic(path, bank)
    return bank


def level_features(
    bank: TemplateBank,
    mesh: Mesh,
    renderer: Renderer,
    selector,
    params: TemplateParams,
    levels,
    *,
    cache_dir: Optional[os.PathLike] = None,
    use_cache: bool = True,
) -> dict:
    """The selector's template features at resolution levels s > 1 (resolution matching, :mod:`refpose_cv.resolution`).

    Each level's features are cached like a bank's (the key adds the level). Levels missing from the cache are
    featurised together from one rendering of ``bank``'s templates. Returns ``{level: features}``; a level
    of 1 is ``bank.features`` itself.
    """
    from .resolution import LevelSelector

    out, todo = {}, []
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    for level in levels:
        if float(level) == 1.0:
            out[1.0] = bank.features
            continue
        wrapped = LevelSelector(selector, level)
        path = folder / f"{mesh.name}-{cache_key(mesh, wrapped, params)}.npz"
        if use_cache and path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    out[float(level)] = {k[5:]: z[k] for k in z.files if k.startswith("feat_")}
                continue
            except (OSError, ValueError, KeyError) as exc:
                log.warning("template cache %s unreadable (%s); rebuilding", path, exc)
        todo.append((wrapped, path))
    if todo:
        rgbs, masks = _render_templates(mesh, renderer, bank.cam_from_obj, bank.K, bank.size)
        for wrapped, path in todo:
            feats = wrapped.template_features(rgbs, masks)
            out[wrapped.level] = feats
            if use_cache:
                _save_atomic(path, TemplateBank(bank.cam_from_obj, bank.K, bank.size, feats, wrapped.name,
                                                mesh.content_hash))
    return out


def _render_templates(mesh: Mesh, renderer: Renderer, poses: np.ndarray, Ks: np.ndarray, size: int,
                      on_render: Optional[Callable] = None) -> tuple:
    """RGB (N, S, S, 3) uint8 and masks (N, S, S) bool of the templates, rendered ``_BUILD_BATCH`` at a time:
    a render also holds G and depth (about 1 MB at 256 px), which the features do not need (``on_render``,
    when given, sees each whole render before it is dropped)."""
    rgbs = np.empty((len(poses), size, size, 3), np.uint8)
    masks = np.empty((len(poses), size, size), bool)
    for start in range(0, len(poses), _BUILD_BATCH):
        stop = min(start + _BUILD_BATCH, len(poses))
        for i, r in enumerate(renderer.render_many(mesh, list(poses[start:stop]), Ks[start:stop], (size, size),
                                                   light=TEMPLATE_LIGHT), start):
            rgbs[i], masks[i] = r.rgb, r.mask
            if on_render is not None:
                on_render(i, r)
    return rgbs, masks


def _save_atomic(path: Path, bank: TemplateBank) -> None:
    arrays = {"cam_from_obj": bank.cam_from_obj, "K": bank.K, **{f"feat_{k}": v for k, v in bank.features.items()}}
    try:
        write_npz_atomic(path, arrays)
    except OSError as exc:  # a read-only cache must not stop estimation
        log.warning("could not write template cache %s: %s", path, exc)
