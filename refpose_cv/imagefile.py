"""Reading image files with a check that they are whole.

OpenCV decodes a truncated JPEG or PNG without an error: the missing rows come back grey (JPEG)
or the decode silently stops. Before decoding, :func:`read_image_file` checks the container:

* PNG: every chunk complete with a correct CRC, ending in ``IEND``;
* JPEG: the marker segments up to the first scan (``SOS``) complete, and an end-of-image marker
  (``FFD9``) after it (data after the end marker, as in motion photos, is allowed);
* other formats (BMP, TIFF, ...): OpenCV's decoder alone.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from .errors import ImageError

__all__ = ["read_image_file", "image_damage"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8"


def _png_damage(data: bytes) -> str:
    pos = len(_PNG_SIGNATURE)
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + length
        if end > len(data):
            return f"truncated PNG: chunk {kind!r} needs {length} bytes, the file ends first"
        crc = struct.unpack(">I", data[end - 4:end])[0]
        if zlib.crc32(data[pos + 4:end - 4]) & 0xFFFFFFFF != crc:
            return f"corrupt PNG: CRC mismatch in chunk {kind!r} at byte {pos}"
        if kind == b"IEND":
            return ""
        pos = end
    return "truncated PNG: no IEND chunk"


def _jpeg_damage(data: bytes) -> str:
    pos = 2
    while True:
        # Marker segments: FF xx, then a 2-byte length, up to the first scan.
        while pos < len(data) and data[pos] == 0xFF and pos + 1 < len(data) and data[pos + 1] == 0xFF:
            pos += 1  # fill bytes
        if pos + 4 > len(data):
            return "truncated JPEG: the file ends inside its header"
        if data[pos] != 0xFF:
            return f"corrupt JPEG: expected a marker at byte {pos}"
        marker = data[pos + 1]
        if marker == 0xD9:
            return "corrupt JPEG: end of image before any scan"
        length = struct.unpack(">H", data[pos + 2:pos + 4])[0]
        if length < 2 or pos + 2 + length > len(data):
            return "truncated JPEG: the file ends inside a header segment"
        pos += 2 + length
        if marker == 0xDA:
            break
    # Entropy-coded data never contains FF D9 (FF bytes are stuffed), so an end marker after the first scan
    # exists exactly when the file was not cut short.
    if data.find(b"\xff\xd9", pos) < 0:
        return "truncated JPEG: no end-of-image marker (FFD9) after the image data"
    return ""


def image_damage(data: bytes) -> str:
    """Why a PNG or JPEG byte string is truncated or corrupt, or ``""`` (also for other formats)."""
    if data.startswith(_PNG_SIGNATURE):
        return _png_damage(data)
    if data.startswith(_JPEG_SOI):
        return _jpeg_damage(data)
    return ""


def read_image_file(path, *, name: str = "image", flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """Decode an image file after checking it is whole.

    Parameters
    ----------
    path : str or os.PathLike.
    name : the argument or file role named in errors.
    flags : ``cv2.imread`` flags (``IMREAD_COLOR``: uint8 BGR (H, W, 3); ``IMREAD_ANYDEPTH``: depth PNGs).

    Raises
    ------
    ImageError
        The file is missing, empty, damaged (truncated or corrupt PNG/JPEG) or not an image OpenCV decodes.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{name}: file not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ImageError(f"{name}: could not read {path}: {exc}") from exc
    if not data:
        raise ImageError(f"{name}: {path} is an empty (0-byte) file")
    damage = image_damage(data)
    if damage:
        raise ImageError(f"{name}: {path} is damaged: {damage}")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:  # e.g. a header claiming an image too large to allocate
        raise ImageError(f"{name}: could not decode {path}: {exc}") from exc
    if img is None or img.size == 0:
        raise ImageError(f"{name}: could not decode {path} as an image (png/jpg/...)")
    return img
