"""Overlay pictures: projected contours of estimated (and ground-truth) poses over the image."""

from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np

from .mesh import Mesh
from .render import Renderer

__all__ = ["draw_pose_contour", "overlay", "montage", "ESTIMATE_COLOR", "TRUTH_COLOR"]

ESTIMATE_COLOR = (0, 255, 0)  # BGR green
TRUTH_COLOR = (255, 128, 0)  # BGR blue-ish


def draw_pose_contour(image: np.ndarray, renderer: Renderer, mesh: Mesh, cam_from_obj: np.ndarray, K: np.ndarray,
                      *, color=ESTIMATE_COLOR, thickness: int = 2, fill_alpha: float = 0.0) -> np.ndarray:
    """Draw the silhouette contour of ``mesh`` at ``cam_from_obj`` on a copy of ``image`` (uint8 BGR)."""
    out = image.copy()
    r = renderer.render(mesh, cam_from_obj, K, image.shape[:2], color=fill_alpha > 0)
    m = r.mask.astype(np.uint8)
    if fill_alpha > 0:
        blend = cv2.addWeighted(out, 1.0 - fill_alpha, r.rgb, fill_alpha, 0)
        out[r.mask] = blend[r.mask]
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, color, thickness, lineType=cv2.LINE_AA)
    return out


def overlay(image: np.ndarray, renderer: Renderer, items: Sequence, K: np.ndarray, *,
            labels: Optional[Sequence[str]] = None) -> np.ndarray:
    """Contours for several objects.

    items : sequence of (mesh, cam_from_obj estimate or None, cam_from_obj truth or None).
    labels : optional text per item, written at the object's projected centre.
    """
    out = image.copy()
    for i, (mesh, est, gt) in enumerate(items):
        if gt is not None:
            out = draw_pose_contour(out, renderer, mesh, gt, K, color=TRUTH_COLOR, thickness=1)
        if est is not None:
            out = draw_pose_contour(out, renderer, mesh, est, K, color=ESTIMATE_COLOR, thickness=2)
            if labels is not None:
                c = K @ (est[:3, :3] @ mesh.center + est[:3, 3])
                if c[2] > 0:
                    u, v = int(c[0] / c[2]), int(c[1] / c[2])
                    cv2.putText(out, labels[i], (u, v), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
                    cv2.putText(out, labels[i], (u, v), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    _legend(out, with_truth=any(gt is not None for _, _, gt in items))
    return out


def _legend(image: np.ndarray, *, with_truth: bool) -> None:
    cv2.putText(image, "estimate", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, ESTIMATE_COLOR, 1, cv2.LINE_AA)
    if with_truth:
        cv2.putText(image, "ground truth", (8, 36), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TRUTH_COLOR, 1, cv2.LINE_AA)


def montage(tiles: Sequence[np.ndarray], *, columns: int = 4, tile_width: int = 320,
            captions: Optional[Sequence[str]] = None) -> np.ndarray:
    """Grid of uint8 BGR images, each resized to ``tile_width`` wide, with an optional caption bar."""
    if not tiles:
        return np.zeros((32, tile_width, 3), np.uint8)
    resized = []
    for i, t in enumerate(tiles):
        h = int(round(t.shape[0] * tile_width / t.shape[1]))
        r = cv2.resize(t, (tile_width, h), interpolation=cv2.INTER_AREA)
        if captions is not None:
            bar = np.full((20, tile_width, 3), 32, np.uint8)
            cv2.putText(bar, str(captions[i])[:48], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
            r = np.vstack([bar, r])
        resized.append(r)
    h = max(r.shape[0] for r in resized)
    resized = [np.vstack([r, np.zeros((h - r.shape[0], tile_width, 3), np.uint8)]) for r in resized]
    while len(resized) % columns:
        resized.append(np.zeros_like(resized[0]))
    rows = [np.hstack(resized[i : i + columns]) for i in range(0, len(resized), columns)]
    return np.vstack(rows)
