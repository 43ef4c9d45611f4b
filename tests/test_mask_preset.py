"""mask_preset: a preset's fields for the queries that come with a mask only (fourteenth session, branch mfast14)."""

from __future__ import annotations

from types import MappingProxyType

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import InputError, InputTypeError
from refpose_cv.presets import MASK_PRESET_FIELDS, PRESETS, preset_config

from helpers import synthetic_query
from test_keypoints import _printed_box


def test_mask_config_is_the_preset_config_and_off_is_itself():
    base = EstimatorConfig(seed=3, mask_preset="fast")
    assert base.mask_config() == preset_config("fast", EstimatorConfig(seed=3, mask_preset=""))
    assert base.mask_config().mask_preset == "" and base.mask_preset == "fast"
    off = EstimatorConfig(mask_preset="")
    assert off.mask_config() is off
    assert EstimatorConfig().mask_preset == "fast_masks_spin_cheap64"  # the default since the sixteenth session
    assert set(PRESETS["fast"]) <= MASK_PRESET_FIELDS and set(PRESETS["fast_masks"]) < set(PRESETS["fast"])
    masks = EstimatorConfig(mask_preset="fast_masks").mask_config()
    assert masks.hypothesis_refine_size == 160 and masks.refine_pnp_weighted and not masks.flip_recheck
    assert masks.hypothesis_keep == 0 and masks.max_pnp_points == EstimatorConfig().max_pnp_points


@pytest.mark.parametrize("value, error, words", [
    ("turbo", InputError, "mask_preset: expected '' or one of"), (2, InputTypeError, "mask_preset: expected a preset"),
])
def test_unknown_mask_preset_is_rejected(value, error, words):
    with pytest.raises(error, match=words):
        EstimatorConfig(mask_preset=value)


def test_mask_preset_is_valid_on_its_configuration():
    """fast's 160 px hypothesis crops need a crop of at least 160 px."""
    with pytest.raises(InputError, match="hypothesis_refine_size"):
        EstimatorConfig(crop_size=128, mask_preset="fast")


def test_mask_preset_of_fields_built_once_is_rejected(monkeypatch):
    import refpose_cv.presets as presets

    monkeypatch.setattr(presets, "PRESETS", MappingProxyType({**PRESETS, "bad": {"n_templates": 64,
                                                                                "flip_recheck": False}}))
    with pytest.raises(InputError, match=r"mask_preset: preset 'bad' sets \['n_templates'\]"):
        EstimatorConfig(mask_preset="bad")


@pytest.fixture(scope="module")
def printed_box():
    return _printed_box()


def _poses(config, renderer, mesh, queries, cache):
    """cam_from_obj (4, 4) of every (image, K, bbox, mask) query, estimated then refined from the estimate."""
    out = []
    with PoseEstimator(mesh, renderer=renderer, config=config, cache_dir=cache) as est:
        for img, K, bbox, mask in queries:
            res = est.estimate(img, K, bbox=bbox, mask=mask)
            again = est.refine(img, K, res.cam_from_obj, bbox=bbox, mask=mask)
            out += [res.cam_from_obj, again.cam_from_obj]
        if est._masked is not None:  # the masked queries' view opened no verifier of its own
            assert est._masked._verifier is None and est._verifier is not None
            assert est._masked.config == config.mask_config() and est.config == config
    return out


def test_masked_queries_get_the_preset_box_queries_the_default(renderer, printed_box, tmp_path):
    """With mask_preset="fast" a query with a mask gives the fast preset's poses bit for bit, the same query with
    its box only the default's (estimate and refine)."""
    img, K, _, mask = synthetic_query(renderer, printed_box, np.random.default_rng(21))
    bbox = bbox_from_mask(mask)
    masked, boxed = [(img, K, bbox, mask)], [(img, K, bbox, None)]
    base = EstimatorConfig(n_templates=32)
    both = _poses(base.with_(mask_preset="fast"), renderer, printed_box, masked + boxed, tmp_path)
    fast = _poses(preset_config("fast", base), renderer, printed_box, masked, tmp_path)
    default = _poses(base, renderer, printed_box, masked + boxed, tmp_path)
    assert all(np.array_equal(a, b) for a, b in zip(both[:2], fast))
    assert all(np.array_equal(a, b) for a, b in zip(both[2:], default[2:]))
    assert not np.array_equal(fast[0], default[0])  # the preset changes this query's pose: the test can fail
