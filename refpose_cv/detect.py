"""Estimation without a given detection: LINE-2D over the whole image proposes boxes, render-and-compare decides.

LINE-2D (the peer :mod:`refpose_cv.peers.line2d`, whose template building is reused as is) matches
templates whose silhouette's longest side is ``template_px``, neither scale nor rotation invariant;
in-plane rotation is covered by its rotated templates and scale here by an image pyramid: the image is
resized by ``template_px / L`` for object sizes L (longest box side, pixels) from ``min_size`` to
``max_size`` of the image's shorter side in steps of ``scale_step``. Every match is a box (the matched
template's feature box, mapped back to the image); boxes are thinned by non-maximum suppression, and
the ``candidates`` most similar go through the full pipeline (:meth:`PoseEstimator.estimate` with that
box). The estimate with the highest render-and-compare score is kept.

Boxes are ``[x, y, w, h]`` float64 pixels (BOP convention) in the full image.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Optional

import cv2
import numpy as np

from .errors import InputError, InputTypeError
from .geometry import validate_K
from .mesh import Mesh
from .render import Renderer

__all__ = ["DetectConfig", "BoxCandidate", "Detection", "Line2DScanner", "scan_image", "box_iou", "nms"]

log = logging.getLogger(__name__)

# LINE-2D's match() needs query sides that are multiples of 160 px (see refpose_cv.peers.line2d).
_SIZE_MULTIPLE = 160


def _default_line2d():
    from .peers.line2d import Line2DConfig

    # Fewer viewpoints and in-plane steps than the peer's default: a box needs a roughly right silhouette,
    # not a pose, and the pyramid multiplies the matching cost.
    return Line2DConfig(n_templates=64, inplane_step_deg=24.0)


@dataclass(frozen=True)
class DetectConfig:
    """Parameters of the whole-image LINE-2D scan."""

    line2d: object = field(default_factory=_default_line2d)
    """The peer's :class:`~refpose_cv.peers.line2d.Line2DConfig` its templates are built with."""
    min_size: float = 0.08
    """Smallest object searched: longest box side as a fraction of the image's shorter side."""
    max_size: float = 0.7
    """Largest object searched, the same fraction."""
    scale_step: float = 1.25
    """Ratio of consecutive object sizes of the pyramid (LINE-2D tolerates about +-10 % of scale)."""
    threshold: float = 70.0
    """LINE-2D similarity threshold, percent."""
    candidates: int = 3
    """Boxes run through the full pipeline; the best render-and-compare score wins."""
    nms_iou: float = 0.4
    """Boxes overlapping a more similar one by more than this IoU are dropped."""
    max_boxes: int = 20
    """Boxes :func:`scan_image` returns at most (the most similar after NMS)."""
    per_scale: int = 200
    """Most similar matches taken from each pyramid level (LINE-2D returns thousands on clutter)."""

    def __post_init__(self):
        from .peers.line2d import Line2DConfig

        if not isinstance(self.line2d, Line2DConfig):
            raise InputTypeError(f"line2d: expected a Line2DConfig, got {type(self.line2d).__name__}")
        if not 0.0 < self.min_size <= self.max_size <= 2.0:
            raise InputError(f"min_size / max_size: expected 0 < min <= max <= 2, got {self.min_size}, {self.max_size}")
        if not self.scale_step > 1.01:
            raise InputError(f"scale_step: expected > 1.01, got {self.scale_step!r}")
        if not 0.0 < self.threshold <= 100.0 or not 0.0 < self.nms_iou <= 1.0:
            raise InputError("threshold (0..100] and nms_iou (0..1]: out of range")
        if min(int(self.candidates), int(self.max_boxes), int(self.per_scale)) < 1:
            raise InputError("candidates / max_boxes / per_scale: expected positive integers, got "
                             f"{self.candidates!r}, {self.max_boxes!r}, {self.per_scale!r}")


@dataclass(frozen=True)
class BoxCandidate:
    """A LINE-2D match as a box: bbox (4,) float64 [x, y, w, h] px of the full image; similarity in percent;
    template_id; scale, the factor the image was resized by."""

    bbox: np.ndarray
    similarity: float
    template_id: int
    scale: float


@dataclass
class Detection:
    """What :meth:`Line2DScanner.estimate` found.

    result : PoseResult of the kept candidate (or a failure).
    chosen : BoxCandidate whose estimate was kept, or None.
    candidates : list of BoxCandidate, most similar first.
    scores : list of float, the render-and-compare score of each candidate tried (0 when it failed).
    """

    result: object
    chosen: Optional[BoxCandidate]
    candidates: list
    scores: list


def box_iou(a, b) -> float:
    """IoU of two boxes [x, y, w, h] (pixels, continuous extents)."""
    ax0, ay0, aw, ah = (float(v) for v in a)
    bx0, by0, bw, bh = (float(v) for v in b)
    iw = max(0.0, min(ax0 + aw, bx0 + bw) - max(ax0, bx0))
    ih = max(0.0, min(ay0 + ah, by0 + bh) - max(ay0, by0))
    inter = iw * ih
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def nms(candidates: list, iou: float, *, limit: Optional[int] = None) -> list:
    """Greedy non-maximum suppression by similarity: a box overlapping a kept one by more than ``iou`` goes;
    at most ``limit`` boxes are kept."""
    order = sorted(candidates, key=lambda c: -c.similarity)
    if not order:
        return []
    boxes = np.array([c.bbox for c in order], dtype=np.float64)
    x0, y0 = boxes[:, 0], boxes[:, 1]
    x1, y1 = x0 + boxes[:, 2], y0 + boxes[:, 3]
    area = boxes[:, 2] * boxes[:, 3]
    alive = np.ones(len(order), bool)
    kept = []
    for i in range(len(order)):
        if not alive[i]:
            continue
        kept.append(order[i])
        if limit is not None and len(kept) >= limit:
            break
        # Vectorised IoU of box i against every later box.
        iw = np.clip(np.minimum(x1[i], x1) - np.maximum(x0[i], x0), 0, None)
        ih = np.clip(np.minimum(y1[i], y1) - np.maximum(y0[i], y0), 0, None)
        inter = iw * ih
        alive &= inter / np.maximum(area[i] + area - inter, 1e-9) <= iou
    return kept


