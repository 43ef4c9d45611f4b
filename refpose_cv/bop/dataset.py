"""Reading datasets in the BOP format (``docs/bop_datasets_format.md`` of the BOP toolkit).

Layout read here (``DATASET`` is e.g. ``lmo``, ``SPLIT`` e.g. ``test``, ``val``, ``test_primesense``)::

    DATASET/camera.json                     width, height, fx, fy, cx, cy, depth_scale
    DATASET/models/models_info.json         per object: diameter (mm), symmetries_discrete, symmetries_continuous
    DATASET/models/obj_OBJ_ID.ply           meshes in mm (models_eval/ preferred for evaluation, as BOP does)
    DATASET/test_targets_bop19.json         [{scene_id, im_id, obj_id, inst_count}, ...]
    DATASET/SPLIT/SCENE_ID/                 6-digit scene folders
        scene_camera.json                   per image: cam_K (row-major), depth_scale
        scene_gt.json                       per image: [{obj_id, cam_R_m2c (row-major), cam_t_m2c (mm)}, ...]
        scene_gt_info.json                  per GT instance: bbox_obj, bbox_visib, px_count_visib, visib_fract
        rgb/ or gray/IM_ID.png|jpg          6-digit names
        depth/IM_ID.png                     uint16; value * depth_scale = mm (optional: RGB-only data)
        mask_visib/IM_ID_GT_ID.png          visible mask of each GT instance (optional)

Poses are BOP's ``cam_R_m2c`` / ``cam_t_m2c``, i.e. ``cam_from_obj`` (``x_cam = R @ x_obj + t``, mm).
Everything is read on request: :func:`read_bop_dataset` reads the dataset-level files and lists the
scenes; :meth:`BopDataset.load_scene` reads one scene's JSON files; images are read by :class:`BopImage`.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Iterator, Mapping, Optional, Sequence

import numpy as np

from ..geometry import make_pose
from ..errors import DatasetError, ImageError
from .symmetry import ContinuousSymmetry

log = logging.getLogger(__name__)

__all__ = [
    "CameraInfo",
    "ContinuousSymmetry",
    "ModelInfo",
    "GtInstance",
    "BopImage",
    "BopScene",
    "BopTarget",
    "BopDataset",
    "read_bop_dataset",
    "read_targets",
    "targets_from_gt",
    "TARGETS_BOP19",
]

TARGETS_BOP19 = "test_targets_bop19.json"
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
_DEPTH_EXTS = (".png", ".tif", ".tiff")


# -- records ------------------------------------------------------------------------------
def _frozen_array(a, dtype=np.float64, shape=None) -> np.ndarray:
    a = np.array(a, dtype=dtype)
    if shape is not None:
        a = a.reshape(shape)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class CameraInfo:
    """Dataset-wide camera (``camera.json``).

    Attributes
    ----------
    width, height : int, pixels.
    K : ndarray of shape (3, 3), float64.
    depth_scale : float, mm per depth-image unit (1.0 when the file has none).
    """

    width: int
    height: int
    K: np.ndarray
    depth_scale: float = 1.0


@dataclass(frozen=True, eq=False)
class ModelInfo:
    """One entry of ``models_info.json``.

    Attributes
    ----------
    obj_id : int.
    diameter : float, mm (largest distance between two vertices).
    symmetries_discrete : tuple of ndarray (4, 4), float64, t in mm; ``obj_from_obj_sym``.
    symmetries_continuous : tuple of :class:`ContinuousSymmetry`.
    """

    obj_id: int
    diameter: float
    symmetries_discrete: tuple = ()
    symmetries_continuous: tuple = ()

    @property
    def is_symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)


@dataclass(frozen=True, eq=False)
class GtInstance:
    """One ground-truth object instance of an image (``scene_gt.json`` + ``scene_gt_info.json``).

    Attributes
    ----------
    gt_id : int, index of the instance in the image's ``scene_gt`` list (names ``mask_visib`` files).
    obj_id : int.
    R : ndarray of shape (3, 3), float64; rotation of ``cam_from_obj``.
    t : ndarray of shape (3,), float64, mm; translation of ``cam_from_obj``.
    visib_fract : float or None, visible fraction of the silhouette (None without ``scene_gt_info.json``).
    px_count_visib : int or None, visible pixels.
    bbox_visib, bbox_obj : (x, y, w, h) ints or None, pixels; boxes of the visible and the full silhouette.
    """

    gt_id: int
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    visib_fract: Optional[float] = None
    px_count_visib: Optional[int] = None
    bbox_visib: Optional[tuple] = None
    bbox_obj: Optional[tuple] = None

    @property
    def cam_from_obj(self) -> np.ndarray:
        """(4, 4) float64, mm."""
        return make_pose(self.R, self.t)


@dataclass(frozen=True, eq=False)
class BopImage:
    """One image of a scene with its camera, ground truth and file paths.

    Attributes
    ----------
    scene_id, im_id : int.
    K : ndarray of shape (3, 3), float64.
    depth_scale : float, mm per depth unit.
    width, height : int, pixels (from ``camera.json``).
    gt : tuple of :class:`GtInstance` (empty when the scene has no ``scene_gt.json``).
    rgb_path : Path or None, the colour (``rgb/``) or grey (``gray/``) image.
    depth_path : Path or None; None for RGB-only data.
    mask_visib_dir : Path or None.
    """

    scene_id: int
    im_id: int
    K: np.ndarray
    depth_scale: float
    width: int
    height: int
    gt: tuple = ()
    rgb_path: Optional[Path] = None
    depth_path: Optional[Path] = None
    mask_visib_dir: Optional[Path] = None

    @property
    def has_depth(self) -> bool:
        return self.depth_path is not None

    def load_rgb(self) -> np.ndarray:
        """The image as uint8 BGR (H, W, 3) (grey images are replicated to three channels).

        A missing, truncated or corrupt file raises :class:`~refpose_cv.errors.ImageError` naming it.
        """
        from ..imagefile import read_image_file

        if self.rgb_path is None:
            raise DatasetError(f"scene {self.scene_id} image {self.im_id}: no rgb/ or gray/ image file")
        return read_image_file(self.rgb_path, name=f"scene {self.scene_id} image {self.im_id}")

    def load_depth(self) -> np.ndarray:
        """Depth in mm, float32 (H, W), 0 = no data (the stored values times ``depth_scale``)."""
        import cv2

        from ..imagefile import read_image_file

        if self.depth_path is None:
            raise DatasetError(
                f"scene {self.scene_id} image {self.im_id}: no depth image (depth/{self.im_id:06d}.png); "
                "the dataset is RGB-only"
            )
        raw = read_image_file(self.depth_path, name=f"scene {self.scene_id} depth {self.im_id}", flags=cv2.IMREAD_ANYDEPTH)
        # float32 product, as the BOP toolkit computes it (load as float32, then scale in place).
        return raw.astype(np.float32) * np.float32(self.depth_scale)

    def mask_visib_path(self, gt_id: int) -> Path:
        """Path of ``mask_visib/{im_id:06d}_{gt_id:06d}.png``."""
        if self.mask_visib_dir is None:
            raise DatasetError(f"scene {self.scene_id}: no mask_visib/ folder")
        return self.mask_visib_dir / f"{self.im_id:06d}_{gt_id:06d}.png"

    def load_mask_visib(self, gt_id: int) -> np.ndarray:
        """Visible mask of GT instance ``gt_id``, bool (H, W)."""
        import cv2

        from ..imagefile import read_image_file

        path = self.mask_visib_path(gt_id)
        try:
            m = read_image_file(path, name=f"mask_visib of GT instance {gt_id}", flags=cv2.IMREAD_UNCHANGED)
        except ImageError as exc:
            raise DatasetError(f"missing, unreadable or damaged mask file {path}: {exc}") from exc
        return m > 0


@dataclass(frozen=True, eq=False)
class BopScene:
    """One scene folder.

    Attributes
    ----------
    scene_id : int.
    path : Path.
    images : mapping im_id -> :class:`BopImage`, in increasing im_id.
    has_gt : bool, ``scene_gt.json`` exists.
    has_gt_info : bool, ``scene_gt_info.json`` exists.
    image_errors : mapping im_id -> reason, images left out of ``images`` because their records are broken
        (a non-numeric box, a missing ground-truth entry, ...): one bad record fails its own image only.
    """

    scene_id: int
    path: Path
    images: Mapping[int, BopImage]
    has_gt: bool
    has_gt_info: bool
    image_errors: Mapping[int, str] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class BopTarget:
    """One estimation target of ``test_targets_bop19.json``: find ``inst_count`` instances of ``obj_id``."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass(frozen=True, eq=False)
