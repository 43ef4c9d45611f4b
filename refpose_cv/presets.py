"""Named speed presets of the estimator: a few :class:`~refpose_cv.config.EstimatorConfig` fields set together.

``"default"`` is the configuration the decision data chose (the most accurate). ``"fast"`` trades accuracy for CPU
time with the speed levers measured in the ninth session (``benchmarks/RESULTS.md``, "Speed, ninth session" and
"A fast preset"): only the best 2 hypotheses by agreement + verifier go on after their first refinement iteration,
those iterations at a 160 px crop, refinement's PnP on unique weighted correspondences with at most 750 flow
points, and no flip recheck after the finishing iterations.

``"fast_masks"`` is the subset of ``"fast"`` meant for ``mask_preset``: with a given mask, the hypotheses' first
iterations at 160 px, refinement's PnP on unique weighted correspondences and no flip recheck (the decision runs of
the fourteenth session: ``benchmarks/RESULTS.md``, "A fast path for queries with a mask").
``"fast_masks_recheck"`` is ``"fast_masks"`` with the flip recheck kept, and ``"fast_masks_recheck64"`` that with the
flip check and recheck on a 64 px crop (cheaper); ``"fast_masks_spin"`` is ``"fast_masks_recheck"`` with
``flip_spin=12``, and ``"fast_masks_spin6r"`` with ``flip_spin=6`` in the recheck only (the fifteenth session: ``benchmarks/RESULTS.md``, "Flips on
symmetric shapes"); ``"fast_masks_spin_cheap"`` is ``"fast_masks_spin"`` with only the 2 spin members rated best by
colour ratios sent on to the verifier and encoder terms (``flip_spin_top=2``; the sixteenth session), and
``"fast_masks_spin_cheap64"`` that with the spin members ranked on a 64 px crop first (``flip_spin_size=64``).

Every preset sets the spin family's fields (``flip_spin``, ``flip_spin_top``, ``flip_spin_size``) itself, so that
it means what it meant when it was measured: since the sixteenth session the default configuration has
``flip_spin=12, flip_spin_top=2, flip_spin_size=64`` (box-only queries too), and ``"fast"`` keeps the spin family
off (it was measured without it). Likewise every preset but ``"default"`` and ``"fast_masks_spin_cheap64"`` sets
``flip_refine_top=0``: since the seventeenth session the default refines the best outline-keeping flip before the
recheck compares it (``flip_refine_top=1``, ``flip_refine_min_iou=0.95``), and those presets were measured without.

A preset can also apply only to queries that come with a mask (``EstimatorConfig.mask_preset``,
:func:`mask_preset_config`): then it may set only the per-query fields of :data:`MASK_PRESET_FIELDS`.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Optional

from .config import EstimatorConfig
from .errors import InputError, InputTypeError

__all__ = ["MASK_PRESET_FIELDS", "PRESETS", "mask_preset_config", "preset_config"]

_LATER_FLIPS_OFF = {"flip_spin": 0, "flip_spin_top": 0, "flip_spin_size": 0, "flip_refine_top": 0}
"""The flip fields whose defaults came after most presets were measured (the sixteenth session's spin family, the
seventeenth's refined flips), off: a preset starts from these and sets what it was measured with."""

PRESETS = MappingProxyType({
    "default": MappingProxyType({}),
    "fast": MappingProxyType({
        **_LATER_FLIPS_OFF, "hypothesis_keep": 2, "hypothesis_keep_score": "verifier", "hypothesis_refine_size": 160,
        "refine_pnp_weighted": True, "max_pnp_points": 750, "flip_recheck": False,
    }),
    "fast_masks": MappingProxyType({
        **_LATER_FLIPS_OFF, "hypothesis_refine_size": 160, "refine_pnp_weighted": True, "flip_recheck": False,
    }),
    "fast_masks_recheck": MappingProxyType({
        **_LATER_FLIPS_OFF, "hypothesis_refine_size": 160, "refine_pnp_weighted": True,
    }),
    "fast_masks_spin": MappingProxyType({
        **_LATER_FLIPS_OFF, "hypothesis_refine_size": 160, "refine_pnp_weighted": True, "flip_spin": 12,
    }),
    "fast_masks_spin6r": MappingProxyType({
        **_LATER_FLIPS_OFF, "hypothesis_refine_size": 160, "refine_pnp_weighted": True, "flip_spin": 6,
        "flip_spin_check": False,
    }),
    "fast_masks_spin_cheap": MappingProxyType({
        **_LATER_FLIPS_OFF, "hypothesis_refine_size": 160, "refine_pnp_weighted": True, "flip_spin": 12,
        "flip_spin_top": 2,
    }),
    "fast_masks_spin_cheap64": MappingProxyType({
        "hypothesis_refine_size": 160, "refine_pnp_weighted": True, "flip_spin": 12, "flip_spin_top": 2,
        "flip_spin_size": 64,
    }),
    "fast_masks_recheck64": MappingProxyType({
        **_LATER_FLIPS_OFF, "hypothesis_refine_size": 160, "refine_pnp_weighted": True, "flip_size": 64,
    }),
})
"""Preset name -> the EstimatorConfig fields it sets (read-only)."""

MASK_PRESET_FIELDS = frozenset({
    "hypothesis_keep", "hypothesis_keep_score", "hypothesis_prune_margin", "hypothesis_refine_size",
    "hypothesis_iterations", "hypothesis_k_rest", "hypothesis_fb_check", "refine_iterations", "refine_pnp_weighted",
    "refine_pnp_weighted_kernel", "refine_pnp_points", "refine_ransac_iterations", "max_pnp_points", "converge_deg",
    "converge_rel", "flip_recheck", "flip_refine_top", "flip_refine_iterations", "flip_size", "flip_spin",
    "flip_spin_check", "flip_spin_top", "flip_spin_size", "flip_spin_noise",
})
"""The fields a ``mask_preset`` may set: read by each estimate only, never by what the estimator builds once (its
selector, flows, template banks, worker threads) or opens on first use (verifier, encoder), which the queries with
a mask share with the others."""


def preset_config(name: str, base: Optional[EstimatorConfig] = None) -> EstimatorConfig:
    """``base`` (default: ``EstimatorConfig()``) with the fields of preset ``name`` (one of :data:`PRESETS`) set.

    The default is made per call, not at import: a default configuration validates its ``mask_preset`` against
    this module, which must be importable by then.

    Raises
    ------
    InputTypeError
        ``name`` is not a string or ``base`` not an EstimatorConfig.
    InputError
        ``name`` is not a known preset.
    """
    if not isinstance(name, str):
        raise InputTypeError(f"preset: expected a string, got {type(name).__name__}")
    if base is None:
        base = EstimatorConfig()
    if not isinstance(base, EstimatorConfig):
        raise InputTypeError(f"base: expected EstimatorConfig, got {type(base).__name__}")
    if name not in PRESETS:
        raise InputError(f"preset: expected one of {sorted(PRESETS)}, got {name!r}")
    return base.with_(**PRESETS[name])


def mask_preset_config(name: str, base: EstimatorConfig) -> EstimatorConfig:
    """The configuration of ``base``'s queries with a given mask (``mask_preset`` ``name``): ``base`` with the fields
    of preset ``name`` set and ``mask_preset`` off.

    Raises
    ------
    InputTypeError
        ``name`` is not a string.
    InputError
        ``name`` is not a known preset, or its preset sets a field outside :data:`MASK_PRESET_FIELDS`.
    """
    if not isinstance(name, str):
        raise InputTypeError(f"mask_preset: expected a preset name or '', got {type(name).__name__}")
    if name not in PRESETS:
        raise InputError(f"mask_preset: expected '' or one of {sorted(PRESETS)}, got {name!r}")
    other = sorted(set(PRESETS[name]) - MASK_PRESET_FIELDS)
    if other:
        raise InputError(f"mask_preset: preset {name!r} sets {other}, which do not apply per query (expected only "
                         f"fields of MASK_PRESET_FIELDS)")
    return base.with_(**PRESETS[name], mask_preset="")
