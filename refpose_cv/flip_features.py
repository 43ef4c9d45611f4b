"""Local-feature evidence that tells a pose from its flip on a textured object.

A can turned end over end or a box turned about its long axis keeps its outline, and colour statistics
(:mod:`refpose_cv.flips`) see the same print in both, only elsewhere. Local features see *where* the print is:
the query crop's keypoints (SIFT by default) are matched to the keypoints of the render of each candidate pose on
the same crop; a match is the same surface point seen twice, and it agrees with the candidate when the render's
keypoint lies where the query's is (the render is made at the candidate pose, so its keypoint is the
reprojection of the object point under it, the object coordinates G of the render giving the 2D-3D pair). The
evidence of a pose is its count of agreeing matches, squashed to [0, 1) (:meth:`QueryFeatures.score`). Under a
flip the print is elsewhere or upside down: its matches, if any, land far from their query keypoints.
An untextured object gives few matches under every pose, so the evidence is about 0 for all (no decision).

Frames: ``cam_from_obj`` (4, 4) float64, mm. Pixels follow OpenCV's convention.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional, Sequence

import cv2
import numpy as np

from .crop import crop_image, make_crop
from .errors import InputError
from .mesh import Mesh
from .render import Renderer
from .templates import TEMPLATE_LIGHT

__all__ = ["FeatureParams", "QueryFeatures"]

Descriptor = Literal["sift", "orb", "teblid"]


@dataclass(frozen=True)
class FeatureParams:
    """How the query crop and each pose's render are matched.

    size : side of the crop, pixels (the box, enlarged ``enlarge``, resized to it).
    enlarge : the crop's side over the box's longer side.
    descriptor : local feature (:data:`refpose_cv.keypoints.DESCRIPTORS`).
    max_query, max_render : keypoints kept in the query crop and in each render (strongest first).
    ratio : Lowe's ratio test between the two nearest render descriptors.
    radius : a match agrees with a pose when its query and render keypoints are within this fraction of
        ``size`` (it tolerates the few degrees a hypothesis is off after its first iterations).
    half_count : the agreeing-match count above ``min_count`` that scores 0.5.
    min_count : agreeing matches up to this many are taken for chance (a few appear on low-texture objects
        under any pose): score = m / (m + half_count), m = max(n - min_count, 0).
    """

    size: int = 128
    enlarge: float = 1.2
    descriptor: Descriptor = "sift"
    max_query: int = 500
    max_render: int = 400
    ratio: float = 0.85
    radius: float = 0.06
    half_count: float = 10.0
    min_count: int = 4

    def __post_init__(self):
        if not (isinstance(self.size, (int, np.integer)) and 32 <= self.size <= 1024):
            raise InputError(f"size: expected an int in [32, 1024] pixels, got {self.size!r}")
        if self.descriptor not in ("sift", "orb", "teblid"):
            raise InputError(f"descriptor: expected 'sift', 'orb' or 'teblid', got {self.descriptor!r}")
        for name in ("enlarge", "ratio", "radius", "half_count"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name}: expected a finite value > 0, got {v!r}")
        if not (isinstance(self.min_count, (int, np.integer)) and self.min_count >= 0):
            raise InputError(f"min_count: expected an int >= 0, got {self.min_count!r}")
        for name in ("max_query", "max_render"):
            if not (isinstance(getattr(self, name), (int, np.integer)) and getattr(self, name) >= 1):
                raise InputError(f"{name}: expected an int >= 1, got {getattr(self, name)!r}")


def _detect(gray: np.ndarray, region: np.ndarray, params: FeatureParams, n: int) -> tuple:
    """(positions (m, 2) float64 px, descriptors (m, D) or None) of the keypoints of ``gray`` inside ``region``."""
    from .keypoints import _extractor

    detect, _ = _extractor(params.descriptor)
    kps, desc = detect(gray, region.astype(np.uint8) * 255, n)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2)), None
    return np.array([k.pt for k in kps], np.float64), desc


class QueryFeatures:
    """The query crop's keypoints, found once; :meth:`score` rates poses by matches that agree with them.

    Parameters
    ----------
    image : (H, W, 3) uint8 BGR query image; K : (3, 3) float64 its camera.
    mask : (H, W) bool object mask (given or estimated) or None: query keypoints only inside it (dilated by
        ``radius``), else inside the box.
    bbox_xywh : the object's box [x, y, w, h], pixels: the crop is made around it.
    mesh, renderer : the object and the renderer of the candidate poses.
    """

    def __init__(self, image: np.ndarray, K: np.ndarray, mask: Optional[np.ndarray], bbox_xywh, mesh: Mesh,
                 renderer: Renderer, params: FeatureParams = FeatureParams()):
        self.params, self._mesh, self._renderer = params, mesh, renderer
        self.crop = make_crop(bbox_xywh, K, size=params.size, enlarge=params.enlarge)
        gray = cv2.cvtColor(crop_image(image, self.crop), cv2.COLOR_BGR2GRAY)
        S, r = params.size, max(int(round(params.radius * params.size)), 1)
        if mask is not None:
            region = crop_image(mask, self.crop, interpolation=cv2.INTER_NEAREST)
            region = cv2.dilate(region.astype(np.uint8), np.ones((2 * r + 1,) * 2, np.uint8)).astype(bool)
        else:  # the box itself, mapped into the crop
            x, y, w, h = np.asarray(bbox_xywh, np.float64)
            (u0, v0), (u1, v1) = self.crop.to_crop(np.array([[x, y], [x + w, y + h]]))
            region = np.zeros((S, S), bool)
            region[max(int(v0), 0):min(int(np.ceil(v1)), S), max(int(u0), 0):min(int(np.ceil(u1)), S)] = True
        self._uv, self._desc = _detect(gray, region, params, params.max_query)

    @property
    def n_query(self) -> int:
        """Number of query keypoints found."""
        return len(self._uv)

    def counts(self, poses: Sequence[np.ndarray]) -> np.ndarray:
        """(n,) int: matches of the query keypoints to each pose's render that agree with that pose."""
        from .keypoints import _extractor

        out = np.zeros(len(poses), np.int64)
        if self._desc is None or len(self._uv) < 2 or not len(poses):
            return out
        p = self.params
        _, norm = _extractor(p.descriptor)
        matcher = cv2.BFMatcher(norm)
        renders = self._renderer.render_many(self._mesh, list(poses), self.crop.K, (p.size, p.size),
                                             light=TEMPLATE_LIGHT)
        erode = np.ones((5, 5), np.uint8)
        for i, r in enumerate(renders):
            inner = cv2.erode(r.mask.astype(np.uint8), erode).astype(bool)
            uv_r, desc_r = _detect(cv2.cvtColor(r.rgb, cv2.COLOR_BGR2GRAY), inner, p, p.max_render)
            if desc_r is None or len(uv_r) < 2:
                continue
            knn = [m for m in matcher.knnMatch(self._desc, desc_r, k=2) if len(m) == 2]
            good = [m[0] for m in knn if m[0].distance < p.ratio * m[1].distance]
            if not good:
                continue
            qi = np.array([m.queryIdx for m in good])
            ri = np.array([m.trainIdx for m in good])
            # The render is made at the pose: its keypoint is the object point's reprojection under it.
            near = np.linalg.norm(self._uv[qi] - uv_r[ri], axis=1) < p.radius * p.size
            out[i] = int(np.unique(qi[near]).size)
        return out

    def evidence(self, poses: Sequence[np.ndarray]) -> np.ndarray:
        """(n,) int: each pose's agreeing matches beyond chance, max(count - ``min_count``, 0)."""
        return np.maximum(self.counts(poses) - self.params.min_count, 0)

    def score(self, poses: Sequence[np.ndarray]) -> np.ndarray:
        """(n,) float64 in [0, 1): each pose's :meth:`evidence` m squashed, m / (m + ``half_count``)."""
        m = self.evidence(poses).astype(np.float64)
        return m / (m + self.params.half_count)
