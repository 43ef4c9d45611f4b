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
from dataclasses import dataclass
from pathlib import Path


import cv2
import numpy as np

from .errors import DatasetError, ImageError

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
    """One image to process: its path, camera ``K`` (3, 3) and detections."""

    image_path: Path
    K: np.ndarray
    detections: tuple


def read_json(path: Path, *, what: str):
    """Parse a JSON file; :class:`DatasetError` naming ``what`` on a missing or malformed file."""
    if not path.is_file():
        raise DatasetError(f"{what}: file not found: {path}")
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{what}: {path} is not valid JSON: {exc}") from exc


def read_image(path, *, name: str = "image") -> np.ndarray:
    """uint8 BGR (H, W, 3) image; :class:`ImageError` for a missing or unreadable file."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{name}: file not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageError(f"{name}: could not decode {path} as an image (png/jpg/...)")
    return img


def _bbox_from_entry(entry: dict, where: str) -> np.ndarray:
    if "bbox" in entry or "bbox_xywh" in entry:
        b = np.asarray(entry.get("bbox", entry.get("bbox_xywh")), dtype=np.float64)
        if b.shape != (4,):
            raise DatasetError(f"{where}: 'bbox' must be [x, y, w, h], got {entry.get('bbox')}")
        return b
    if "bbox_modal" in entry:
        x0, y0, x1, y1 = np.asarray(entry["bbox_modal"], dtype=np.float64)
        return np.array([x0, y0, x1 - x0, y1 - y0])
    raise DatasetError(f"{where}: a detection needs 'bbox' [x, y, w, h] or 'bbox_modal' [xmin, ymin, xmax, ymax]")


def _detections(entries, where: str) -> tuple:
    if not isinstance(entries, list):
        raise DatasetError(f"{where}: expected a list of detections")
    out = []
    for i, e in enumerate(entries):
        if not isinstance(e, dict) or "label" not in e:
            raise DatasetError(f"{where}[{i}]: a detection needs a 'label' (the mesh name)")
        out.append(Detection(str(e["label"]), _bbox_from_entry(e, f"{where}[{i}]"), float(e.get("score", 1.0))))
    return tuple(out)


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

    With ``detections=False`` a missing ``detections.json`` is allowed (jobs then have no detections).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"input folder not found: {folder}")
    if (folder / "camera_data.json").is_file():
        cam = read_json(folder / "camera_data.json", what="camera_data.json")
        objs = read_json(folder / "inputs" / "object_data.json", what="inputs/object_data.json")
        image = next((folder / f"image_rgb{e}" for e in (".png", ".jpg") if (folder / f"image_rgb{e}").is_file()), None)
        if image is None:
            raise DatasetError(f"{folder}: MegaPose layout without image_rgb.png")
        if "K" not in cam:
            raise DatasetError("camera_data.json: missing 'K'")
        return [ImageJob(image, _K(cam["K"], "camera_data.json K"), _detections(objs, "inputs/object_data.json"))]
    images_dir = folder / "images" if (folder / "images").is_dir() else folder
    images = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in _IMAGE_EXT)
    if not images:
        raise DatasetError(f"{folder}: no images found (expected images/*.png|jpg or MegaPose's image_rgb.png)")
    cam = read_json(folder / "camera.json", what="camera.json")
    has_dets = detections or (folder / "detections.json").is_file()
    dets = read_json(folder / "detections.json", what="detections.json") if has_dets else {}
    jobs = []
    for p in images:
        if "K" in cam:
            K = _K(cam["K"], "camera.json K")
        elif p.name in cam and "K" in cam[p.name]:
            K = _K(cam[p.name]["K"], f"camera.json[{p.name!r}] K")
        else:
            raise DatasetError(f"camera.json: no 'K' for image {p.name}")
        entries = dets.get(p.name, []) if isinstance(dets, dict) else [d for d in dets if d.get("image") == p.name]
        jobs.append(ImageJob(p, K, _detections(entries, f"detections.json[{p.name!r}]")))
    return jobs
