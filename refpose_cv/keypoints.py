"""Keypoint hypotheses: local features of the query matched to the templates', whose geometry G gives 2D-3D
correspondences and a direct PnP pose (issue 9, "evidence that sees appearance").

The silhouette/edge selector (:mod:`refpose_cv.selection`) cannot tell apart views whose outlines agree; the
printing of a textured object can. Every template's keypoints (SIFT by default) carry the object point of G
under them, so a query keypoint matched to a template keypoint is a 2D-3D correspondence, whatever the view
and the in-plane angle. Matches are pooled over all templates; PnP/RANSAC on all of them, and on the groups of
matches whose templates share a viewing direction, gives poses (with both IPPE solutions when the inliers are
planar), kept when enough matches agree with them. An untextured object gives few distinctive keypoints, so
few matches survive and no hypothesis is returned.

The poses are *hypotheses*: the estimator refines them beside the template hypotheses and keeps the one that
render-and-compare prefers (:meth:`refpose_cv.estimator.PoseEstimator._refine_hypotheses`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from .closing import Closing
from .config import KeypointParams
from .constants import (KEYPOINT_BATCH, KEYPOINT_KNN, KEYPOINT_MAX_QUERY, KEYPOINT_MAX_TEMPLATE,
                        KEYPOINT_MIN_MATCHES, KEYPOINT_PLANAR_RATIO, KEYPOINT_RANSAC_ITERATIONS, KEYPOINT_SAME_POINT_DIAMETERS,
                        KEYPOINT_TEMPLATE_ERODE_PX, KEYPOINT_VIEW_NEIGHBOUR_DEG)
from .crop import ImageQuery
from .errors import InputError, InputTypeError
from .geometry import make_pose, pose_from_rvec_tvec, project_points, rotation_angle_deg
from .mesh import Mesh
from .pnp import RansacParams, solve_pnp
from .atomic import write_npz_atomic
from .render import Renderer, shader_digest
from .templates import TEMPLATE_LIGHT

__all__ = ["TemplateKeypoints", "KeypointHypothesis", "template_keypoints", "cached_template_keypoints",
           "TemplateKeypointCollector",
           "keypoint_hypotheses", "box_region", "keypoints_cache_key"]

log = logging.getLogger(__name__)

DESCRIPTORS = ("sift", "orb", "teblid")
"""Supported local features: SIFT (float, L2), ORB (binary), ORB keypoints with TEBLID descriptors (binary,
OpenCV contrib's learned descriptor; needs no model file)."""


@dataclass(frozen=True)
class TemplateKeypoints:
    """The keypoints of every template of a bank, pooled.

    descriptors : (M, D) float32 (SIFT) or uint8 (ORB, TEBLID).
    points : (M, 3) float32 mm, object point (from G) under each keypoint.
    template : (M,) int32, template index of each keypoint.
    view_dirs : (N, 3) float64 unit vectors, the direction from the object centre to each template's camera,
        object frame (the in-plane angle does not change it).
    descriptor : str, one of :data:`DESCRIPTORS`.
    diameter : float mm, the mesh's.
    seconds : float, time spent extracting the keypoints, summed over the templates (those of a threaded
        :class:`TemplateKeypointCollector` overlap).
    """

    descriptors: np.ndarray
    points: np.ndarray
    template: np.ndarray
    view_dirs: np.ndarray
    descriptor: str
    diameter: float
    seconds: float = 0.0

    @property
    def n(self) -> int:
        """Number of keypoints M over all templates."""
        return len(self.points)


@dataclass(frozen=True)
class KeypointHypothesis:
    """A pose from keypoint matches.

    cam_from_obj : (4, 4) float64 mm, in the camera of the query it came from (crop or image: the same pose).
    inliers : int, matches within the reprojection threshold at that pose.
    matches : int, matches PnP was given (the group of the template viewing directions).
    template : int, the template whose neighbourhood gave the matches.
    """

    cam_from_obj: np.ndarray
    inliers: int
    matches: int
    template: int


def _extractor(descriptor: str):
    """(detect_and_compute(gray, mask, n) -> (keypoints, descriptors), OpenCV norm) of a descriptor name."""
    if descriptor == "sift":
        return (lambda g, m, n: cv2.SIFT_create(nfeatures=n).detectAndCompute(g, m)), cv2.NORM_L2
    if descriptor == "orb":
        return (lambda g, m, n: cv2.ORB_create(nfeatures=n).detectAndCompute(g, m)), cv2.NORM_HAMMING
    if descriptor == "teblid":
        def teblid(g, m, n):
            # 1.00 is TEBLID's sampling scale for ORB keypoints (OpenCV's documentation of TEBLID_create).
            kps = cv2.ORB_create(nfeatures=n).detect(g, m)
            return cv2.xfeatures2d.TEBLID_create(1.00).compute(g, kps)
        return teblid, cv2.NORM_HAMMING
    raise InputError(f"descriptor: expected one of {DESCRIPTORS}, got {descriptor!r}")


def _features(gray: np.ndarray, region: np.ndarray, descriptor: str, n: int) -> tuple:
    """Pixel positions (n, 2) float64 and descriptors (n, D) of the keypoints of ``gray`` inside ``region``."""
    detect, _ = _extractor(descriptor)
    kps, desc = detect(gray, region.astype(np.uint8) * 255, n)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2)), None
    return np.array([k.pt for k in kps], dtype=np.float64), desc


