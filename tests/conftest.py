"""Shared fixtures: a renderer and a procedural mesh (the helpers behind them are in ``helpers.py``)."""

from __future__ import annotations

import pytest

from helpers import textured_box
from refpose_cv.render import Renderer


@pytest.fixture(scope="session")
def renderer():
    r = Renderer()
    yield r
    r.close()


@pytest.fixture(scope="session")
def box_mesh():
    return textured_box()
