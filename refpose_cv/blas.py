"""numpy's BLAS thread count, set for the span of an estimate.

numpy's bundled OpenBLAS runs one thread per core, and after each call its idle threads spin for a while. The
pipeline's matrix products are small (the 6 x 6 normal equations of refinement's Levenberg-Marquardt steps, the
weighted RANSAC's inlier tests of 8 poses, the feature scores of 36 angles x N templates): on two threads they take
more CPU than on one, and the spinning thread holds the core that the encoder's and the keypoint collector's threads
would use. With numpy's own two threads the bench's estimate took 25 % more CPU and 12 % more time on the main
thread than with one, for the same poses (benchmarks/RESULTS.md, "Speed, fifteenth session").

:meth:`BlasThreads.find` finds OpenBLAS's thread-count functions in the libraries the process has loaded (on
Linux, from ``/proc/self/maps``; numpy and OpenCV each load their own OpenBLAS privately, so the symbols are looked
up in those files); :meth:`BlasThreads.limited` sets a count in all of them for a ``with`` block and restores the
ones before. Where no OpenBLAS is found (another BLAS, another system) :func:`limited_blas` does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
from typing import Iterator, Optional

from .errors import InputError

__all__ = ["BlasThreads", "limited_blas"]

# (set, get) function names of OpenBLAS builds: numpy >= 2's scipy-openblas (64-bit integers, then 32-bit), the
# older numpy wheels' openblas64_, and a system OpenBLAS.
_SYMBOLS = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)


class BlasThreads:
    """The thread counts of the loaded OpenBLAS libraries: ``get()``, ``set(n)`` and ``with limited(n):``.

    A process can hold several: numpy's, and the one OpenCV's wheels bundle for their LAPACK calls; each has its
    own count, and all are set alike.

    Parameters
    ----------
    libraries : one (``set_num_threads(int)``, ``get_num_threads()``) pair of ctypes functions per library.
    """

    def __init__(self, libraries):
        self._libraries = []
        for set_threads, get_threads in libraries:
            set_threads.argtypes, set_threads.restype = [ctypes.c_int], None
            get_threads.argtypes, get_threads.restype = [], ctypes.c_int
            self._libraries.append((set_threads, get_threads))
        if not self._libraries:
            raise InputError("libraries: expected at least one (set, get) pair of functions")

    @classmethod
    def find(cls, maps: str = "/proc/self/maps") -> Optional["BlasThreads"]:
        """The control of every loaded OpenBLAS that has one of the known function pairs, or None when none has.

        maps : the process's memory map (Linux's format: the mapped file's path is the line's last field); a
        missing file (another system) gives None.
        """
        found = []
        for path in _loaded_libraries(maps, "openblas"):
            try:
                lib = ctypes.CDLL(path)
            except OSError:  # not loadable by path (deleted since, or not a shared library)
                continue
            pair = next(((getattr(lib, s), getattr(lib, g)) for s, g in _SYMBOLS
                         if hasattr(lib, s) and hasattr(lib, g)), None)
            if pair is not None:
                found.append(pair)
        return cls(found) if found else None

    def get(self) -> tuple:
        """The number of threads each library now uses (ints, in the order found)."""
        return tuple(int(get_threads()) for _, get_threads in self._libraries)

    def set(self, threads) -> None:
        """Use ``threads`` threads from now on: an integer >= 1 for every library, or one per library (as
        :meth:`get` returns them)."""
        counts = (threads,) * len(self._libraries) if isinstance(threads, int) else \
            tuple(threads) if isinstance(threads, (tuple, list)) else ()
        if len(counts) != len(self._libraries) or any(
                isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in counts):
            raise InputError(f"threads: expected an integer >= 1 or {len(self._libraries)} of them, got {threads!r}")
        for (set_threads, _), n in zip(self._libraries, counts):
            set_threads(n)

    @contextlib.contextmanager
    def limited(self, threads: int) -> Iterator[None]:
        """``with limited(n):`` runs its block with ``n`` threads in every library and restores their counts after.
        The counts are the process's: blocks entered from several threads at once may restore one another's ``n``."""
        before = self.get()
        changed = any(n != threads for n in before)
        if changed:
            self.set(threads)
        try:
            yield
        finally:
            if changed:
                self.set(before)


def limited_blas(control: Optional[BlasThreads], threads: int):
    """A context manager: ``control.limited(threads)``, or nothing when ``control`` is None or ``threads`` is 0."""
    if control is None or threads == 0:
        return contextlib.nullcontext()
    return control.limited(threads)


def _loaded_libraries(maps: str, name: str) -> list:
    """Paths, in map order without repeats, of the mapped files whose base name contains ``name``."""
    if not os.path.isfile(maps):
        return []
    found = []
    with open(maps) as fh:
        for line in fh:
            parts = line.split(maxsplit=5)  # address, perms, offset, device, inode[, path]
            path = parts[5].strip() if len(parts) == 6 else ""
            if path.startswith("/") and name in os.path.basename(path) and path not in found:
                found.append(path)
    return found
