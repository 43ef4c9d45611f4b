"""The ONNX networks trained by refpose-cv, each beside its model card (``NAME.md``).

Nothing is loaded at import time: :func:`model_path` only says where a shipped file lies.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["model_path"]


def model_path(name: str) -> Path:
    """Path of the shipped file ``name`` (e.g. ``"template_classifier.onnx"``) beside this module.

    The path is returned whether or not the file exists; callers check and report a missing model.
    """
    return Path(__file__).resolve().parent / name