class BopDataset:
    """A BOP dataset split; built by :func:`read_bop_dataset`.

    Attributes
    ----------
    root : Path, the dataset folder (e.g. ``.../lmo``).
    split : str, the split folder name (``test``, ``val``, ``test_primesense``...).
    camera : :class:`CameraInfo`.
    models_info : mapping obj_id -> :class:`ModelInfo`.
    models_dir : Path, ``models/``.
    eval_models_dir : Path, ``models_eval/`` when present (BOP evaluates on those), else ``models/``.
    scene_ids : tuple of int, the 6-digit scene folders of the split, sorted.
    """

    root: Path
    split: str
    camera: CameraInfo
    models_info: Mapping[int, ModelInfo]
    models_dir: Path
    eval_models_dir: Path
    scene_ids: tuple

    @property
    def name(self) -> str:
        """The dataset's folder name (``lmo``, ``tless``...)."""
        return self.root.name

    @property
    def split_dir(self) -> Path:
        return self.root / self.split

    @property
    def obj_ids(self) -> tuple:
        return tuple(sorted(self.models_info))

    @property
    def targets_path(self) -> Path:
        """``DATASET/test_targets_bop19.json``."""
        return self.root / TARGETS_BOP19

    def model_path(self, obj_id: int, *, for_eval: bool = False) -> Path:
        """Mesh file ``obj_{obj_id:06d}.ply`` of ``models/`` (or of :attr:`eval_models_dir` with ``for_eval``)."""
        folder = self.eval_models_dir if for_eval else self.models_dir
        path = folder / f"obj_{int(obj_id):06d}.ply"
        if not path.is_file():
            raise DatasetError(f"missing model file {path} (obj_id {obj_id})")
        return path

    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{int(scene_id):06d}"

    def load_scene(self, scene_id: int) -> BopScene:
        """Read one scene's ``scene_camera.json``, ``scene_gt.json`` and ``scene_gt_info.json``."""
        return _read_scene(self, int(scene_id))

    def iter_scenes(self) -> Iterator[BopScene]:
        for scene_id in self.scene_ids:
            yield self.load_scene(scene_id)

    def load_targets(self, path=None) -> tuple:
        """Targets of ``path`` (default :attr:`targets_path`) as a tuple of :class:`BopTarget`."""
        return read_targets(self.targets_path if path is None else path)


