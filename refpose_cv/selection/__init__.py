"""Template selectors: the classical score and the learned ONNX classifier."""

from .base import QueryCrop, TemplateSelector, inplane_angles, rotate_about_center

__all__ = ["QueryCrop", "TemplateSelector", "inplane_angles", "rotate_about_center", "make_selector"]


def make_selector(name: str, **kwargs) -> TemplateSelector:
    """A selector by name: ``"classical"`` or ``"onnx"`` (the learned template classifier)."""
    from ..errors import InputError

    if name == "classical":
        from .classical import ClassicalSelector

        return ClassicalSelector(**kwargs)
    if name == "onnx":
        from .onnx_classifier import OnnxSelector

        return OnnxSelector(**kwargs)
    raise InputError(f"selector: expected 'classical' or 'onnx', got {name!r}")
