"""The shipped alternative frozen encoders (EfficientNet-Lite0, XFeat) and ``EstimatorConfig.encoder_model``."""

import numpy as np
import pytest

from models_onnx import model_path
from refpose_cv.config import EstimatorConfig, TemplateParams
from refpose_cv.encoder import AppearanceEncoder, EncoderNotFoundError, default_encoder_path
from refpose_cv.errors import InputError
from refpose_cv.selection import selector_from_config
from refpose_cv.templates import cache_key

# file -> (feat8 channels, feat16 channels), as the model cards say
SHIPPED = {"appearance_encoder.onnx": (32, 96), "appearance_encoder_lite0.onnx": (40, 112),
           "appearance_encoder_xfeat.onnx": (64, 64)}


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_encoders_give_the_documented_shapes(name):
    c8, c16 = SHIPPED[name]
    crops = np.random.default_rng(0).integers(0, 256, (3, 160, 160, 3), dtype=np.uint8)
    with AppearanceEncoder(model_path(name), input_size=128) as enc:
        assert enc.channels_of == {"feat8": c8, "feat16": c16} and enc.channels == c16
        maps = enc.encode_maps(crops)
        assert maps["feat8"].shape == (3, c8, 16, 16) and maps["feat16"].shape == (3, c16, 8, 8)
        assert all(m.dtype == np.float32 and np.isfinite(m).all() for m in maps.values())
        assert np.abs(maps["feat16"][0] - maps["feat16"][1]).max() > 1e-2  # images differ, features differ


def test_a_graph_of_another_interface_is_refused():
    with pytest.raises(EncoderNotFoundError, match="not an appearance encoder"):
        AppearanceEncoder(model_path("box_segmenter.onnx"))


def test_encoder_model_setting_is_checked_and_picks_the_file(tmp_path):
    assert EstimatorConfig().encoder_path() == default_encoder_path()
    assert EstimatorConfig(encoder_model="appearance_encoder_lite0.onnx").encoder_path() == \
        model_path("appearance_encoder_lite0.onnx")
    assert EstimatorConfig(encoder_model=str(tmp_path / "e.onnx")).encoder_path() == tmp_path / "e.onnx"
    with pytest.raises(InputError, match="encoder_model.*'appearance_encoder_v9.onnx'"):
        EstimatorConfig(encoder_model="appearance_encoder_v9.onnx")
    for bad in ("", None, 3):
        with pytest.raises(TypeError, match="encoder_model"):
            EstimatorConfig(encoder_model=bad)


@pytest.mark.parametrize("selector", ["encoder", "combined", "encoder_head"])
def test_selectors_read_the_encoder_model_and_key_the_cache_by_it(box_mesh, selector):
    params = TemplateParams(n_templates=16)
    default = selector_from_config(EstimatorConfig(selector=selector))
    lite = selector_from_config(EstimatorConfig(selector=selector, encoder_model="appearance_encoder_lite0.onnx"))
    with default, lite:
        from refpose_cv.box_evidence import encoder_of

        enc = lite.encoder if selector == "encoder" else lite.encoder.encoder
        assert enc.model_path == model_path("appearance_encoder_lite0.onnx") and enc.channels == 112
        assert encoder_of(lite) is enc  # final_encoder_weight and the flip check's encoder term use it too
        assert cache_key(box_mesh, lite, params) != cache_key(box_mesh, default, params)


@pytest.mark.parametrize("scope", ["all", "selection"])
def test_the_verifier_and_final_encoder_follow_the_scope(box_mesh, renderer, tmp_path, scope):
    """"all": the verifier and the final/flip encoder terms share the selector's (Lite0) encoder; "selection":
    they open the shipped default one of their own."""
    from refpose_cv.estimator import PoseEstimator

    config = EstimatorConfig(encoder_model="appearance_encoder_lite0.onnx", encoder_model_scope=scope)
    assert config.evidence_encoder_path() == (config.encoder_path() if scope == "all" else default_encoder_path())
    with PoseEstimator(box_mesh, renderer=renderer, cache_dir=tmp_path, config=config) as est:
        lite = est._selector.encoder.encoder
        assert lite.channels == 112
        final, verifier = est._encoder(), est._verifier_model().encoder.encoder
        if scope == "all":
            assert final is lite and verifier is lite
        else:
            assert final is not lite and verifier is not lite
            assert final.model_path == verifier.model_path == default_encoder_path() and final.channels == 96
    with pytest.raises(InputError, match="encoder_model_scope"):
        EstimatorConfig(encoder_model_scope="verifier")
