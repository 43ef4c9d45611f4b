"""Render-and-compare score of a pose: does the object rendered there look like the query?

The score compares edges, which survive the lighting and material differences between a
render and a photo: every edge pixel of the rendered object (its silhouette and inner
creases/texture edges) is matched to the nearest edge of the query with a compatible
orientation. With a query mask the silhouette IoU is averaged in.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from .constants import SCORE_CANNY_THRESHOLDS

__all__ = ["render_compare_score", "edge_map"]


def edge_map(gray_u8: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canny edges (H, W) bool and gradient orientation (H, W) float32 radians of a uint8 image."""
    g = cv2.GaussianBlur(gray_u8, (0, 0), 1.0)
    edges = cv2.Canny(g, *SCORE_CANNY_THRESHOLDS, L2gradient=True) > 0
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return edges, np.arctan2(gy, gx)


def render_compare_score(
    query_gray: np.ndarray,
    render_gray: np.ndarray,
    render_mask: np.ndarray,
    query_mask: Optional[np.ndarray] = None,
    *,
    sigma_px: float = 2.0,
    w_appearance: float = 1.0,
) -> float:
    """Score in [0, 1] (1: every rendered edge sits on a query edge of the same orientation).

    Parameters
    ----------
    query_gray, render_gray : (S, S) uint8, the query crop and the render at the same crop camera
        (render on a black background, so its silhouette is an edge).
    render_mask : (S, S) bool silhouette of the render.
    query_mask : (S, S) bool visible mask of the query, optional.
    sigma_px : tolerance of the edge distance, pixels.
    w_appearance : weight of the intensity correlation inside the silhouette.
    """
    if not render_mask.any():
        return 0.0
    e_q, o_q = edge_map(query_gray)
    e_r, o_r = edge_map(render_gray)
    band = cv2.dilate(render_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    e_r &= band
    if not e_r.any() or not e_q.any():
        return 0.0
    # Distance from every pixel to the nearest query edge, and which edge that is.
    dist, labels = cv2.distanceTransformWithLabels((~e_q).astype(np.uint8), cv2.DIST_L2, 5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(e_q)
    lab_to_orient = np.zeros(labels.max() + 1, np.float32)
    lab_to_orient[labels[ys, xs]] = o_q[ys, xs]
    ry, rx = np.nonzero(e_r)
    d = dist[ry, rx]
    o_near = lab_to_orient[labels[ry, rx]]
    # Orientation agreement up to sign (dark-on-bright vs bright-on-dark both count).
    align = np.abs(np.cos(o_near - o_r[ry, rx]))
    score = float(np.mean(np.exp(-0.5 * (d / sigma_px) ** 2) * align))
    if w_appearance > 0:
        # Appearance inside the silhouette separates poses whose outlines coincide (symmetric shapes, textured faces).
        inner = cv2.erode(render_mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        if query_mask is not None:
            inner &= query_mask
        if inner.sum() > 50:
            a = query_gray[inner].astype(np.float32)
            b = render_gray[inner].astype(np.float32)
            a -= a.mean()
            b -= b.mean()
            ncc = float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-6))
            score = (score + w_appearance * max(ncc, 0.0)) / (1.0 + w_appearance)
    if query_mask is not None:
        inter = float((query_mask & render_mask).sum())
        union = float((query_mask | render_mask).sum())
        score = 0.5 * (score + inter / max(union, 1.0))
    return score
