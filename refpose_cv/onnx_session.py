"""onnxruntime sessions on the CPU, and the digest that template-cache keys record of a model file.

One place for what every network of the runtime shares (the template classifier, the appearance encoder, the
geometry and relative-pose networks): the CPU execution provider, ``intra_op_num_threads`` threads inside an
operator and one between operators.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["cpu_session", "file_digest"]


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


def file_digest(path) -> str:
    """First 16 hex digits of the SHA-1 of a file (what cache keys record of a model file)."""
    h = hashlib.sha1()
    with open(Path(path), "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]