def _template_features(rgb: np.ndarray, geometry: np.ndarray, mask: np.ndarray, descriptor: str) -> tuple:
    """(descriptors, points (n, 3) mm) of one template render: keypoints on the object, off its rim."""
    kernel = np.ones((2 * KEYPOINT_TEMPLATE_ERODE_PX + 1,) * 2, np.uint8)
    inner = cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
    uv, desc = _features(cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY), inner, descriptor, KEYPOINT_MAX_TEMPLATE)
    if desc is None:
        return None, np.zeros((0, 3), np.float32)
    S = mask.shape[0]
    u = np.clip(np.rint(uv[:, 0]).astype(int), 0, S - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 0, S - 1)
    keep = mask[v, u]  # G exists only where the object is
    return desc[keep], geometry[v[keep], u[keep]].astype(np.float32)


def template_keypoints(bank, mesh: Mesh, renderer: Renderer, *, descriptor: str = "sift") -> TemplateKeypoints:
    """Keypoints, descriptors and object points of all templates of ``bank`` (rendered again, in batches).

    Parameters
    ----------
    bank : :class:`~refpose_cv.templates.TemplateBank` of ``mesh``.
    mesh : Mesh (mm).
    renderer : Renderer, reused.
    descriptor : one of :data:`DESCRIPTORS`.
    """
    if not isinstance(mesh, Mesh):
        raise InputTypeError(f"mesh: expected a Mesh, got {type(mesh).__name__}")
    collector = TemplateKeypointCollector(descriptor)  # checks the name before any rendering
    for start in range(0, bank.n, KEYPOINT_BATCH):
        idx = list(range(start, min(start + KEYPOINT_BATCH, bank.n)))
        renders = renderer.render_many(mesh, [bank.cam_from_obj[i] for i in idx], bank.K[idx],
                                       (bank.size, bank.size), light=TEMPLATE_LIGHT)  # the bank's own light
        for i, r in zip(idx, renders):
            collector(i, r)
    return collector.result(bank, mesh)


