"""Reading estimation jobs from folders: MegaPose's example layout and a generic layout.

MegaPose's example layout (``../shared/data/examples/barbecue-sauce``)::

    FOLDER/image_rgb.png
    FOLDER/camera_data.json           {"K": 3x3, "resolution": [h, w]}
    FOLDER/inputs/object_data.json    [{"label": L, "bbox_modal": [xmin, ymin, xmax, ymax]}, ...]
    FOLDER/meshes/L.ply|obj|glb  or  FOLDER/meshes/L/*.ply|obj|glb

Generic layout (many images)::

    FOLDER/images/*.png|jpg           (or the images directly in FOLDER)
    FOLDER/camera.json                {"K": 3x3 or 9 numbers}  or  {"IMAGE_NAME": {"K": ...}, ...}
    FOLDER/detections.json            {"IMAGE_NAME": [{"label": L, "bbox": [x, y, w, h]}, ...], ...}
                                      ("bbox_modal": [xmin, ymin, xmax, ymax] is accepted too)
    FOLDER/meshes/L.ply|obj|glb
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import DatasetError, RefPoseError
from .imagefile import read_image_file

log = logging.getLogger(__name__)

__all__ = ["Detection", "ImageJob", "read_folder", "read_image", "find_mesh", "read_json"]

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_MESH_EXT = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")


@dataclass(frozen=True)
class Detection:
    """label : object label (mesh name); bbox : (4,) float64 [x, y, w, h] pixels; score : detector score."""

    label: str
    bbox: np.ndarray
    score: float = 1.0


@dataclass(frozen=True)
class ImageJob:
    """One image to process.

    image_path : Path of the image.
    K : (3, 3) float64 camera matrix, pixels; None when the image has none (see ``error``).
    detections : tuple of :class:`Detection`.
    error : None, or why this image cannot be processed (no K for it, the image is not there); a batch
        records it as the image's failure and goes on with the others.
    """

    image_path: Path
    K: Optional[np.ndarray]
    detections: tuple
    error: Optional[str] = None

    def load_image(self) -> np.ndarray:
        """The image, uint8 BGR (H, W, 3); :class:`DatasetError` with ``error`` when the job cannot run."""
        if self.error is not None:
            raise DatasetError(self.error)
        return read_image(self.image_path)


def read_json(path: Path, *, what: str):
    """Parse a JSON file; :class:`DatasetError` naming ``what`` on a missing or malformed file."""
    if not path.is_file():
        raise DatasetError(f"{what}: file not found: {path}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: bad JSON or not UTF-8
        raise DatasetError(f"{what}: {path} is not valid JSON: {exc}") from exc


def read_image(path, *, name: str = "image") -> np.ndarray:
    """uint8 BGR (H, W, 3) image; :class:`ImageError` for a missing, empty, damaged or undecodable file.

    A truncated or corrupt PNG/JPEG is reported as damaged (see :mod:`refpose_cv.imagefile`).
    """
    return read_image_file(path, name=name)


def _show(value) -> str:
    """``value`` as the JSON text the user wrote (shortened)."""
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(v) -> bool:
    """A finite JSON number (not a bool, not an integer too large for a float)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _numbers(entry: dict, key: str, form: str, where: str) -> np.ndarray:
    """The list of 4 finite numbers under ``entry[key]``; DatasetError naming ``where``, the key and ``form``."""
    value = entry[key]
    if not (isinstance(value, list) and len(value) == 4 and all(_is_number(v) for v in value)):
        raise DatasetError(f"{where}: '{key}' must be {form} (4 numbers, pixels), got {_show(value)}")
    return np.array(value, dtype=np.float64)


