"""Speed presets: which fields they set, their errors, the CLI's --preset, and a real estimate with 'fast'."""

import json
from dataclasses import fields

import numpy as np
import pytest
from click.testing import CliRunner

from cli.estimate import estimate
from cli.main import cli
from cli.options import make_config
from refpose_cv.config import EstimatorConfig
from refpose_cv.errors import InputError, InputTypeError
from refpose_cv.presets import PRESETS, preset_config

from helpers import SHARED

BBQ = SHARED / "data/examples/barbecue-sauce"


def test_default_preset_is_the_default_config():
    assert preset_config("default") == EstimatorConfig()


def test_fast_preset_sets_its_fields_and_nothing_else():
    fast, default = preset_config("fast"), EstimatorConfig()
    changed = {f.name for f in fields(fast) if getattr(fast, f.name) != getattr(default, f.name)}
    assert changed == set(PRESETS["fast"])
    assert fast.hypothesis_keep == 2 and not fast.flip_recheck and fast.refine_pnp_weighted


def test_preset_on_a_base_keeps_the_base_elsewhere():
    base = EstimatorConfig(hypotheses=6, seed=3)
    fast = preset_config("fast", base)
    assert fast.hypotheses == 6 and fast.seed == 3 and fast.max_pnp_points == 750


def test_preset_errors_name_the_argument():
    with pytest.raises(InputError, match="preset: expected one of"):
        preset_config("turbo")
    with pytest.raises(InputTypeError, match="preset"):
        preset_config(2)
    with pytest.raises(InputTypeError, match="base"):
        preset_config("fast", base={"seed": 1})


def test_cli_choices_are_the_presets_and_set_applies_on_top():
    option = next(p for p in estimate.params if p.name == "preset")
    assert sorted(option.type.choices) == sorted(PRESETS)
    config = make_config(hypotheses=3, settings=("flip_recheck=true",), preset="fast")
    assert config.hypotheses == 3 and config.flip_recheck and config.hypothesis_keep == 2


def test_cli_rejects_an_unknown_preset(tmp_path):
    res = CliRunner().invoke(cli, ["estimate", str(tmp_path), "--out", str(tmp_path / "o"), "--preset", "turbo"])
    assert res.exit_code != 0 and "--preset" in res.output


@pytest.mark.skipif(not BBQ.is_dir(), reason="shared MegaPose example not present")
def test_fast_preset_estimates_the_megapose_example(tmp_path):
    res = CliRunner().invoke(cli, ["estimate", str(BBQ), "--out", str(tmp_path), "--cache", str(tmp_path / "c"),
                                   "--preset", "fast"])
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "poses.json").read_text())
    obj = out["results"][0]["objects"][0]
    assert obj["success"]
    K, t = np.array(out["results"][0]["K"]), np.array(obj["t_mm"])
    u, v, w = K @ t
    x0, y0, bw, bh = obj["bbox"]
    assert 300 < t[2] < 700 and x0 <= u / w <= x0 + bw and y0 <= v / w <= y0 + bh