# -- JSON helpers -------------------------------------------------------------------------
def _load_json(path: Path, what: str):
    if not path.is_file():
        raise DatasetError(f"missing {what}: {path}")
    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"could not parse {what} {path}: {exc}") from exc


def _field(entry, key: str, where: str):
    if not isinstance(entry, Mapping) or key not in entry:
        raise DatasetError(f"{where}: missing field {key!r}")
    return entry[key]


def _numbers(value, n: int, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: expected {n} numbers, got {value!r}") from exc
    if a.size != n or not np.all(np.isfinite(a)):
        raise DatasetError(f"{where}: expected {n} finite numbers, got {a.size} values")
    return a


def _number(value, where: str) -> float:
    # math.isfinite of an int beyond float range raises OverflowError (np.isfinite a TypeError): bound it first.
    if (isinstance(value, bool) or not isinstance(value, (int, float)) or not abs(value) < 1e300
            or not math.isfinite(value)):
        raise DatasetError(f"{where}: expected a finite number, got {value!r:.60}")
    return float(value)


def _int_key(key: str, where: str) -> int:
    try:
        return int(key)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: expected integer keys (image or object ids), got {key!r}") from exc


# -- dataset-level files -------------------------------------------------------------------
def _scalar(entry, key: str, where: str, *, integer: bool = False) -> float:
    """Field ``key`` of ``entry``: a finite number (a positive integer when ``integer``); DatasetError naming it."""
    value = _number(_field(entry, key, where), f"{where}: field {key!r}")
    if integer:
        if not (value.is_integer() and value > 0):
            raise DatasetError(f"{where}: field {key!r} must be a positive integer, got {value:g}")
        return int(value)
    return value


def _read_camera(path: Path) -> CameraInfo:
    c = _load_json(path, "camera file")
    where = str(path)
    fx, fy, cx, cy = (_scalar(c, k, where) for k in ("fx", "fy", "cx", "cy"))
    if fx <= 0 or fy <= 0:
        raise DatasetError(f"{where}: focal lengths fx, fy must be positive, got {fx:g}, {fy:g}")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    K.setflags(write=False)
    return CameraInfo(
        width=_scalar(c, "width", where, integer=True),
        height=_scalar(c, "height", where, integer=True),
        K=K,
        depth_scale=_scalar(c, "depth_scale", where) if "depth_scale" in c else 1.0,
    )


def _read_models_info(path: Path) -> Mapping[int, ModelInfo]:
    raw = _load_json(path, "models info file")
    if not isinstance(raw, Mapping):
        raise DatasetError(f"{path}: expected an object mapping obj_id to model info")
    infos = {}
    for key, entry in raw.items():
        obj_id = _int_key(key, str(path))
        where = f"{path} obj {obj_id}"
        diameter = float(_field(entry, "diameter", where))
        if not (np.isfinite(diameter) and diameter > 0):
            raise DatasetError(f"{where}: diameter must be positive (mm), got {diameter}")
        disc = tuple(
            _frozen_array(_numbers(s, 16, f"{where} symmetries_discrete[{k}]"), shape=(4, 4))
            for k, s in enumerate(entry.get("symmetries_discrete", ()))
        )
        cont = tuple(
            ContinuousSymmetry(
                axis=tuple(_numbers(_field(s, "axis", f"{where} symmetries_continuous[{k}]"), 3, where)),
                offset=tuple(_numbers(_field(s, "offset", f"{where} symmetries_continuous[{k}]"), 3, where)),
            )
            for k, s in enumerate(entry.get("symmetries_continuous", ()))
        )
        infos[obj_id] = ModelInfo(obj_id, diameter, disc, cont)
    return MappingProxyType(dict(sorted(infos.items())))


def _scene_ids(split_dir: Path) -> tuple:
    return tuple(sorted(int(p.name) for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()))


def read_bop_dataset(root, split: str = "test") -> BopDataset:
    """Open a BOP dataset split.

    Parameters
    ----------
    root : str or os.PathLike
        The dataset folder (holding ``camera.json``, ``models/`` and the split folders).
    split : str
        Split folder name: ``test``, ``val``, ``train_pbr``, ``test_primesense``...

    Returns
    -------
    BopDataset

    Raises
    ------
    DatasetError
        The folder, ``camera.json``, ``models/models_info.json`` or the split folder is missing or malformed;
        the message names the file or field.
    """
    root = Path(os.fspath(root)).expanduser()
    if not root.is_dir():
        raise DatasetError(f"dataset folder not found: {root}")
    models_dir = root / "models"
    eval_dir = root / "models_eval"
    # BOP evaluates with models_eval/ (uniformly resampled) when the dataset ships it.
    info_dir = models_dir if (models_dir / "models_info.json").is_file() or not eval_dir.is_dir() else eval_dir
    models_info = _read_models_info(info_dir / "models_info.json")
    split_dir = root / split
    if not split_dir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name not in ("models", "models_eval"))
        raise DatasetError(f"split folder not found: {split_dir} (folders in {root}: {', '.join(found) or 'none'})")
    return BopDataset(
        root=root,
        split=split,
        camera=_read_camera(root / "camera.json"),
        models_info=models_info,
        models_dir=models_dir,
        eval_models_dir=eval_dir if eval_dir.is_dir() else models_dir,
        scene_ids=_scene_ids(split_dir),
    )