def _bbox_from_entry(entry: dict, where: str) -> np.ndarray:
    """(4,) float64 [x, y, w, h] pixels from ``bbox`` / ``bbox_xywh`` [x, y, w, h] or ``bbox_modal`` [x0, y0, x1, y1]."""
    for key in ("bbox", "bbox_xywh"):
        if key in entry:
            b = _numbers(entry, key, "[x, y, w, h]", where)
            if b[2] <= 0 or b[3] <= 0:
                raise DatasetError(f"{where}: '{key}' [x, y, w, h] needs w > 0 and h > 0, got {_show(entry[key])}")
            return b
    if "bbox_modal" in entry:
        x0, y0, x1, y1 = _numbers(entry, "bbox_modal", "[xmin, ymin, xmax, ymax]", where)
        if x1 <= x0 or y1 <= y0:
            raise DatasetError(f"{where}: 'bbox_modal' [xmin, ymin, xmax, ymax] needs xmax > xmin and ymax > ymin, "
                               f"got {_show(entry['bbox_modal'])}")
        return np.array([x0, y0, x1 - x0, y1 - y0])
    raise DatasetError(f"{where}: a detection needs 'bbox' [x, y, w, h] or 'bbox_modal' [xmin, ymin, xmax, ymax]")


def _detection(entry, where: str) -> Detection:
    """One detection object ``{"label": L, "bbox": [...], "score": s}``; DatasetError naming ``where``."""
    if not isinstance(entry, dict):
        raise DatasetError(f"{where}: expected a detection object {{\"label\": ..., \"bbox\": [x, y, w, h]}}, "
                           f"got {_show(entry)}")
    label = entry.get("label")
    if isinstance(label, bool) or not isinstance(label, (str, int)) or label == "":
        raise DatasetError(f"{where}: 'label' must be the mesh name (a non-empty string), got {_show(label)}")
    score = entry.get("score", 1.0)
    if not _is_number(score):
        raise DatasetError(f"{where}: 'score' must be a finite number, got {_show(score)}")
    return Detection(str(label), _bbox_from_entry(entry, where), float(score))


def _detections(entries, where: str) -> tuple:
    if not isinstance(entries, list):
        raise DatasetError(f"{where}: expected a list of detections, got {_show(entries)}")
    return tuple(_detection(e, f"{where}[{i}]") for i, e in enumerate(entries))


def _K(value, where: str) -> np.ndarray:
    from .geometry import validate_K

    return validate_K(value, name=where)


def find_mesh(meshes_dir: Path, label: str) -> Path:
    """The mesh file of ``label`` in ``meshes_dir`` (``L.ext`` or ``L/*.ext``)."""
    for ext in _MESH_EXT:
        p = meshes_dir / f"{label}{ext}"
        if p.is_file():
            return p
    sub = meshes_dir / label
    if sub.is_dir():
        for p in sorted(sub.iterdir()):
            if p.suffix.lower() in _MESH_EXT:
                return p
    raise DatasetError(f"meshes: no mesh for label {label!r} in {meshes_dir} (expected {label}.ply|obj|glb or {label}/*.ply)")


