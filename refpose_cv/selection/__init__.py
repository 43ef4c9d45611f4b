"""Template selectors: the classical score, the learned ONNX classifier and the frozen-encoder similarity."""

from .base import QueryCrop, TemplateSelector, inplane_angles, rotate_about_center

__all__ = ["QueryCrop", "TemplateSelector", "inplane_angles", "rotate_about_center", "make_selector",
           "selector_from_config"]


def make_selector(name: str, **kwargs) -> TemplateSelector:
    """A selector by name: ``"classical"``, ``"onnx"`` (the learned template classifier), ``"encoder"`` (frozen
    ImageNet features), ``"combined"`` (encoder + classical) or ``"encoder_head"`` (the encoder's best pairs
    re-ranked by the learned selection head); ``kwargs`` go to its constructor."""
    from ..config import SELECTOR_NAMES
    from ..errors import InputError

    if name == "classical":
        from .classical import ClassicalSelector

        return ClassicalSelector(**kwargs)
    if name == "onnx":
        from .onnx_classifier import OnnxSelector

        return OnnxSelector(**kwargs)
    if name == "encoder":
        from .encoder_selector import EncoderSelector

        return EncoderSelector(**kwargs)
    if name == "combined":
        from .encoder_selector import CombinedSelector

        return CombinedSelector(**kwargs)
    if name == "encoder_head":
        from .encoder_head import EncoderHeadSelector

        return EncoderHeadSelector(**kwargs)
    raise InputError(f"selector: expected one of {', '.join(map(repr, SELECTOR_NAMES))}, got {name!r}")


def _head_file(name: str):
    """``head_model``: None (the shipped default) when empty, a shipped file for a bare name, else the path."""
    if not name:
        return None
    from pathlib import Path

    if Path(name).name == name:
        from models_onnx import model_path

        return model_path(name)
    return Path(name)


def selector_from_config(config) -> TemplateSelector:
    """The selector an :class:`~refpose_cv.config.EstimatorConfig` names, with its options from the config."""
    from .classical import ClassicalSelector

    classical = ClassicalSelector(mask_query_edges=config.selector_mask_edges)
    if config.selector == "classical":
        return classical
    if config.selector in ("encoder", "combined", "encoder_head"):
        from .encoder_selector import CombinedSelector, EncoderSelector

        enc = EncoderSelector(output=config.encoder_output, input_size=config.encoder_input_size,
                              outside_weight=config.encoder_outside_weight,
                              black_background=config.encoder_black_background,
                              angle_stride=config.encoder_angle_stride, encoder_model=config.encoder_path())
        if config.selector == "encoder":
            return enc
        if config.selector == "encoder_head":
            from .encoder_head import EncoderHeadSelector

            colour = None
            if config.selector_colour_weight:
                from .colour_layout import ColourLayout

                colour = ColourLayout(config.colour_layout_params())
            return EncoderHeadSelector(enc, top_k=config.head_top_k, prior_weight=config.head_prior_weight,
                                       model_path=_head_file(config.head_model), colour=colour)
        return CombinedSelector(enc, classical, classical_weight=config.encoder_classical_weight)
    return make_selector(config.selector)