# -- scenes ------------------------------------------------------------------------------
def _index_files(folder: Path, exts: Sequence[str]) -> dict:
    """``{im_id: path}`` of the 6-digit files of ``folder`` (one directory listing, not one stat per image)."""
    out = {}
    if not folder.is_dir():
        return out
    for name in os.listdir(folder):
        stem, ext = os.path.splitext(name)
        if ext.lower() in exts and stem.isdigit():
            out.setdefault(int(stem), folder / name)
    return out


def _read_gt(path: Path, im_key: str, entries, infos) -> tuple:
    where = f"{path} image {im_key}"
    if not isinstance(entries, list):
        raise DatasetError(f"{where}: expected a list of ground-truth instances")
    if infos is not None and len(infos) != len(entries):
        raise DatasetError(
            f"{where}: scene_gt_info.json has {len(infos)} instances, scene_gt.json has {len(entries)}"
        )
    gts = []
    for gt_id, e in enumerate(entries):
        w = f"{where} instance {gt_id}"
        info = infos[gt_id] if infos is not None else {}
        if not isinstance(info, Mapping):
            raise DatasetError(f"{w}: scene_gt_info.json entry must be an object, got {info!r:.60}")
        visib = info.get("visib_fract")
        px = info.get("px_count_visib")
        bb_v, bb_o = info.get("bbox_visib"), info.get("bbox_obj")
        gts.append(GtInstance(
            gt_id=gt_id,
            obj_id=int(_number(_field(e, "obj_id", w), f"{w} obj_id")),
            R=_frozen_array(_numbers(_field(e, "cam_R_m2c", w), 9, f"{w} cam_R_m2c"), shape=(3, 3)),
            t=_frozen_array(_numbers(_field(e, "cam_t_m2c", w), 3, f"{w} cam_t_m2c")),
            visib_fract=None if visib is None else _number(visib, f"{w} visib_fract"),
            px_count_visib=None if px is None else int(_number(px, f"{w} px_count_visib")),
            bbox_visib=None if bb_v is None else tuple(int(v) for v in _numbers(bb_v, 4, f"{w} bbox_visib")),
            bbox_obj=None if bb_o is None else tuple(int(v) for v in _numbers(bb_o, 4, f"{w} bbox_obj")),
        ))
    return tuple(gts)


