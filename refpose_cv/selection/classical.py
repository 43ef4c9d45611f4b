"""Classical template score: oriented chamfer, silhouette and appearance, on sparse template points.

Each template is reduced once to a few hundred points at half resolution: edge points with
their gradient direction, points inside the silhouette with their contrast-normalised
intensity, and points just outside it. A candidate (in-plane angle, template) is scored by
mapping those points onto the query with the candidate's rotation and reading, at the mapped
positions, the query's distance to the nearest edge (and that edge's direction), its mask and
its intensity. Every one of the A x N candidates (A = 36 angles, N = 128 templates) is scored
exactly this way with a few vectorised look-ups: no image is rotated per candidate.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..photometric import local_normalize, to_gray
from .base import QueryCrop

__all__ = ["ClassicalSelector", "edge_features"]


def edge_features(gray_u8: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canny edges (H, W) bool and doubled-angle gradient directions (H, W, 2) float32 (sign-invariant)."""
    g = cv2.GaussianBlur(gray_u8, (0, 0), 1.0)
    edges = cv2.Canny(g, 40, 100, L2gradient=True) > 0
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    ang = 2.0 * np.arctan2(gy, gx)
    return edges, np.stack([np.cos(ang), np.sin(ang)], axis=-1).astype(np.float32)


def _sample(idx: np.ndarray, n: int, rng) -> np.ndarray:
    if len(idx) <= n:
        return idx
    return idx[np.sort(rng.choice(len(idx), size=n, replace=False))]


