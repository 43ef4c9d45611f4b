"""Per-pixel medoid voting over the k candidate geometry maps (paper Sec. 3, voting).

The paper reports that the medoid beats the mean (38.1 vs 36.0 AR): a wrong template gives
a wrong 3D point, and the medoid discards it where the mean would average it in.
"""

from __future__ import annotations

import numpy as np

__all__ = ["medoid_vote"]


def medoid_vote(candidates: np.ndarray, valid: np.ndarray, *, min_votes: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel medoid of k candidate 3D points.

    Parameters
    ----------
    candidates : (k, H, W, 3) float32, mm, candidate geometry maps G_q^1..G_q^k.
    valid : (k, H, W) bool, where each candidate is defined.
    min_votes : a pixel is kept when at least this many candidates are valid there.

    Returns
    -------
    (G (H, W, 3) float32 mm, mask (H, W) bool): for each pixel the valid candidate with the
    smallest summed distance to the other valid candidates.
    """
    c = np.asarray(candidates, dtype=np.float32)
    v = np.asarray(valid, dtype=bool)
    if c.ndim != 4 or c.shape[-1] != 3 or v.shape != c.shape[:3]:
        raise ValueError(f"candidates: expected (k, H, W, 3) with valid (k, H, W); got {c.shape} and {v.shape}")
    votes = v.sum(axis=0)
    mask = votes >= max(1, min_votes)
    out = np.zeros(c.shape[1:], np.float32)
    if not mask.any():
        return out, mask
    # Work on the voting pixels only: (k, P, 3) candidates, (k, k, P) pairwise distances.
    cp = c[:, mask]
    vp = v[:, mask]
    # Each pair's distance computed once: the same float32 values both ways ((a - b)^2 = (b - a)^2), 0 on the diagonal.
    k = len(cp)
    d = np.zeros((k, k, cp.shape[1]), np.float32)
    for i in range(k):
        for j in range(i + 1, k):
            d[i, j] = d[j, i] = np.sqrt(((cp[i] - cp[j]) ** 2).sum(-1))
    cost = np.where(vp, (d * vp[None, :]).sum(axis=1), np.inf)
    best = np.argmin(cost, axis=0)
    out[mask] = cp[best, np.arange(cp.shape[1])]
    return out, mask