def _read_scene(ds: BopDataset, scene_id: int) -> BopScene:
    sdir = ds.scene_dir(scene_id)
    if not sdir.is_dir():
        raise DatasetError(f"scene folder not found: {sdir}")
    cam_path = sdir / "scene_camera.json"
    cams = _load_json(cam_path, "scene camera file")
    if not isinstance(cams, Mapping):
        raise DatasetError(f"{cam_path}: expected an object mapping image ids to cameras")
    gt_path, info_path = sdir / "scene_gt.json", sdir / "scene_gt_info.json"
    scene_gt = _load_json(gt_path, "ground-truth file") if gt_path.is_file() else None
    scene_info = _load_json(info_path, "ground-truth info file") if info_path.is_file() else None
    for path, content in ((gt_path, scene_gt), (info_path, scene_info)):
        if content is not None and not isinstance(content, Mapping):
            raise DatasetError(f"{path}: expected an object mapping image ids to lists of instances")
    rgb = _index_files(sdir / "rgb", _IMAGE_EXTS) or _index_files(sdir / "gray", _IMAGE_EXTS)
    depth = _index_files(sdir / "depth", _DEPTH_EXTS)
    images, errors = {}, {}
    for key in sorted(cams, key=lambda k: _int_key(k, str(cam_path))):
        # A broken record fails its own image only: it is listed in image_errors, the others are read.
        try:
            images[int(key)] = _read_image_record(ds, sdir, key, cams[key], scene_gt, scene_info, rgb, depth)
        except DatasetError as exc:
            log.warning("scene %d image %s is left out: %s", scene_id, key, exc)
            errors[int(key)] = str(exc)
    return BopScene(scene_id, sdir, MappingProxyType(images), scene_gt is not None, scene_info is not None,
                    MappingProxyType(errors))


