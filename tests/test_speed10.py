"""Speed, tenth session: work done once per estimate gives exactly what doing it every time gives."""

from __future__ import annotations

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import bbox_from_mask

from helpers import synthetic_query
from test_keypoints import _printed_box


@pytest.fixture(scope="module")
def printed_box():
    return _printed_box()


@pytest.fixture(scope="module")
def query(renderer, printed_box):
    """A rendered query of the printed box over a photograph background, with its mask."""
    return synthetic_query(renderer, printed_box, np.random.default_rng(21))


def test_shared_warps_give_each_group_its_own_warps(renderer, printed_box, query, tmp_path):
    """coarse_poses warps a candidate shared by several groups once; every P0, vote mask and the random stream
    equal those of each group warped on its own (coarse_pose without shared warps), here with a shared candidate."""
    from refpose_cv.coarse import coarse_pose, coarse_poses
    from refpose_cv.crop import make_crop
    from refpose_cv.estimator import _query_crop

    cfg = EstimatorConfig(n_templates=32)
    img, K, _, mask = query
    with PoseEstimator(printed_box, renderer=renderer, config=cfg, cache_dir=tmp_path) as est:
        bank, params = est.template_bank(), cfg.coarse_params()
        q = _query_crop(img, K, mask, make_crop(bbox_from_mask(mask), K, size=cfg.crop_size, enlarge=cfg.crop_enlarge))
        groups = est._select(q, bank, params, None)
        groups = groups[:2] + [[groups[0][0]] + groups[1][1:]]  # a third group sharing both others' candidates
        rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
        shared = coarse_poses(q, groups, bank, printed_box, renderer, est._flow_warp, params, rng=rng_a)
        alone = [coarse_pose(q, g, bank, printed_box, renderer, est._flow_warp, params, rng=rng_b) for g in groups]
    assert rng_a.integers(1 << 30) == rng_b.integers(1 << 30)
    for a, b in zip(shared, alone):
        assert a.pnp.success == b.pnp.success and np.array_equal(a.mask, b.mask)
        assert a.pnp.success and np.array_equal(a.pnp.cam_from_obj, b.pnp.cam_from_obj)