class TemplateKeypointCollector(Closing):
    """The template keypoints, gathered one template render at a time.

    Passed as ``on_render`` to :func:`~refpose_cv.templates.build_template_bank`, it extracts the keypoints from
    the renders the bank is built from, instead of rendering the N templates a second time (0.65 s per object
    idle at N = 128); :func:`template_keypoints` feeds it its own renders. ``descriptor``: one of
    :data:`DESCRIPTORS`. ``threads`` > 1: the templates' extractions run in that many threads of the collector's
    own while the caller renders the next ones (OpenCV's detectors release the GIL; each template's keypoints
    are computed alone from its own render, so they are the serial ones whatever the scheduling); at most
    ``2 * threads`` renders wait at a time. :meth:`result` (or :meth:`close`, or ``with``) stops the threads.
    """

    def __init__(self, descriptor: str = "sift", *, threads: int = 1):
        _extractor(descriptor)  # checks the name
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise InputError(f"threads: expected an integer >= 1, got {threads!r}")
        self.descriptor = descriptor
        self._parts: dict = {}  # template index -> (descriptors, points) or None when it has no keypoint
        self._seconds = 0.0
        self._threads = threads
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="refpose-keypoints") \
            if threads > 1 else None
        self._waiting: deque = deque()  # (template index, Future) in submission order

    def __call__(self, index: int, render) -> None:
        """Extract the keypoints of template ``index`` from its render (a RenderOutput at the bank's light)."""
        if self._pool is None:
            self._store(int(index), self._extract(render.rgb, render.geometry, render.mask))
            return
        job = self._pool.submit(self._extract, render.rgb, render.geometry, render.mask)
        self._waiting.append((int(index), job))
        while len(self._waiting) > 2 * self._threads:
            self._collect_oldest()

    def _extract(self, rgb: np.ndarray, geometry: np.ndarray, mask: np.ndarray) -> tuple:
        """(descriptors or None, points, seconds) of one template (:func:`_template_features`)."""
        t0 = time.perf_counter()
        d, p = _template_features(rgb, geometry, mask, self.descriptor)
        return d, p, time.perf_counter() - t0

    def _store(self, index: int, extracted: tuple) -> None:
        """Keep what :meth:`_extract` gave for template ``index``."""
        d, p, seconds = extracted
        self._parts[index] = (d, p) if d is not None and len(p) else None
        self._seconds += seconds

    def _collect_oldest(self) -> None:
        """Wait for the oldest extraction sent to the threads and keep it."""
        index, job = self._waiting.popleft()
        self._store(index, job.result())

    def close(self) -> None:
        """Wait for the extractions under way and stop the threads. Safe to call twice."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def result(self, bank, mesh: Mesh) -> Optional[TemplateKeypoints]:
        """The :class:`TemplateKeypoints` of ``bank`` (templates in index order), or None unless every one of its
        ``bank.n`` templates was seen. Waits for the extractions under way and stops the threads."""
        while self._waiting:
            self._collect_oldest()
        self.close()
        if sorted(self._parts) != list(range(bank.n)):
            return None
        parts = [(i, self._parts[i]) for i in range(bank.n) if self._parts[i] is not None]
        _, norm = _extractor(self.descriptor)
        width, dtype = (128, np.float32) if norm == cv2.NORM_L2 else (32, np.uint8)
        D = np.concatenate([d for _, (d, _) in parts]) if parts else np.zeros((0, width), dtype)
        P = np.concatenate([p for _, (_, p) in parts]) if parts else np.zeros((0, 3), np.float32)
        T = np.concatenate([np.full(len(p), i, np.int32) for i, (_, p) in parts]) if parts else np.zeros(0, np.int32)
        return TemplateKeypoints(D, P, T, _view_dirs(bank.cam_from_obj, mesh.center), self.descriptor,
                                 float(mesh.diameter), seconds=self._seconds)


def keypoints_cache_key(bank, mesh: Mesh, descriptor: str) -> str:
    """Hash of every value the template keypoints depend on: the mesh, the bank's poses, cameras and size,
    the template light, the shaders, the descriptor, the extraction constants and OpenCV's version."""
    inputs = {
        "mesh": mesh.content_hash,
        "poses": hashlib.sha1(np.ascontiguousarray(np.round(bank.cam_from_obj, 9)).tobytes()).hexdigest(),
        "K": hashlib.sha1(np.ascontiguousarray(np.round(bank.K, 9)).tobytes()).hexdigest(),
        "size": int(bank.size),
        "light": asdict(TEMPLATE_LIGHT),
        "shaders": shader_digest(),
        "descriptor": descriptor,
        "max_template": KEYPOINT_MAX_TEMPLATE,
        "erode_px": KEYPOINT_TEMPLATE_ERODE_PX,
        "opencv": cv2.__version__,
    }
    return hashlib.sha1(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:20]