def _read_image_record(ds: BopDataset, sdir: Path, key: str, cam, scene_gt, scene_info, rgb: dict,
                       depth: dict) -> BopImage:
    """The BopImage of image ``key`` of a scene from its scene's parsed JSON files (DatasetError when broken)."""
    cam_path, gt_path, info_path = sdir / "scene_camera.json", sdir / "scene_gt.json", sdir / "scene_gt_info.json"
    mask_dir = sdir / "mask_visib"
    im_id = int(key)
    if not isinstance(cam, Mapping):
        raise DatasetError(f"{cam_path} image {key}: expected an object with cam_K and depth_scale")
    K = cam.get("cam_K")
    K = ds.camera.K if K is None else _frozen_array(_numbers(K, 9, f"{cam_path} image {key} cam_K"), shape=(3, 3))
    depth_scale = cam.get("depth_scale", ds.camera.depth_scale)
    gt = ()
    if scene_gt is not None:
        if key not in scene_gt:
            raise DatasetError(f"{gt_path}: no entry for image {im_id} (listed in {cam_path.name})")
        infos = None
        if scene_info is not None:
            if key not in scene_info:
                raise DatasetError(f"{info_path}: no entry for image {im_id} (listed in {cam_path.name})")
            infos = scene_info[key]
        gt = _read_gt(gt_path, key, scene_gt[key], infos)
    return BopImage(
        scene_id=int(sdir.name),
        im_id=im_id,
        K=K,
        depth_scale=_number(depth_scale, f"{cam_path} image {key} depth_scale"),
        width=ds.camera.width,
        height=ds.camera.height,
        gt=gt,
        rgb_path=rgb.get(im_id),
        depth_path=depth.get(im_id),
        mask_visib_dir=mask_dir if mask_dir.is_dir() else None,
    )


# -- targets -----------------------------------------------------------------------------
def read_targets(path) -> tuple:
    """Read a BOP19 targets file (``[{"scene_id", "im_id", "obj_id", "inst_count"}, ...]``).

    Returns
    -------
    tuple of :class:`BopTarget`, in file order.
    """
    path = Path(os.fspath(path))
    raw = _load_json(path, "targets file")
    if not isinstance(raw, list):
        raise DatasetError(f"{path}: expected a list of targets")
    out = []
    for k, t in enumerate(raw):
        where = f"{path} target {k}"
        out.append(BopTarget(
            scene_id=int(_field(t, "scene_id", where)),
            im_id=int(_field(t, "im_id", where)),
            obj_id=int(_field(t, "obj_id", where)),
            inst_count=int(_field(t, "inst_count", where)),
        ))
    return tuple(out)


def targets_from_gt(dataset: BopDataset, *, visib_gt_min: float = 0.1) -> tuple:
    """Targets made from the ground truth, as BOP made ``test_targets_bop19.json``.

    Every (scene, image, object) with at least one GT instance whose ``visib_fract >= visib_gt_min``
    is a target; ``inst_count`` counts those instances. Needs ``scene_gt_info.json``.
    """
    out = []
    for scene in dataset.iter_scenes():
        if not scene.has_gt or not scene.has_gt_info:
            raise DatasetError(f"targets_from_gt: scene {scene.path} lacks scene_gt.json or scene_gt_info.json")
        for im_id, im in scene.images.items():
            counts: dict = {}
            for g in im.gt:
                if g.visib_fract is not None and g.visib_fract >= visib_gt_min:
                    counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
            out.extend(BopTarget(scene.scene_id, im_id, o, n) for o, n in sorted(counts.items()))
    return tuple(out)
