"""Samples shipped inside the package (no download needed)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["demo_dataset_dir"]


def demo_dataset_dir() -> Path:
    """The BOP-format demo set shipped in the package: 3 procedural textured objects, 4 images of 640x480.

    Made by ``benchmarks/make_demo_data.py`` with ``refpose synth``'s generator.
    """
    return Path(__file__).resolve().parent / "data" / "demo"
