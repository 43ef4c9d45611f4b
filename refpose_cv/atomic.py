"""Atomic file writes: a temporary file beside the target, flushed to disk, then renamed into place.

Readers see the old file or the new one, never a partial one; an existing file keeps its
permissions, a new one gets those a plain ``open()`` would give it.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator, Mapping

import cv2
import numpy as np

__all__ = ["write_bytes_atomic", "write_text_atomic", "write_json_atomic", "write_image_atomic", "write_npz_atomic"]


@contextlib.contextmanager
def _atomic_file(path) -> Iterator:
    """A binary file handle whose content replaces ``path`` when the block ends without an error (parent folders
    are created); on an error the temporary file is removed and ``path`` is left as it was."""
    path = Path(os.fspath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        mode = path.stat().st_mode & 0o777
    else:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_bytes_atomic(path, data: bytes) -> Path:
    """Atomically write ``data`` to ``path`` (parent folders are created)."""
    with _atomic_file(path) as fh:
        fh.write(data)
    return Path(os.fspath(path))


def write_npz_atomic(path, arrays: Mapping[str, np.ndarray]) -> Path:
    """Atomically write ``arrays`` (name -> array) as an uncompressed ``.npz`` (``np.savez``), streamed to the
    temporary file (no second copy in memory)."""
    with _atomic_file(path) as fh:
        np.savez(fh, **arrays)
    return Path(os.fspath(path))


def write_text_atomic(path, text: str) -> Path:
    """Atomically write UTF-8 ``text`` (``\\n`` line ends)."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def _default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json_atomic(path, data, *, indent: int = 2) -> Path:
    """Atomically write ``data`` as JSON (numpy arrays and scalars converted)."""
    return write_text_atomic(path, json.dumps(data, indent=indent, default=_default) + "\n")


def write_image_atomic(path, image: np.ndarray) -> Path:
    """Atomically write an image; the format follows the extension of ``path`` (PNG by default)."""
    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise OSError(f"could not encode image for {path}")
    return write_bytes_atomic(path, buf.tobytes())
