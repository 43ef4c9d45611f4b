"""BOP19 results files: ``scene_id,im_id,obj_id,score,R,t,time``.

One estimate per line; ``R`` holds the 9 entries of the rotation row-major and ``t`` the translation in mm,
each space-separated; ``time`` is the wall-clock time in seconds spent on the whole image and is the same on
every row of that image (-1 = unknown). The pose is ``cam_from_obj`` (``x_cam = R @ x_obj + t``).
Files written here are read by the BOP toolkit unchanged, and the toolkit's files are read here.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np

from ..atomic import write_text_atomic as _write_text_atomic
from ..geometry import make_pose
from ..errors import InputError

__all__ = [
    "PoseEstimate",
    "ResultsError",
    "read_bop_results",
    "write_bop_results",
    "image_times",
    "mean_time_per_image",
    "write_text_atomic",
    "RESULTS_HEADER",
    "TIME_TOLERANCE_S",
    "ROTATION_TOLERANCE",
]

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
ROTATION_TOLERANCE = 1e-3  # largest Frobenius norm of R^T R - I accepted in a results file
TIME_TOLERANCE_S = 0.001  # the toolkit's tolerance between the times of one image's rows


class ResultsError(InputError):
    """A BOP results file or estimate list is malformed (the message names the file and line)."""


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """One row of a BOP19 results file.

    Attributes
    ----------
    scene_id, im_id, obj_id : int.
    score : float, confidence (higher is better).
    R : ndarray of shape (3, 3), float64, read-only; rotation of ``cam_from_obj``.
    t : ndarray of shape (3,), float64, mm, read-only; translation of ``cam_from_obj``.
    time : float, seconds spent on the image (-1 = unknown).
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0

    def __post_init__(self):
        R = np.array(self.R, dtype=np.float64)
        t = np.array(self.t, dtype=np.float64)
        if R.size != 9:
            raise ResultsError(f"R: expected 9 values (3x3 row-major), got {R.size}")
        if t.size != 3:
            raise ResultsError(f"t: expected 3 values (mm), got {t.size}")
        R, t = R.reshape(3, 3), t.reshape(3)
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "scene_id", int(self.scene_id))
        object.__setattr__(self, "im_id", int(self.im_id))
        object.__setattr__(self, "obj_id", int(self.obj_id))
        object.__setattr__(self, "score", float(self.score))
        object.__setattr__(self, "time", float(self.time))

    @classmethod
    def from_pose(cls, scene_id: int, im_id: int, obj_id: int, score: float, cam_from_obj, time: float = -1.0):
        """Build from a 4x4 (or 3x4) ``cam_from_obj`` in mm."""
        T = np.asarray(cam_from_obj, dtype=np.float64)
        if T.shape not in ((4, 4), (3, 4)):
            raise ResultsError(f"cam_from_obj: expected shape (4, 4), got {T.shape}")
        return cls(scene_id, im_id, obj_id, score, T[:3, :3], T[:3, 3], time)

    @property
    def cam_from_obj(self) -> np.ndarray:
        """(4, 4) float64, mm."""
        return make_pose(self.R, self.t)


# -- reading -----------------------------------------------------------------------------
def _parse_line(line: str, where: str) -> PoseEstimate:
    elems = line.split(",")
    if len(elems) != 7:
        raise ResultsError(f"{where}: expected 7 comma-separated fields ({RESULTS_HEADER}), got {len(elems)}")
    try:
        scene_id, im_id, obj_id = int(elems[0]), int(elems[1]), int(elems[2])
        score, run_time = float(elems[3]), float(elems[6])
        R = [float(v) for v in elems[4].split()]
        t = [float(v) for v in elems[5].split()]
    except ValueError as exc:
        raise ResultsError(f"{where}: {exc}") from exc
    if len(R) != 9:
        raise ResultsError(f"{where}: R must hold 9 space-separated numbers, got {len(R)}")
    if len(t) != 3:
        raise ResultsError(f"{where}: t must hold 3 space-separated numbers (mm), got {len(t)}")
    if not all(math.isfinite(v) for v in R + t + [score, run_time]):
        raise ResultsError(f"{where}: non-finite number")
    _check_rotation(np.array(R).reshape(3, 3), where)
    return PoseEstimate(scene_id, im_id, obj_id, score, R, t, run_time)


def _check_rotation(R: np.ndarray, where: str) -> None:
    """Refuse an R that is not a rotation: ||R^T R - I|| (Frobenius) above the tolerance, or a reflection."""
    err = float(np.linalg.norm(R.T @ R - np.eye(3)))
    if err > ROTATION_TOLERANCE:
        raise ResultsError(f"{where}: R is not orthonormal (||R^T R - I|| = {err:.3g} > {ROTATION_TOLERANCE:g}); "
                           "expected the 9 entries of a rotation matrix, row-major")
    if np.linalg.det(R) < 0:
        raise ResultsError(f"{where}: R is a reflection (det R = -1), not a rotation")