@dataclass
class ClassicalSelector:
    """Classical template selector (oriented chamfer + silhouette + appearance).

    work_size : resolution (pixels) at which crops are compared.
    n_edge, n_inside, n_outside : points kept per template.
    sigma_px : edge-distance tolerance at ``work_size``.
    w_edge, w_mask, w_gray : weights of the chamfer term, the silhouette term (only when the
        query has a mask) and the intensity correlation inside the silhouette.
    refine_top : candidates re-scored over small shifts and scales (0 disables the second stage).
    """

    work_size: int = 128
    n_edge: int = 128
    n_inside: int = 96
    n_outside: int = 64
    sigma_px: float = 2.0
    w_edge: float = 1.0
    w_mask: float = 1.0
    w_gray: float = 0.5
    refine_top: int = 100
    name: str = "classical"

    def cache_params(self) -> dict:
        """What the cached template features depend on."""
        return {"work": self.work_size, "n": [self.n_edge, self.n_inside, self.n_outside], "version": 3}

    # -- templates -----------------------------------------------------------------------
    def _prepare(self, rgb: np.ndarray) -> np.ndarray:
        g = cv2.resize(to_gray(rgb), (self.work_size, self.work_size), interpolation=cv2.INTER_AREA)
        return local_normalize(g, sigma=3.0)

    def template_features(self, rgbs: np.ndarray, masks: np.ndarray) -> dict:
        rng = np.random.default_rng(0)
        s = self.work_size
        n = len(rgbs)
        edge_pts = np.zeros((n, self.n_edge, 2), np.float32)
        edge_dir = np.zeros((n, self.n_edge, 2), np.float32)
        edge_w = np.zeros((n, self.n_edge), np.float32)
        in_pts = np.zeros((n, self.n_inside, 2), np.float32)
        in_val = np.zeros((n, self.n_inside), np.float32)
        in_w = np.zeros((n, self.n_inside), np.float32)
        out_pts = np.zeros((n, self.n_outside, 2), np.float32)
        out_w = np.zeros((n, self.n_outside), np.float32)
        for i, (rgb, mask) in enumerate(zip(rgbs, masks)):
            gray = self._prepare(rgb)
            m = cv2.resize(mask.astype(np.uint8), (s, s), interpolation=cv2.INTER_NEAREST)
            edges, dirs = edge_features(gray)
            edges &= cv2.dilate(m, np.ones((3, 3), np.uint8)).astype(bool)
            ev, eu = np.nonzero(edges)
            sel = _sample(np.arange(len(eu)), self.n_edge, rng)
            k = len(sel)
            edge_pts[i, :k] = np.stack([eu[sel], ev[sel]], 1)
            edge_dir[i, :k] = dirs[ev[sel], eu[sel]]
            edge_w[i, :k] = 1.0
            inner = cv2.erode(m, np.ones((5, 5), np.uint8)).astype(bool)
            iv, iu = np.nonzero(inner)
            sel = _sample(np.arange(len(iu)), self.n_inside, rng)
            k = len(sel)
            in_pts[i, :k] = np.stack([iu[sel], iv[sel]], 1)
            vals = gray[iv[sel], iu[sel]].astype(np.float32)
            in_val[i, :k] = vals - vals.mean() if k else vals
            in_w[i, :k] = 1.0
            ring = cv2.dilate(m, np.ones((9, 9), np.uint8)).astype(bool) & ~cv2.dilate(m, np.ones((3, 3), np.uint8)).astype(bool)
            ov, ou = np.nonzero(ring)
            sel = _sample(np.arange(len(ou)), self.n_outside, rng)
            k = len(sel)
            out_pts[i, :k] = np.stack([ou[sel], ov[sel]], 1)
            out_w[i, :k] = 1.0
        return {"cls_edge_pts": edge_pts, "cls_edge_dir": edge_dir, "cls_edge_w": edge_w,
                "cls_in_pts": in_pts, "cls_in_val": in_val, "cls_in_w": in_w,
                "cls_out_pts": out_pts, "cls_out_w": out_w}

    # -- queries ---------------------------------------------------------------------------
    def _query_maps(self, query: QueryCrop) -> dict:
        """Per-query look-up tables at ``work_size``: edge distance, nearest edge direction, intensity, mask."""
        s = self.work_size
        gray = self._prepare(query.rgb)
        edges, dirs = edge_features(gray)
        qm = None
        if query.mask is not None:
            qm = cv2.resize(query.mask.astype(np.uint8), (s, s), interpolation=cv2.INTER_NEAREST)
            # Edges far outside the object's mask are clutter.
            edges &= cv2.dilate(qm, np.ones((5, 5), np.uint8)).astype(bool)
        dist, labels = cv2.distanceTransformWithLabels((~edges).astype(np.uint8), cv2.DIST_L2, 5,
                                                       labelType=cv2.DIST_LABEL_PIXEL)
        ev, eu = np.nonzero(edges)
        near_dir = np.zeros((labels.max() + 1, 2), np.float32)
        if len(eu):
            near_dir[labels[ev, eu]] = dirs[ev, eu]
        return {"dist": dist, "near_dir": near_dir[labels], "gray": gray.astype(np.float32),
                "mask": None if qm is None else qm.astype(np.float32)}

    def _map(self, pts, angle, shift, scale):
        """Template points (C, P, 2) -> integer query positions (C, P) and an inside mask.

        Candidate (angle a, template n) means rotate_about_center(query, a) ~ template n, so a
        template point x sits at query position R(-a) (x - c) / scale + c + shift (screen rotation).
        """
        s = self.work_size
        c = (s - 1) / 2.0
        ca, sa = np.cos(angle)[:, None], np.sin(angle)[:, None]
        x, y = (pts[..., 0] - c) / scale[:, None], (pts[..., 1] - c) / scale[:, None]
        # getRotationMatrix2D(angle) maps (x, y) -> (cos x + sin y, -sin x + cos y); its inverse:
        u = ca * x - sa * y + c + shift[:, 0:1]
        v = sa * x + ca * y + c + shift[:, 1:2]
        ui, vi = np.rint(u).astype(np.int32), np.rint(v).astype(np.int32)
        inside = (ui >= 0) & (ui < s) & (vi >= 0) & (vi < s)
        return np.clip(ui, 0, s - 1), np.clip(vi, 0, s - 1), inside

    def _score_candidates(self, qmaps: dict, f: dict, tpl: np.ndarray, angle: np.ndarray,
                          shift: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """Scores (C,) of C candidates (template index, in-plane angle, shift px, scale)."""
        # Oriented chamfer: template edge points against the query's edge distance map.
        ui, vi, inside = self._map(f["cls_edge_pts"][tpl], angle, shift, scale)
        w = f["cls_edge_w"][tpl] * inside
        d = qmaps["dist"][vi, ui]
        nd = qmaps["near_dir"][vi, ui]
        # Template edge directions, mapped onto the query, turn by +angle (array axes): +2 angle doubled.
        c2, s2 = np.cos(2 * angle)[:, None], np.sin(2 * angle)[:, None]
        td = f["cls_edge_dir"][tpl]
        tdx = c2 * td[..., 0] - s2 * td[..., 1]
        tdy = s2 * td[..., 0] + c2 * td[..., 1]
        align = np.clip(nd[..., 0] * tdx + nd[..., 1] * tdy, 0.0, 1.0)
        chamfer = (np.exp(-0.5 * (d / self.sigma_px) ** 2) * align * w).sum(-1)
        score = self.w_edge * chamfer / np.maximum(f["cls_edge_w"][tpl].sum(-1), 1.0)
        # Appearance: correlation of contrast-normalised intensity inside the silhouette.
        ui, vi, inside = self._map(f["cls_in_pts"][tpl], angle, shift, scale)
        w = f["cls_in_w"][tpl] * inside
        q = qmaps["gray"][vi, ui] * w
        q = q - (q.sum(-1) / np.maximum(w.sum(-1), 1.0))[:, None] * w
        t = f["cls_in_val"][tpl] * w
        score = score + self.w_gray * (q * t).sum(-1) / np.sqrt((q * q).sum(-1) * (t * t).sum(-1) + 1e-6)
        if qmaps["mask"] is not None:
            qm = qmaps["mask"]
            fill = (qm[vi, ui] * w).sum(-1) / np.maximum(w.sum(-1), 1.0)
            ui, vi, inside = self._map(f["cls_out_pts"][tpl], angle, shift, scale)
            w = f["cls_out_w"][tpl]
            spill = (qm[vi, ui] * inside * w).sum(-1) / np.maximum(w.sum(-1), 1.0)
            # The query's mask outside the silhouette counts against the template.
            score = score + self.w_mask * 0.5 * (fill + 1.0 - spill)
        return score

    def score(self, query: QueryCrop, features: dict, angles: np.ndarray) -> np.ndarray:
        qmaps = self._query_maps(query)
        n_t = features["cls_edge_pts"].shape[0]
        a_idx, t_idx = np.meshgrid(np.arange(len(angles)), np.arange(n_t), indexing="ij")
        a_idx, t_idx = a_idx.ravel(), t_idx.ravel()
        zeros = np.zeros((len(a_idx), 2))
        ones = np.ones(len(a_idx))
        coarse = self._score_candidates(qmaps, features, t_idx, angles[a_idx], zeros, ones)
        scores = coarse.reshape(len(angles), n_t)
        if self.refine_top <= 0:
            return scores.astype(np.float32)
        # Second stage: the best candidates may be framed slightly differently from the query
        # (occluded or loose boxes); search a few shifts and scales and keep each one's best.
        top = np.argsort(-coarse)[: self.refine_top]
        offs = [(dx, dy, sc) for dx in (-3, 0, 3) for dy in (-3, 0, 3) for sc in (0.92, 1.0, 1.08)]
        best = np.full(len(top), -np.inf)
        for dx, dy, sc in offs:
            sh = np.tile([dx, dy], (len(top), 1)).astype(np.float64)
            v = self._score_candidates(qmaps, features, t_idx[top], angles[a_idx[top]], sh, np.full(len(top), sc))
            best = np.maximum(best, v)
        out = scores - 10.0  # candidates outside the refined set rank below every refined one
        out.ravel()[top] = best
        return out.astype(np.float32)
