"""Metadata of the ONNX files this project exports (one way for every network)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Optional

__all__ = ["write_metadata"]


def write_metadata(onnx_path, meta: Mapping[str, str], extra: Optional[Mapping] = None) -> None:
    """Add ``meta`` and then ``extra`` (non-string values JSON-encoded) to the metadata_props of the ONNX file
    at ``onnx_path``, check the model and save it in place."""
    import onnx

    path = str(Path(onnx_path))
    model = onnx.load(path)
    props = dict(meta)
    props.update({k: (v if isinstance(v, str) else json.dumps(v)) for k, v in (extra or {}).items()})
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, path)
