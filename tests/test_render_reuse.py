"""RenderReuse: the previous call's renders given back for the poses asked for again (fifteenth session)."""

from __future__ import annotations

import numpy as np
import pytest

from refpose_cv.geometry import make_pose
from refpose_cv.render import Light, RenderReuse

from test_speed4 import _CountingRenderer


def _poses(n: int) -> list:
    return [make_pose(np.eye(3), np.array([5.0 * i, 0.0, 400.0])) for i in range(n)]


def test_poses_asked_again_are_given_back_not_drawn(renderer, box_mesh):
    K = np.array([[500.0, 0, 64.0], [0, 500.0, 64.0], [0, 0, 1]])
    counting = _CountingRenderer(renderer)
    reuse = RenderReuse(counting)
    p = _poses(4)
    first = reuse.render_many(box_mesh, p[:3], K, (128, 128))
    assert len(counting.poses) == 3
    again = reuse.render_many(box_mesh, [p[1], p[0], p[3]], K, (128, 128))
    assert len(counting.poses) == 4  # only the new pose is drawn
    assert again[0] is first[1] and again[1] is first[0]
    fresh = renderer.render_many(box_mesh, [p[1], p[3]], K, (128, 128))
    for a, b in zip([again[0], again[2]], fresh):  # the same values as drawing them again
        for name in ("rgb", "geometry", "depth", "mask"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    with pytest.raises(ValueError):  # every caller gets the same arrays: they are read-only
        again[0].rgb[0, 0] = 1
    with pytest.raises(ValueError):  # the depth too, computed when first asked for
        again[0].depth[0, 0] = 1
    reuse.render_many(box_mesh, [p[3]], K, (96, 96))  # another size
    reuse.render_many(box_mesh, [p[3]], K, (96, 96), light=Light(ambient=0.2))  # another light
    reuse.render_many(box_mesh, [p[3]], [K * [[1.1], [1.1], [1]]], (96, 96), light=Light(ambient=0.2))  # camera
    assert len(counting.poses) == 7
    reuse.render_many(box_mesh, [p[0]], K, (128, 128))  # only the previous call's renders are kept
    assert len(counting.poses) == 8
    assert reuse.render_many(box_mesh, [], K, (128, 128)) == [] and len(counting.poses) == 8