def read_bop_results(path, *, check_times: bool = True) -> list:
    """Read a BOP19 results CSV.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file; the header line is optional, blank lines are skipped.
    check_times : bool
        Raise when the rows of one image disagree on ``time`` by more than 1 ms (the toolkit's check).

    Returns
    -------
    list of :class:`PoseEstimate`, in file order.

    Raises
    ------
    ResultsError
        Missing or empty file (not even the header), a malformed line (named by its number; R must be a
        rotation: ||R^T R - I|| <= 1e-3), or inconsistent times.
    """
    path = Path(os.fspath(path))
    if not path.is_file():
        raise ResultsError(f"results file not found: {path}")
    out, blank = [], True
    with open(path, "rb") as f:
        for line_no, raw in enumerate(f, start=1):
            try:
                line = raw.decode("utf-8-sig" if line_no == 1 else "utf-8").strip()  # a BOM is tolerated
            except UnicodeDecodeError as exc:
                raise ResultsError(f"{path} line {line_no}: not UTF-8 text ({exc.reason}); expected a CSV file") from exc
            blank = blank and not line
            if not line or (line_no == 1 and line.replace(" ", "") == RESULTS_HEADER):
                continue
            out.append(_parse_line(line, f"{path} line {line_no}"))
    if blank:
        raise ResultsError(f"{path}: empty results file (expected the header {RESULTS_HEADER} and one line per estimate)")
    if check_times:
        image_times(out, where=str(path))
    return out


def image_times(estimates: Iterable[PoseEstimate], *, where: str = "estimates") -> dict:
    """Time per image, ``{(scene_id, im_id): seconds}`` (-1 = unknown).

    Raises
    ------
    ResultsError
        When two rows of one image differ by more than 1 ms.
    """
    times: dict = {}
    for e in estimates:
        key = (e.scene_id, e.im_id)
        prev = times.setdefault(key, e.time)
        if abs(prev - e.time) > TIME_TOLERANCE_S:
            raise ResultsError(
                f"{where}: scene {e.scene_id} image {e.im_id} has different times on its rows "
                f"({prev} s and {e.time} s); BOP19 needs the time of the whole image on every row"
            )
    return times


def mean_time_per_image(estimates: Sequence[PoseEstimate]) -> Optional[float]:
    """Mean of the per-image times in seconds; None when there are no estimates or any time is negative."""
    times = image_times(estimates)
    if not times or any(v < 0 for v in times.values()):
        return None
    return float(np.mean(list(times.values())))


# -- writing -----------------------------------------------------------------------------
def _fmt(v: float) -> str:
    return repr(float(v))  # shortest text that reads back to the same float


def _format_row(e: PoseEstimate) -> str:
    R = " ".join(_fmt(v) for v in e.R.reshape(-1))
    t = " ".join(_fmt(v) for v in e.t.reshape(-1))
    return f"{e.scene_id},{e.im_id},{e.obj_id},{_fmt(e.score)},{R},{t},{_fmt(e.time)}"


def write_bop_results(path, estimates: Iterable[PoseEstimate], *, check_times: bool = True) -> Path:
    """Write a BOP19 results CSV atomically (temporary file in the same folder, then ``os.replace``).

    Parameters
    ----------
    path : str or os.PathLike
        Destination; its folder must exist. BOP names it ``METHOD_DATASET-SPLIT.csv``.
    estimates : iterable of :class:`PoseEstimate`.
    check_times : bool
        Refuse rows of one image with different times (the toolkit would reject the file).

    Returns
    -------
    Path of the written file.
    """
    path = Path(os.fspath(path))
    rows = list(estimates)
    for k, e in enumerate(rows):
        if not isinstance(e, PoseEstimate):
            raise ResultsError(f"estimates[{k}]: expected a PoseEstimate, got {type(e).__name__}")
        if not (np.all(np.isfinite(e.R)) and np.all(np.isfinite(e.t)) and math.isfinite(e.score)
                and math.isfinite(e.time)):
            raise ResultsError(f"estimates[{k}]: non-finite R, t, score or time")
    if check_times:
        image_times(rows)
    text = "\n".join([RESULTS_HEADER] + [_format_row(e) for e in rows]) + "\n"
    return write_text_atomic(path, text)


def write_text_atomic(path, text: str) -> Path:
    """Write ``text`` atomically into an existing folder (see :mod:`refpose_cv.atomic`)."""
    path = Path(os.fspath(path))
    if not path.parent.is_dir():
        raise ResultsError(f"output folder does not exist: {path.parent}")
    return _write_text_atomic(path, text)
