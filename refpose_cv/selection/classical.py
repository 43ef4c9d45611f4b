"""Classical template score: silhouette, edge orientation and masked appearance correlation.

Each crop is reduced to a low-resolution descriptor (R x R cells): the soft silhouette, the
doubled-angle gradient orientation (contrast-sign invariant, so a dark object on a bright
background matches a rendered one on black), and local-contrast-normalised intensity. All
(angle, template) scores are then a handful of matrix products, so A = 36 in-plane angles
times N = 128 templates cost a few milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..crop import ImageQuery
from ..photometric import local_normalize, to_gray
from .base import rotate_about_center

__all__ = ["ClassicalSelector", "crop_descriptor"]


def crop_descriptor(rgb: np.ndarray, mask: np.ndarray | None, *, cells: int) -> dict:
    """Low-resolution descriptor of one crop.

    Parameters
    ----------
    rgb : (S, S, 3) uint8 BGR.
    mask : (S, S) bool or None.
    cells : R, descriptor resolution.

    Returns
    -------
    dict with ``mask`` (R*R,), ``edge`` (2*R*R,), ``gray`` (R*R,), float32.
    """
    work = 4 * cells  # gradients at 4x the descriptor resolution, then pooled
    g = cv2.resize(to_gray(rgb), (work, work), interpolation=cv2.INTER_AREA)
    g = cv2.GaussianBlur(g, (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx * gx + gy * gy) + 1e-6
    # Doubled angle: opposite gradient signs (object darker or brighter than background) agree.
    c2 = (gx * gx - gy * gy) / mag
    s2 = 2.0 * gx * gy / mag
    strength = np.tanh(mag / 0.08) / mag
    e = np.stack([c2 * strength, s2 * strength], axis=-1)
    e = cv2.resize(e, (cells, cells), interpolation=cv2.INTER_AREA)
    m = np.zeros((cells, cells), np.float32) if mask is None else cv2.resize(
        mask.astype(np.float32), (cells, cells), interpolation=cv2.INTER_AREA)
    a = local_normalize(cv2.resize(to_gray(rgb), (work, work), interpolation=cv2.INTER_AREA), sigma=3.0)
    a = cv2.resize(a.astype(np.float32) / 128.0 - 1.0, (cells, cells), interpolation=cv2.INTER_AREA)
    return {"mask": m.ravel(), "edge": e.reshape(-1), "gray": a.ravel()}


@dataclass
class ClassicalSelector:
    """Classical template selector.

    cells : descriptor resolution R.
    w_edge, w_mask, w_gray : weights of the edge-orientation correlation, the silhouette IoU (used
        only when the query has a mask) and the masked intensity correlation.
    """

    cells: int = 32
    w_edge: float = 1.0
    w_mask: float = 1.0
    w_gray: float = 0.5
    mask_query_edges: bool = False
    name: str = "classical"

    def cache_params(self) -> dict:
        """What the cached template features depend on."""
        return {"cells": self.cells, "version": 4}

    def template_features(self, rgbs: np.ndarray, masks: np.ndarray) -> dict:
        descs = [crop_descriptor(r, m, cells=self.cells) for r, m in zip(rgbs, masks)]
        m = np.stack([d["mask"] for d in descs])
        # Edges are compared inside a slightly dilated silhouette: query clutter elsewhere does not count.
        R = self.cells
        kernel = np.ones((3, 3), np.uint8)
        support = np.stack([cv2.dilate((d["mask"].reshape(R, R) > 0.05).astype(np.uint8), kernel).ravel()
                            for d in descs]).astype(np.float32)
        e = np.stack([d["edge"] for d in descs]) * np.repeat(support, 2, axis=1)
        g = np.stack([d["gray"] for d in descs]) * (m > 0.5)
        return {
            "cls_mask": m.astype(np.float32),
            "cls_support": support,
            "cls_edge": e.astype(np.float32),
            "cls_gray": g.astype(np.float32),
            "cls_inside": (m > 0.5).astype(np.float32),
        }

    def score(self, query: ImageQuery, features: dict, angles: np.ndarray) -> np.ndarray:
        qs = []
        for a in angles:
            rgb = rotate_about_center(query.image, a)
            mask = None if query.mask is None else rotate_about_center(query.mask, a, interpolation=cv2.INTER_NEAREST)
            qs.append(crop_descriptor(rgb, mask, cells=self.cells))
        qe = np.stack([q["edge"] for q in qs])  # (A, 2P)
        if query.mask is not None and self.mask_query_edges:
            R = self.cells
            near = np.stack([cv2.dilate((q["mask"].reshape(R, R) > 0.05).astype(np.uint8), np.ones((3, 3), np.uint8))
                             .ravel() for q in qs]).astype(np.float32)
            qe = qe * np.repeat(near, 2, axis=1)
        qg = np.stack([q["gray"] for q in qs])  # (A, P)
        te, ts = features["cls_edge"], features["cls_support"]
        # Edge correlation, normalised by the query's edge energy inside the template's support.
        num = qe @ te.T
        qe2 = (qe.reshape(len(qs), -1, 2) ** 2).sum(-1)  # (A, P)
        den = np.sqrt(np.maximum(qe2 @ ts.T, 1e-6) * np.maximum((te**2).sum(1), 1e-6)[None])
        score = self.w_edge * num / den
        # Intensity correlation inside the template's silhouette (NCC from sums).
        ti, tg = features["cls_inside"], features["cls_gray"]
        n = np.maximum(ti.sum(1), 1.0)[None]
        sq = qg @ ti.T
        sqq = (qg**2) @ ti.T
        sqt = qg @ tg.T
        st = tg.sum(1)[None]
        stt = (tg**2).sum(1)[None]
        cov = sqt - sq * st / n
        var = np.maximum(sqq - sq**2 / n, 1e-6) * np.maximum(stt - st**2 / n, 1e-6)
        score = score + self.w_gray * cov / np.sqrt(var)
        if query.mask is not None:
            qm = np.stack([q["mask"] for q in qs])
            tm = features["cls_mask"]
            inter = qm @ tm.T
            union = qm.sum(1)[:, None] + tm.sum(1)[None] - inter
            score = score + self.w_mask * inter / np.maximum(union, 1e-6)
        return score.astype(np.float32)
