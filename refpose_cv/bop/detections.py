"""Detections for BOP targets: ground-truth boxes/masks, or a CNOS / BOP default-detections JSON."""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import DatasetError
from .evaluate import most_visible

__all__ = ["Detection2D", "read_cnos_detections", "rle_to_mask", "gt_detections"]


@dataclass(frozen=True)
class Detection2D:
    """A detection in one image.

    obj_id : int; bbox : (4,) float64 [x, y, w, h] px; score : float;
    mask : (H, W) bool or None; rle : the undecoded segmentation (decoded on demand) or None.
    """

    obj_id: int
    bbox: np.ndarray
    score: float = 1.0
    mask: Optional[np.ndarray] = None
    rle: Optional[dict] = None

    def get_mask(self) -> Optional[np.ndarray]:
        if self.mask is not None:
            return self.mask
        if self.rle is not None:
            return rle_to_mask(self.rle)
        return None


_RLE_MAX_PIXELS = 2**32 - 1
"""pycocotools keeps run lengths and sizes in 32-bit unsigned ints: a larger mask is not a COCO RLE."""


def _compressed_total(s: str) -> int:
    """The sum of the run lengths of COCO's compressed RLE string, or DatasetError when ``s`` is not one.

    pycocotools decodes these strings without checking them: a truncated one is read past its end, and one whose
    runs fall short of the mask is decoded into uninitialised memory. So the characters are checked here, and the
    total is computed (without allocating anything) for the size check of :func:`rle_to_mask`.
    Format: 6 bits a character offset by 48, 5 of value and a continuation bit, the sign in the last 5-bit group,
    counts after the third delta-coded against the one two before.
    """
    counts, i = [], 0
    while i < len(s):
        x, k, more = 0, 0, True
        while more:
            if i >= len(s) or not 48 <= ord(s[i]) < 48 + 64:
                raise DatasetError(f"segmentation: {s[:40]!r} is not a COCO compressed RLE string")
            c = ord(s[i]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            i += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        if x < 0:
            raise DatasetError(f"segmentation: RLE run lengths must be non-negative integers, got {x}")
        counts.append(x)
    return sum(counts)


def _check_counts(counts) -> list:
    """Run lengths as non-negative ints (integral floats accepted), or DatasetError."""
    if not isinstance(counts, (list, tuple)):
        raise DatasetError(f"segmentation: expected a list of run lengths or an RLE string, got {counts!r:.60}")
    out = []
    for c in counts:
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not float(c).is_integer() or c < 0:
            raise DatasetError(f"segmentation: RLE run lengths must be non-negative integers, got {c!r}")
        out.append(int(c))
    return out


def rle_to_mask(rle: dict) -> np.ndarray:
    """Decode a COCO RLE (``{"size": [h, w], "counts": list or str}``, column-major) to bool (h, w).

    Decoded by ``pycocotools.mask`` (``frPyObjects`` for a list of run lengths, ``decode`` for a compressed
    string), after checks that raise :class:`~refpose_cv.errors.DatasetError`: run lengths that are not
    non-negative integers, a string that is not COCO's compressed format, or run lengths that do not sum to
    ``h * w`` (checked before the mask is allocated).
    """
    from pycocotools import mask as coco_mask

    try:
        h, w = (int(v) for v in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"segmentation: expected an RLE dict with 'size' and 'counts', got {rle!r:.80}") from exc
    if isinstance(counts, (bytes, str)):
        text = counts.decode("latin-1") if isinstance(counts, bytes) else counts
        total = _compressed_total(text)
        coded = {"size": [h, w], "counts": text.encode("ascii")}
    else:
        counts = _check_counts(counts)
        total, coded = sum(counts), None
    if h < 0 or w < 0 or total != h * w:  # checked before allocating h * w
        raise DatasetError(f"segmentation: RLE counts sum to {total}, expected {h * w} for size {h}x{w}")
    if h * w > _RLE_MAX_PIXELS:
        raise DatasetError(f"segmentation: a {h}x{w} mask is larger than COCO RLE can hold ({_RLE_MAX_PIXELS} pixels)")
    if coded is None:
        coded = coco_mask.frPyObjects({"size": [h, w], "counts": counts}, h, w)
    with warnings.catch_warnings():  # pycocotools' own array wrapper predates numpy 2's ``copy`` keyword
        warnings.simplefilter("ignore", DeprecationWarning)
        return coco_mask.decode(coded).astype(bool)


def _entry_ids(e) -> dict:
    """What can be read of an entry's scene, image and object ids (for the record of a rejected entry)."""
    out = {}
    for key, name in (("scene_id", "scene_id"), ("image_id", "im_id"), ("category_id", "obj_id")):
        try:
            out[name] = int(e[key])
        except (KeyError, TypeError, ValueError):
            out[name] = None
    return out


def _detection(e) -> Detection2D:
    """One entry as a Detection2D; DatasetError saying what is wrong."""
    try:
        obj_id = int(e["category_id"])
        bbox = np.asarray(e["bbox"], dtype=np.float64).reshape(4)
        score = float(e.get("score", 1.0))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DatasetError("needs scene_id, image_id, category_id, bbox [x,y,w,h] and a numeric score") from exc
    if not np.all(np.isfinite(bbox)) or not np.isfinite(score):
        raise DatasetError(f"non-finite bbox or score ({bbox.tolist()}, {score})")
    seg = e.get("segmentation")
    if isinstance(seg, dict) and isinstance(seg.get("counts"), (list, tuple)):
        _check_counts(seg["counts"])  # list counts are checked now; strings when decoded
    return Detection2D(obj_id, bbox, score, None, seg)


def read_cnos_detections(path, *, rejected: Optional[list] = None) -> dict:
    """Detections of a CNOS / BOP default-detections JSON, grouped by (scene_id, im_id), best score first.

    Each entry: ``scene_id, image_id, category_id (obj_id), bbox [x, y, w, h], score, segmentation`` (RLE, optional).

    Parameters
    ----------
    path : the JSON file.
    rejected : a list to collect the malformed entries in (dicts ``index, scene_id, im_id, obj_id, reason``; ids
        None where unreadable), which are then left out; when None, the first malformed entry raises.

    Raises
    ------
    DatasetError
        A missing or invalid file, or (without ``rejected``) an entry with missing fields, a non-finite score or
        box, or RLE counts that are not non-negative integers.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"detections: file not found: {path}")
    try:
        entries = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"detections: {path} is not valid JSON: {exc}") from exc
    if not isinstance(entries, list):
        raise DatasetError(f"detections: {path} must hold a list of detections")
    out: dict = {}
    for i, e in enumerate(entries):
        ids = _entry_ids(e)
        try:
            if ids["scene_id"] is None or ids["im_id"] is None:
                raise DatasetError("needs scene_id, image_id, category_id, bbox [x,y,w,h]")
            det = _detection(e)
        except DatasetError as exc:
            if rejected is None:
                raise DatasetError(f"detections[{i}] in {path}: {exc}") from exc
            rejected.append(dict(index=i, **ids, reason=f"detections[{i}] in {path}: {exc}"))
            continue
        out.setdefault((ids["scene_id"], ids["im_id"]), []).append(det)
    for dets in out.values():
        dets.sort(key=lambda d: -d.score)
    return out


def gt_detections(image, obj_id: int, count: int) -> list:
    """The ``count`` most visible GT instances of ``obj_id`` in a :class:`~refpose_cv.bop.dataset.BopImage`,
    as detections with box ``bbox_visib`` and the ``mask_visib`` mask (when the files exist)."""
    out = []
    for g in most_visible(image.gt, obj_id, count):
        mask = None
        if image.mask_visib_dir is not None and image.mask_visib_path(g.gt_id).is_file():
            mask = image.load_mask_visib(g.gt_id)
        if mask is not None and not mask.any():
            continue  # fully occluded: nothing to estimate from
        bbox = g.bbox_visib if g.bbox_visib is not None and g.bbox_visib[2] > 0 else None
        if bbox is None and mask is None:
            continue
        out.append(Detection2D(obj_id, None if bbox is None else np.asarray(bbox, dtype=np.float64), 1.0, mask))
    return out
