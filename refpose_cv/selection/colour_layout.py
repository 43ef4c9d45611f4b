"""A training-free colour-layout term for template selection: which side of the object is which colour.

The encoder selector's frozen ImageNet features are fairly colour-invariant, and two views whose outlines
match (a box and the same box turned 180 degrees) look alike to them; the printed colour layout tells them
apart. This module compares, for each of a few (in-plane angle, template) pairs, the query's mean
log-chromaticity (log R/G, log B/G, :func:`refpose_cv.flips._log_chroma`) per cell of a coarse ``grid x grid``
grid, inside the query's (given or estimated) mask, with the template's, inside its silhouette:

- the template cells are computed once per template bank and cached with the selector's features
  (:meth:`ColourLayout.template_features`, keys ``col_*``);
- the query's log-chroma image is rotated by each pair's angle, as the selector rotates the query crop;
- on the cells both cover, each side's mean is removed and the two are correlated with spreads floored at
  :data:`refpose_cv.flips.CHROMA_FLOOR` (:func:`refpose_cv.flips._floored_correlation`): a global white-balance
  change (per-channel gains: an additive offset in log-chroma) cancels, shading multiplies all channels alike and
  cancels in the ratios, and a one-colour object's noise gives about 0, not a confident score.

The result, in [-1, 1] per pair, is added with weight :attr:`ColourLayoutParams.weight` to the standardised
scores of the selection head's top pairs (:class:`~refpose_cv.selection.encoder_head.EncoderHeadSelector`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ..errors import InputError
from ..flips import CHROMA_FLOOR, _floored_correlation, _log_chroma
from .base import rotate_about_center

__all__ = ["ColourLayoutParams", "ColourLayout", "cell_chroma"]

_CELLS = "col_cells"  # (N, g*g, 2) float32: mean log-chroma per cell over the silhouette's reliable pixels
_FILL = "col_fill"  # (N, g*g) float32: fraction of each cell those pixels cover


@dataclass(frozen=True)
class ColourLayoutParams:
    """The colour-layout term of selection.

    weight : weight of the per-pair colour correlation (in [-1, 1]) added to the standardised head scores of the
        selector's top pairs; 0 turns the term off.
    grid : cells per side of the coarse grid over the crop (``grid x grid`` cells).
    sigma : Gaussian blur, pixels of the crop, before the log-chroma is taken (noise and small misalignment).
    min_fill : a cell counts for a pair when at least this fraction of it is covered, in the query and in the
        template, by pixels with a reliable colour (inside the mask, neither dark nor blown out).
    min_cells : fewer shared cells than this: the pair's colour term is 0 (no evidence).
    """

    weight: float = 0.0
    grid: int = 8
    sigma: float = 2.0
    min_fill: float = 0.5
    min_cells: int = 4

    def __post_init__(self):
        if not np.isfinite(self.weight) or self.weight < 0:
            raise InputError(f"weight: expected a finite weight >= 0, got {self.weight!r}")
        if isinstance(self.grid, bool) or not isinstance(self.grid, (int, np.integer)) or not 2 <= self.grid <= 64:
            raise InputError(f"grid: expected an int in [2, 64] cells per side, got {self.grid!r}")
        if not (np.isfinite(self.sigma) and 0.0 < self.sigma <= 32.0):
            raise InputError(f"sigma: expected a blur in (0, 32] pixels, got {self.sigma!r}")
        if not 0.0 < self.min_fill <= 1.0:
            raise InputError(f"min_fill: expected a fraction in (0, 1], got {self.min_fill!r}")
        if isinstance(self.min_cells, bool) or not isinstance(self.min_cells, (int, np.integer)) or self.min_cells < 2:
            raise InputError(f"min_cells: expected an int >= 2, got {self.min_cells!r}")


def cell_chroma(bgr: np.ndarray, mask: np.ndarray, grid: int, sigma: float) -> tuple:
    """Mean log-chroma per cell of a crop, over its reliable pixels.

    Parameters
    ----------
    bgr : (S, S, 3) uint8 BGR crop.
    mask : (S, S) bool, the object's pixels.
    grid : cells per side g.
    sigma : blur in pixels before the log-chroma.

    Returns
    -------
    (cells (g*g, 2) float32 mean (log R/G, log B/G) per cell (0 where the cell has no reliable pixel),
    fill (g*g,) float32 fraction of each cell covered by reliable pixels).
    """
    return _cell_means(*_weighted_chroma(bgr, mask, grid, sigma), grid)


def _weighted_chroma(bgr: np.ndarray, mask, grid: int, sigma: float) -> tuple:
    """(log-chroma times weight (w, w, 2), weight (w, w)) float32 of a crop at a working side w = 8 g (at most S):
    the weight is 1 on reliable pixels (inside ``mask``, or everywhere when None; neither dark nor blown out)."""
    lc, bright = _log_chroma(bgr, sigma)
    inside = np.ones(bright.shape, bool) if mask is None else np.asarray(mask, bool)
    # Dark or blown-out pixels have no reliable colour (as in the flip check's measure).
    ok = (inside & (bright > 0.06) & (bright < 0.97)).astype(np.float32)
    side = min(8 * grid, ok.shape[0])
    # Block means: the cells of the working image are the cells of the crop (a query's rotations are cheap there).
    return (cv2.resize(lc * ok[..., None], (side, side), interpolation=cv2.INTER_AREA),
            cv2.resize(ok, (side, side), interpolation=cv2.INTER_AREA))


def _cell_means(sums: np.ndarray, ok: np.ndarray, grid: int) -> tuple:
    """(cells (g*g, 2), fill (g*g,)) float32 of a weighted log-chroma image ``sums`` (w, w, 2) and its weight
    ``ok`` (w, w) (:func:`_weighted_chroma`)."""
    fill = cv2.resize(ok, (grid, grid), interpolation=cv2.INTER_AREA)
    cells = cv2.resize(sums, (grid, grid), interpolation=cv2.INTER_AREA) / np.maximum(fill, 1e-6)[..., None]
    return cells.reshape(-1, 2).astype(np.float32), fill.reshape(-1).astype(np.float32)


def _pair_term(q_cells: np.ndarray, q_fill: np.ndarray, t_cells: np.ndarray, t_fill: np.ndarray,
               params: ColourLayoutParams) -> float:
    """Floored correlation of the shared cells' log-chroma (each side's mean removed), 0 with too few cells."""
    shared = (q_fill >= params.min_fill) & (t_fill >= params.min_fill)
    if int(shared.sum()) < params.min_cells:
        return 0.0
    return _floored_correlation(q_cells[shared], t_cells[shared], CHROMA_FLOOR)


class ColourLayout:
    """The colour-layout term of :mod:`this module <refpose_cv.selection.colour_layout>`; see
    :class:`ColourLayoutParams`."""

    def __init__(self, params: ColourLayoutParams):
        if not isinstance(params, ColourLayoutParams):
            raise InputError(f"params: expected ColourLayoutParams, got {type(params).__name__}")
        self.params = params

    def cache_params(self) -> dict:
        """What the cached template cells depend on (the weight is applied at scoring time, not cached)."""
        p = asdict(self.params)
        return {"grid": p["grid"], "sigma": p["sigma"], "version": 1}

    def template_features(self, rgbs: np.ndarray, masks: np.ndarray) -> dict:
        """``col_cells`` (N, g*g, 2) float32 and ``col_fill`` (N, g*g) float32 of N templates (``rgbs`` (N, S, S, 3)
        uint8 BGR, ``masks`` (N, S, S) bool)."""
        g, s = self.params.grid, self.params.sigma
        pairs = [cell_chroma(rgb, m, g, s) for rgb, m in zip(rgbs, masks)]
        return {_CELLS: np.stack([c for c, _ in pairs]), _FILL: np.stack([f for _, f in pairs])}

    def pair_scores(self, image: np.ndarray, mask, angles: np.ndarray, angle_idx: np.ndarray,
                    template_idx: np.ndarray, features: dict) -> np.ndarray:
        """Colour terms (K,) float64 in [-1, 1] of K (angle, template) pairs.

        ``image`` (S, S, 3) uint8 BGR query crop, ``mask`` (S, S) bool or None (the whole crop), ``angles`` (A,)
        radians, ``angle_idx`` / ``template_idx`` (K,) int, ``features`` the bank's (with ``col_*`` entries).
        """
        if _CELLS not in features:
            raise InputError(f"features: no '{_CELLS}' entry; the template bank was built without the colour term")
        p, angles = self.params, np.asarray(angles, np.float64)
        sums, ok = _weighted_chroma(image, mask, p.grid, p.sigma)
        t_cells, t_fill = features[_CELLS], features[_FILL]
        per_angle: dict = {}
        out = np.zeros(len(angle_idx), np.float64)
        for i, (a, n) in enumerate(zip(np.asarray(angle_idx), np.asarray(template_idx))):
            if a not in per_angle:
                # The weighted log-chroma and the weights are rotated (not the BGR crop), at the working side.
                per_angle[a] = _cell_means(rotate_about_center(sums, float(angles[a])),
                                           rotate_about_center(ok, float(angles[a])), p.grid)
            q_cells, q_fill = per_angle[a]
            out[i] = _pair_term(q_cells, q_fill, t_cells[n], t_fill[n], p)
        return out
