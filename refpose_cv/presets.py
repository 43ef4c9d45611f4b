"""Named speed presets of the estimator: a few :class:`~refpose_cv.config.EstimatorConfig` fields set together.

``"default"`` is the configuration the decision data chose (the most accurate). ``"fast"`` trades accuracy for CPU
time with the speed levers measured in the ninth session (``benchmarks/RESULTS.md``, "Speed, ninth session" and
"A fast preset"): only the best 2 hypotheses by agreement + verifier go on after their first refinement iteration,
those iterations at a 160 px crop, refinement's PnP on unique weighted correspondences with at most 750 flow
points, and no flip recheck after the finishing iterations.
"""

from __future__ import annotations

from types import MappingProxyType

from .config import EstimatorConfig
from .errors import InputError, InputTypeError

__all__ = ["PRESETS", "preset_config"]

PRESETS = MappingProxyType({
    "default": MappingProxyType({}),
    "fast": MappingProxyType({
        "hypothesis_keep": 2, "hypothesis_keep_score": "verifier", "hypothesis_refine_size": 160,
        "refine_pnp_weighted": True, "max_pnp_points": 750, "flip_recheck": False,
    }),
})
"""Preset name -> the EstimatorConfig fields it sets (read-only)."""


def preset_config(name: str, base: EstimatorConfig = EstimatorConfig()) -> EstimatorConfig:
    """``base`` with the fields of preset ``name`` (one of :data:`PRESETS`) set.

    Raises
    ------
    InputTypeError
        ``name`` is not a string or ``base`` not an EstimatorConfig.
    InputError
        ``name`` is not a known preset.
    """
    if not isinstance(name, str):
        raise InputTypeError(f"preset: expected a string, got {type(name).__name__}")
    if not isinstance(base, EstimatorConfig):
        raise InputTypeError(f"base: expected EstimatorConfig, got {type(base).__name__}")
    if name not in PRESETS:
        raise InputError(f"preset: expected one of {sorted(PRESETS)}, got {name!r}")
    return base.with_(**PRESETS[name])