def read_folder(folder, *, detections: bool = True) -> list:
    """The jobs of a folder in MegaPose's example layout or the generic layout (see module docstring).

    With ``detections=False`` a generic folder may lack ``detections.json`` (its jobs then have none).

    Malformed files raise :class:`DatasetError` naming the file, the key and the expected form, as do
    a detections file without any detection and one whose image names match no image. A problem of one
    image only (no ``K`` for it in ``camera.json``, detections naming an image that is not there) is
    carried by its job (``K`` None or the path missing, ``error`` the reason), so that a batch records
    it and goes on.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"input folder not found: {folder}")
    if (folder / "camera_data.json").is_file():
        return [_megapose_job(folder)]
    images_dir = folder / "images" if (folder / "images").is_dir() else folder
    images = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in _IMAGE_EXT)
    if not images:
        raise DatasetError(f"{folder}: no images found (expected images/*.png|jpg or MegaPose's image_rgb.png)")
    cam_path, dets_path = folder / "camera.json", folder / "detections.json"
    cam = read_json(cam_path, what="camera.json")
    if not isinstance(cam, dict):
        raise DatasetError(f"{cam_path}: expected an object {{\"K\": 3x3}} or {{\"IMAGE_NAME\": {{\"K\": 3x3}}}}, "
                           f"got {_show(cam)}")
    by_image = ({} if not detections and not dets_path.is_file()
                else _detections_by_image(read_json(dets_path, what="detections.json"), dets_path))
    names = {p.name for p in images}
    missing = sorted(n for n, d in by_image.items() if d and n not in names)
    if missing and len(missing) == sum(1 for d in by_image.values() if d):
        raise DatasetError(f"{dets_path}: its image names {_names(missing)} match no image in {images_dir} "
                           f"(images there: {_names([p.name for p in images])})")
    cams = _cameras(cam, [p.name for p in images], cam_path)
    jobs = [ImageJob(p, cams[p.name][0], by_image.get(p.name, ()), error=cams[p.name][1]) for p in images]
    for name in missing:
        reason = f"{dets_path} names image {name!r}, which is not in {images_dir}"
        log.warning("%s", reason)
        jobs.append(ImageJob(images_dir / name, None, by_image[name], error=reason))
    return jobs


def _names(names: list) -> str:
    shown = ", ".join(repr(n) for n in names[:5])
    return shown + (f" and {len(names) - 5} more" if len(names) > 5 else "")


def _megapose_job(folder: Path) -> ImageJob:
    cam = read_json(folder / "camera_data.json", what="camera_data.json")
    objs_path = folder / "inputs" / "object_data.json"
    objs = read_json(objs_path, what="inputs/object_data.json")
    image = next((folder / f"image_rgb{e}" for e in (".png", ".jpg") if (folder / f"image_rgb{e}").is_file()), None)
    if image is None:
        raise DatasetError(f"{folder}: MegaPose layout without image_rgb.png")
    if not isinstance(cam, dict) or "K" not in cam:
        raise DatasetError(f"{folder / 'camera_data.json'}: missing 'K' (expected {{\"K\": 3x3, \"resolution\": [h, w]}})")
    detections = _detections(objs, str(objs_path))
    if not detections:
        raise DatasetError(f"{objs_path}: the detection list is empty; nothing to estimate")
    return ImageJob(image, _K(cam["K"], f"{folder / 'camera_data.json'} 'K'"), detections)


def _detections_by_image(dets, path: Path) -> dict:
    """``{image name: tuple of Detection}`` from ``{NAME: [...]}`` or ``[{"image": NAME, ...}, ...]``."""
    if isinstance(dets, dict):
        by_image = {str(name): _detections(entries, f"{path}[{name!r}]") for name, entries in dets.items()}
    elif isinstance(dets, list):
        grouped: dict = {}
        for i, e in enumerate(dets):
            if not isinstance(e, dict) or not isinstance(e.get("image"), str):
                raise DatasetError(f"{path}[{i}]: expected a detection object with 'image' (the image file name), "
                                   f"'label' and 'bbox', got {_show(e)}")
            grouped.setdefault(e["image"], []).append(_detection(e, f"{path}[{i}]"))
        by_image = {name: tuple(d) for name, d in grouped.items()}
    else:
        raise DatasetError(f"{path}: expected an object {{\"IMAGE_NAME\": [detections]}} or a list of detections "
                           f"with 'image', got {_show(dets)}")
    if not any(by_image.values()):
        if by_image:
            held = "an empty list for every image"
        else:
            held = "an empty object" if isinstance(dets, dict) else "an empty list"
        raise DatasetError(f"{path}: no detections at all (the file holds {held}); nothing to estimate")
    return by_image


def _cameras(cam: dict, names: list, path: Path) -> dict:
    """``{name: (K or None, reason or None)}``: one K for all, or one per image (a missing one fails that image)."""
    if "K" in cam:
        K = _K(cam["K"], f"{path} 'K'")
        return {n: (K, None) for n in names}
    out = {}
    for n in names:
        entry = cam.get(n)
        if not isinstance(entry, dict) or "K" not in entry:
            out[n] = (None, f"{path}: no 'K' for image {n!r} (expected {{\"K\": 3x3}} for all images "
                            f"or {{{json.dumps(n)}: {{\"K\": 3x3}}}})")
            continue
        try:
            out[n] = (_K(entry["K"], f"{path}[{n!r}] 'K'"), None)
        except RefPoseError as exc:
            out[n] = (None, str(exc))
    if all(K is None for K, _ in out.values()):
        raise DatasetError(f"no usable 'K' for any of the {len(out)} images; the first: {next(iter(out.values()))[1]}")
    return out