def cached_template_keypoints(bank, mesh: Mesh, renderer: Renderer, *, descriptor: str = "sift",
                              cache_dir: Optional[os.PathLike] = None, use_cache: bool = True,
                              collected: Optional[TemplateKeypoints] = None) -> TemplateKeypoints:
    """:func:`template_keypoints`, read from / written to ``cache_dir`` (the template cache's folder when
    None) under :func:`keypoints_cache_key`; a cache that cannot be read or written is logged and skipped.
    ``collected``: the keypoints a :class:`TemplateKeypointCollector` took from the bank's own renders, used
    (and cached) instead of extracting them again when the cache does not hold them."""
    from .templates import default_cache_dir

    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"{mesh.name}-kp-{keypoints_cache_key(bank, mesh, descriptor)}.npz"
    if use_cache and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                desc = z["descriptors"].astype(np.float32) if descriptor == "sift" else z["descriptors"]
                return TemplateKeypoints(desc, z["points"], z["template"],
                                         _view_dirs(bank.cam_from_obj, mesh.center), descriptor, float(mesh.diameter))
        except (OSError, ValueError, KeyError) as exc:
            log.warning("keypoint cache %s unreadable (%s); extracting again", path, exc)
    tk = collected if collected is not None else template_keypoints(bank, mesh, renderer, descriptor=descriptor)
    if use_cache:
        # OpenCV's SIFT descriptors are whole numbers in 0..255: stored as uint8, a quarter of the size, exactly.
        desc = tk.descriptors.astype(np.uint8) if descriptor == "sift" else tk.descriptors
        try:
            write_npz_atomic(path, {"descriptors": desc, "points": tk.points, "template": tk.template})
        except OSError as exc:
            log.warning("could not write keypoint cache %s: %s", path, exc)
    return tk


