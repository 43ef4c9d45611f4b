"""onnxruntime sessions on the CPU, the wrappers' common base, and the digest cache keys record of a model file.

One place for what every network of the runtime shares (the template classifier, the appearance encoder, the
selection head, the geometry and relative-pose networks): the CPU execution provider, ``intra_op_num_threads``
threads inside an operator and one between operators (:func:`cpu_session`); a missing or unreadable file as a
:class:`ModelNotFoundError` naming the argument (:func:`open_model`); and the lifetime of the sessions a
wrapper holds (:class:`OnnxModel`: ``close()``, ``with``, :class:`~refpose_cv.errors.ClosedError` after close).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from .closing import Closing
from .errors import ClosedError, InputError

__all__ = ["cpu_session", "open_model", "OnnxModel", "ModelNotFoundError", "file_digest"]


class ModelNotFoundError(InputError):
    """The ONNX model file of a learned component is missing or unreadable."""


def cpu_session(path, *, threads: int, allow_spinning: bool = True):
    """An ``onnxruntime.InferenceSession`` of the ONNX file ``path`` on the CPU.

    threads : intra-op threads (inter-op: 1).
    allow_spinning : False stops idle threads busy-waiting between small kernels (for a CPU shared with flow,
        PnP and rendering).

    onnxruntime's own exceptions (a corrupt file, for instance) propagate; callers turn them into their errors.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    if not allow_spinning:
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def open_model(path, *, what: str, hint: str, threads: int, allow_spinning: bool = True,
               argument: str = "model_path", error: type = ModelNotFoundError):
    """The CPU session (:func:`cpu_session`) of the ONNX file ``path``, or ``error`` naming ``argument``.

    what : what the file is, for the message ("the appearance encoder").
    hint : how to make a missing file ("train it with 'refpose train head' (extra 'train')").
    error : a :class:`ModelNotFoundError` subclass raised for a missing or unreadable (corrupt) file.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{argument}: {what} {path} does not exist; {hint}")
    try:
        return cpu_session(path, threads=threads, allow_spinning=allow_spinning)
    except Exception as exc:  # onnxruntime raises its own exception types for corrupt files
        raise error(f"{argument}: {path} is not a readable ONNX model: {exc}") from exc


class OnnxModel(Closing):
    """Base of the wrappers that hold onnxruntime sessions: one way to keep, guard and free them.

    A subclass stores its sessions with :meth:`_hold` (by name) in its constructor and reaches them with
    :meth:`_live`, which raises :class:`~refpose_cv.errors.ClosedError` naming the class once :meth:`close`
    has run. A subclass that owns more (another wrapper) extends ``close`` and calls ``super().close()``.
    """

    _sessions = None  # name -> onnxruntime.InferenceSession while open

    def _hold(self, **sessions) -> None:
        self._sessions = dict(sessions)

    def _live(self, name: str):
        """The open session ``name``."""
        if not self._sessions:
            raise ClosedError(f"{type(self).__name__}: used after close()")
        return self._sessions[name]

    def close(self) -> None:
        """Free the onnxruntime sessions. Safe to call twice."""
        self._sessions = None

    @property
    def closed(self) -> bool:
        return not self._sessions


def file_digest(path) -> str:
    """First 16 hex digits of the SHA-1 of a file (what cache keys record of a model file)."""
    h = hashlib.sha1()
    with open(Path(path), "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]