def _pyramid_scales(shape: tuple, template_px: int, config: DetectConfig) -> list:
    """Resize factors ``template_px / L`` for the object sizes L of the pyramid, largest object first."""
    short = float(min(shape[:2]))
    sizes, L = [], config.max_size * short
    while L >= config.min_size * short * 0.999:
        sizes.append(L)
        L /= config.scale_step
    return [template_px / L for L in sizes]


def _padded(image: np.ndarray, s: float) -> np.ndarray:
    """``image`` resized by ``s`` on a black canvas whose sides are multiples of 160 px."""
    H, W = image.shape[:2]
    w, h = max(1, int(round(W * s))), max(1, int(round(H * s)))
    small = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    canvas = np.zeros((int(np.ceil(h / _SIZE_MULTIPLE)) * _SIZE_MULTIPLE,
                       int(np.ceil(w / _SIZE_MULTIPLE)) * _SIZE_MULTIPLE, 3), np.uint8)
    canvas[:h, :w] = small
    return canvas


def scan_image(templates, image: np.ndarray, config: DetectConfig = DetectConfig()) -> list:
    """Box candidates of one object over the whole image, most similar first, after NMS.

    Parameters
    ----------
    templates : :class:`~refpose_cv.peers.line2d.Line2DTemplates` of the object.
    image : (H, W, 3) uint8 BGR.
    config : DetectConfig.

    Returns
    -------
    list of BoxCandidate (up to ``config.max_boxes`` kept by NMS, not only ``config.candidates``).
    """
    found = []
    H, W = image.shape[:2]
    for s in _pyramid_scales(image.shape, config.line2d.template_px, config):
        matches, _ = templates.detector.match([_padded(image, s)], float(config.threshold), [templates.class_id])
        for m in matches[: config.per_scale]:  # LINE-2D sorts its matches by similarity
            bx, by, bw, bh = templates.box[int(m.template_id)]
            box = np.array([m.x, m.y, bw, bh], dtype=np.float64) / s
            if box[0] < W and box[1] < H:
                found.append(BoxCandidate(box, float(m.similarity), int(m.template_id), float(s)))
    return nms(found, config.nms_iou, limit=config.max_boxes)


class Line2DScanner:
    """Whole-image LINE-2D box proposals, with the templates of each object built once (about 3 s).

    Parameters
    ----------
    renderer : the Renderer the templates are rendered with (shared with the estimator).
    config : DetectConfig.
    """

    def __init__(self, renderer: Renderer, config: DetectConfig = DetectConfig()):
        if not isinstance(config, DetectConfig):
            raise InputTypeError(f"config: expected DetectConfig, got {type(config).__name__}")
        self.config = config
        self._renderer = renderer
        self._templates: dict = {}

    def templates(self, key, mesh: Mesh):
        """The LINE-2D templates of object ``key`` (built on first use)."""
        from .peers.line2d import build_line2d_templates

        tpl = self._templates.get(key)
        if tpl is None:
            tpl = build_line2d_templates(mesh, self._renderer, self.config.line2d, class_id=str(key))
            self._templates[key] = tpl
        return tpl

    def scan(self, image: np.ndarray, key, mesh: Mesh) -> list:
        """:func:`scan_image` with object ``key``'s templates."""
        return scan_image(self.templates(key, mesh), image, self.config)

    def estimate(self, estimator, image_bgr: np.ndarray, K, *, obj_id=None) -> Detection:
        """Propose boxes for ``obj_id``, estimate the pose in the best ``config.candidates``, keep the best
        render-and-compare score.

        Parameters
        ----------
        estimator : PoseEstimator (its ``estimate`` runs on each box).
        image_bgr : (H, W, 3) uint8 BGR; K : (3, 3).

        Returns
        -------
        Detection; its ``result`` is a failed PoseResult when no box was found or none gave a pose.
        """
        from .estimator import validate_image
        from .pose_result import PoseResult

        t0 = time.perf_counter()
        image = validate_image(image_bgr, name="image_bgr")
        K = validate_K(K, image_size=image.shape[:2])
        key = estimator._resolve_id(obj_id)
        t1 = time.perf_counter()
        mesh = estimator.mesh(key)
        tpl = self.templates(key, mesh)
        t_templates = time.perf_counter() - t1
        t1 = time.perf_counter()
        candidates = scan_image(tpl, image, self.config)
        t_scan = time.perf_counter() - t1
        best, chosen, scores = None, None, []
        for cand in candidates[: self.config.candidates]:
            res = estimator.estimate(image, K, bbox=cand.bbox, obj_id=key)
            scores.append(res.score if res.success else 0.0)
            if res.success and (best is None or res.score > best.score):
                best, chosen = res, cand
        if best is None:
            reason = ("LINE-2D found no box above {:g} % similarity".format(self.config.threshold) if not candidates
                      else "no candidate box gave a pose")
            best = PoseResult.failure(reason, obj_id=key)
        best = replace(best, timings=dict(best.timings, detection_templates=t_templates, detection=t_scan,
                                          total=time.perf_counter() - t0))
        log.info("no detection given: %d boxes, %d tried, scores %s", len(candidates), len(scores),
                 [round(s, 3) for s in scores])
        return Detection(best, chosen, candidates, scores)