def _view_dirs(cam_from_obj: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(N, 3) unit directions from ``center`` to each camera, object frame."""
    R, t = cam_from_obj[:, :3, :3], cam_from_obj[:, :3, 3]
    eye = -np.einsum("nji,nj->ni", R, t)  # camera centre in the object frame: -R^T t
    d = eye - np.asarray(center, dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def box_region(size: int, box_crop: np.ndarray) -> np.ndarray:
    """(size, size) bool: the pixels of a crop inside a box ``[x0, y0, x1, y1]`` given in crop pixels."""
    x0, y0, x1, y1 = np.asarray(box_crop, dtype=np.float64)
    region = np.zeros((size, size), bool)
    c0, r0 = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
    c1, r1 = min(int(np.ceil(x1)) + 1, size), min(int(np.ceil(y1)) + 1, size)
    region[r0:r1, c0:c1] = True
    return region


def _match(q_desc: np.ndarray, tk: TemplateKeypoints, ratio: float) -> tuple:
    """(query indices, template keypoint indices) of the matches that pass a ratio test.

    The second neighbour of the ratio test is the nearest descriptor of a *different* object point: nearby
    templates see the same surface point with almost the same descriptor, which a plain ratio test would
    take for an ambiguity. A keypoint whose k nearest all lie on one object point passes.
    """
    _, norm = _extractor(tk.descriptor)
    k = min(KEYPOINT_KNN, tk.n)
    knn = [ms for ms in cv2.BFMatcher(norm).knnMatch(q_desc, tk.descriptors, k=k) if len(ms) == k]
    if not knn:
        return np.zeros(0, int), np.zeros(0, int)
    qi = np.array([ms[0].queryIdx for ms in knn])
    idx = np.array([[m.trainIdx for m in ms] for ms in knn])  # (n, k)
    dist = np.array([[m.distance for m in ms] for ms in knn], dtype=np.float64)
    far = np.linalg.norm(tk.points[idx] - tk.points[idx[:, :1]], axis=2) > KEYPOINT_SAME_POINT_DIAMETERS * tk.diameter
    has_other = far.any(axis=1)
    other = dist[np.arange(len(idx)), np.argmax(far, axis=1)]
    keep = ~has_other | (dist[:, 0] < ratio * other)
    return qi[keep], idx[keep, 0]


def keypoint_hypotheses(query: ImageQuery, region: np.ndarray, tk: TemplateKeypoints, params: KeypointParams,
                        *, rng=None) -> list:
    """Up to ``params.hypotheses`` poses of the object in ``query`` from keypoint matches, most inliers first.

    Parameters
    ----------
    query : the query crop (S, S, 3) uint8 BGR with its camera ``K`` (3, 3).
    region : (S, S) bool, where the object may be (its mask, or its box).
    tk : the bank's :class:`TemplateKeypoints`, same descriptor as ``params.descriptor``.
    params : :class:`~refpose_cv.config.KeypointParams`.
    rng : seeds RANSAC.

    Returns a list of :class:`KeypointHypothesis`; empty (not an error) for an untextured object or too few
    matches.
    """
    if not isinstance(params, KeypointParams):
        raise InputTypeError(f"params: expected KeypointParams, got {type(params).__name__}")
    if tk.descriptor != params.descriptor:
        raise InputError(f"tk: keypoints of {tk.descriptor!r}, expected {params.descriptor!r}")
    if params.hypotheses == 0 or tk.n < KEYPOINT_MIN_MATCHES:
        return []
    gray = cv2.cvtColor(query.image, cv2.COLOR_BGR2GRAY)
    uv, desc = _features(gray, region, params.descriptor, KEYPOINT_MAX_QUERY)
    if desc is None or len(uv) < KEYPOINT_MIN_MATCHES:
        return []
    qi, ti = _match(desc, tk, params.ratio)
    if len(qi) < max(KEYPOINT_MIN_MATCHES, params.min_inliers):
        return []
    return _grouped_pnp(uv[qi], tk.points[ti].astype(np.float64), tk.template[ti], tk, query.K, params, rng)


def _grouped_pnp(img_pts, obj_pts, owner, tk: TemplateKeypoints, K, params: KeypointParams, rng) -> list:
    """PnP on all matches, then on the matches of each template neighbourhood (templates by vote, best
    first); distinct poses kept, most inliers first.

    A neighbourhood is every template whose viewing direction is within ``KEYPOINT_VIEW_NEIGHBOUR_DEG`` of
    the voted one: the matches of one view land there, and restricting RANSAC to them raises its inlier
    ratio when several views compete. A template already inside a tried neighbourhood is not tried again.
    """
    votes = np.bincount(owner, minlength=len(tk.view_dirs))
    cos_nb = np.cos(np.radians(KEYPOINT_VIEW_NEIGHBOUR_DEG))
    groups, tried = [(np.ones(len(owner), bool), int(np.argmax(votes)))], []
    for t in np.argsort(-votes, kind="stable"):
        if votes[t] < params.min_inliers or len(tried) >= 2 * params.hypotheses:
            break
        if not any(tk.view_dirs[t] @ tk.view_dirs[s] >= cos_nb for s in tried):
            tried.append(int(t))
            groups.append((tk.view_dirs[owner] @ tk.view_dirs[t] >= cos_nb, int(t)))
    out = []
    for near, t in groups:
        for hyp in _pnp_group(img_pts[near], obj_pts[near], K, params, rng, t):
            if not any(_same_rotation(hyp, h) for h in out):
                out.append(hyp)
    out.sort(key=lambda h: -h.inliers)
    return out[: params.hypotheses]


def _same_rotation(a: KeypointHypothesis, b: KeypointHypothesis) -> bool:
    """Two hypotheses closer in rotation than half ``KEYPOINT_VIEW_NEIGHBOUR_DEG`` are one."""
    return rotation_angle_deg(a.cam_from_obj[:3, :3], b.cam_from_obj[:3, :3]) < KEYPOINT_VIEW_NEIGHBOUR_DEG / 2


def _pnp_group(img_pts, obj_pts, K, params: KeypointParams, rng, template: int) -> list:
    """Poses of one group of matches with at least ``params.min_inliers`` inliers, most inliers first.

    RANSAC's pose, and where its inliers lie on one plane (a box face) also both solutions of IPPE on them:
    a small plane seen at this scale has two poses that reproject almost alike (the planar ambiguity), and
    RANSAC's local refinement may settle in the wrong one.
    """
    if len(img_pts) < params.min_inliers:
        return []
    res = solve_pnp(img_pts, obj_pts, K, reproj_px=params.reproj_px, rng=rng,
                    ransac=RansacParams(iterations=KEYPOINT_RANSAC_ITERATIONS, min_points=params.min_inliers))
    if not res.success:
        return []
    poses = [res.cam_from_obj]
    inl = _reprojection_errors(res.cam_from_obj, img_pts, obj_pts, K) < params.reproj_px
    if inl.sum() >= 4 and _is_planar(obj_pts[inl]):
        poses += _planar_poses(img_pts[inl], obj_pts[inl], K)
    out = []
    for pose in poses:
        if not np.all(np.isfinite(pose)) or pose[2, 3] <= 0:
            continue
        n_in = int((_reprojection_errors(pose, img_pts, obj_pts, K) < params.reproj_px).sum())
        if n_in >= params.min_inliers:
            out.append(KeypointHypothesis(pose, n_in, len(img_pts), template))
    return sorted(out, key=lambda h: -h.inliers)


def _planar_poses(img_pts, obj_pts, K) -> list:
    """Both IPPE poses (4, 4) of planar correspondences, solved in the plane's own frame (IPPE wants z = 0)."""
    c = obj_pts.mean(0)
    _, _, plane_R_obj = np.linalg.svd(obj_pts - c)  # rows: the plane's two axes, then its normal
    if np.linalg.det(plane_R_obj) < 0:
        plane_R_obj[2] *= -1.0
    on_plane = (obj_pts - c) @ plane_R_obj.T
    on_plane[:, 2] = 0.0
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(np.ascontiguousarray(on_plane), np.ascontiguousarray(img_pts), K, None,
                                             flags=cv2.SOLVEPNP_IPPE)
    plane_from_obj = make_pose(plane_R_obj, -plane_R_obj @ c)
    return [pose_from_rvec_tvec(r, t) @ plane_from_obj for r, t in zip(rvecs, tvecs)] if n else []


def _reprojection_errors(cam_from_obj, img_pts, obj_pts, K) -> np.ndarray:
    """(n,) pixels between ``img_pts`` (n, 2) and the projections of ``obj_pts`` (n, 3) mm."""
    return np.linalg.norm(project_points(obj_pts, cam_from_obj, K) - img_pts, axis=1)


def _is_planar(points: np.ndarray) -> bool:
    """Whether (n, 3) points lie on a plane, up to ``KEYPOINT_PLANAR_RATIO`` of their spread."""
    sv = np.linalg.svd(points - points.mean(0), compute_uv=False)
    return bool(sv[2] <= KEYPOINT_PLANAR_RATIO * sv[0])
