"""Checks of output locations, made before any work so that a bad path fails in seconds, not after hours.

An output folder must be a folder (or not exist yet, with a writable folder as its nearest existing
ancestor); an output file must not be a folder, and its folder must be writable in the same sense.
Writability is probed by creating and removing a temporary file, which is what the writers of
:mod:`refpose_cv.atomic` do (read-only mounts, permissions and ACLs are all covered by the probe).
Nothing is created by a check: the writers create missing folders when they write.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .errors import InputError

__all__ = ["OutputPathError", "check_output_dir", "check_output_file"]


class OutputPathError(InputError):
    """An output path is of the wrong kind or not writable.

    Attributes
    ----------
    argname : str, the option or argument that named the path (``--out``).
    problem : str, what is wrong, without the argument's name.
    """

    def __init__(self, argname: str, problem: str):
        super().__init__(f"{argname}: {problem}")
        self.argname = argname
        self.problem = problem


def _probe_writable(folder: Path) -> None:
    """Raise OSError unless a file can be created (and removed) in the existing ``folder``."""
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".refpose-write-probe-", suffix=".tmp")
    os.close(fd)
    os.unlink(tmp)


def _writable_folder_problem(folder: Path) -> str | None:
    """What keeps ``folder`` (existing or to be created) from being written into; None when nothing does."""
    for existing in (folder, *folder.parents):
        if existing.exists():
            break
    else:  # pragma: no cover - the parents of a path end at an existing root or '.'
        return f"no existing folder above {folder}"
    if not existing.is_dir():
        if existing == folder:
            return f"{folder} is a file, expected a folder"
        return f"{folder} cannot be created: {existing} is a file, not a folder"
    try:
        _probe_writable(existing)
    except OSError as exc:
        what = "" if existing == folder else f" (to create {folder} in)"
        return f"folder {existing}{what} is not writable: {exc.strerror or exc}"
    return None


def check_output_dir(path, *, argname: str = "--out") -> Path:
    """Check that ``path`` can be an output folder: an existing writable folder, or creatable.

    Parameters
    ----------
    path : str or os.PathLike, the output folder.
    argname : the option or argument that named it, used in the error.

    Returns
    -------
    Path of ``path`` (nothing is created).

    Raises
    ------
    OutputPathError
        ``path`` is a file, lies under a file, or its folder (or nearest existing ancestor) is not writable.
    """
    folder = Path(os.fspath(path))
    problem = _writable_folder_problem(folder)
    if problem is not None:
        raise OutputPathError(argname, problem)
    return folder


def check_output_file(path, *, argname: str = "--out") -> Path:
    """Check that ``path`` can be an output file (an existing file is fine: it is replaced atomically).

    ``path`` must not be a folder, and its folder must pass :func:`check_output_dir`. Returns ``path`` as
    a Path (nothing is created); raises :class:`OutputPathError` naming ``argname`` otherwise.
    """
    file = Path(os.fspath(path))
    if file.is_dir() or str(path).endswith(("/", os.sep)):
        raise OutputPathError(argname, f"{path} is a folder, expected a file path")
    check_output_dir(file.parent, argname=argname)
    return file
