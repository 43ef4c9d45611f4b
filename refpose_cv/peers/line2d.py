"""LINE-2D template matching (Hinterstoisser et al., PAMI 2012) as a 6D pose peer of :class:`PoseEstimator`.

LINE-2D is OpenCV contrib's ``cv2.linemod.getDefaultLINE()``: one ColorGradient modality, quantised
gradient orientations at the object's silhouette (63 features per template), spread over T = 5 / 8 px
at two pyramid levels and matched by a similarity percentage. It is neither rotation nor scale
invariant, so this peer

* renders the same N viewpoints as the RefPose template bank (:func:`~refpose_cv.viewpoints.template_poses`,
  lit by :data:`~refpose_cv.templates.TEMPLATE_LIGHT`) and turns each render into one template per
  in-plane step (12 degrees by default): the image is rotated about the principal point, which is
  exactly a rotation ``Rz`` of the camera about its optical axis, and scaled so that the silhouette's
  box has the same longest side (``template_px``) in every template;
* handles scale through the detection box: the query region is a square crop around the box, resized
  so that the box's longest side is ``template_px / g`` for a few factors g (``scales``; g > 1 stands
  for an object partly hidden, whose visible box is smaller than its silhouette);
* uses the mask, when one is given, by putting the object on black as the templates are rendered;
* takes the pose from the best match: the template's rotation, corrected for the object being off
  the optical axis, and the translation along the ray through the matched object centre, at the
  distance ``d * f_query / (f_template * s)`` (``s`` = matched size / template size);
* refines (``refine``) the match's 2D offset and scale, which LINE-2D reports on a 5 px grid and from a
  discrete set, by chamfer alignment of the winning template's 63 features to the query's edges (the
  mask's outline, else Canny edges), then of the whole contour of the mesh rendered at the estimate
  (true perspective); the rotation is the template's throughout.

Frames and units follow :mod:`refpose_cv.geometry`: ``cam_from_obj``, mm, OpenCV camera.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from ..constants import LINE2D_CANNY_THRESHOLDS
from ..crop import Crop, crop_image, make_crop
from ..errors import InputError, InputTypeError
from ..estimator import validate_query
from ..geometry import make_pose, rotation_about_z
from ..objects import CatalogEstimator
from ..mesh import Mesh
from ..plausibility import pose_implausibility
from ..pose_result import PoseResult
from ..render import Renderer
from ..templates import TEMPLATE_LIGHT
from ..viewpoints import template_poses

__all__ = ["Line2DConfig", "Line2DTemplates", "Line2DEstimator", "build_line2d_templates", "pose_from_match"]

log = logging.getLogger(__name__)

# Query images for LINE-2D's match() must be multiples of 160 px on a side (T = 5 at full and 8 at half
# resolution, and an even number of T-cells at half resolution): other sizes crash OpenCV (segmentation
# fault, seen with opencv-contrib 5.1 at 240 and 400 px). A match at full resolution needs 8 * T = 40 px
# of border around the template.
_SIZE_MULTIPLE = 160
_BORDER_PX = 40
# Contour pixels (at most, evenly subsampled) aligned per render-refinement step.
_CONTOUR_POINTS = 400


@dataclass(frozen=True)
class Line2DConfig:
    """Parameters of the LINE-2D peer."""

    n_templates: int = 128
    """[N] viewpoints, the same as the RefPose template bank's."""
    inplane_step_deg: float = 12.0
    """Step of the in-plane rotations added per viewpoint (30 per viewpoint at 12 degrees)."""
    distance_diameters: float = 4.5
    """Camera distance of the template renders, in object diameters: the middle (in 1/distance) of the 3 to 9
    diameters objects are usually seen at. The query distance changes only the perspective (templates are
    rescaled), and LINE-2D gives the distance from the matched scale."""
    template_px: int = 96
    """Longest side of every template's silhouette box, pixels."""
    region_px: int = 320
    """Side of the square query region matched (a multiple of 80, at least template_px + 2 * 40 + 16)."""
    scales: tuple = (0.9, 1.0, 1.15, 1.3)
    """Factors g: the query is matched with the box's longest side at template_px / g."""
    thresholds: tuple = (90.0, 80.0, 65.0, 50.0, 35.0)
    """LINE-2D similarity thresholds, percent, tried in turn until one gives a match at some scale (a high
    threshold first prunes LINE-2D's candidates early, which is faster and, on clutter, more selective)."""
    use_mask: bool = True
    """Put the object on black using the detection's mask (when one is given)."""
    refine: bool = True
    """Chamfer refinement of the best match's 2D offset and scale."""
    refine_shift_px: int = 4
    """Offsets searched by the refinement, +- pixels of the query region."""
    refine_scale: float = 0.08
    """Relative scale change searched by the refinement, +-."""
    render_refine_iterations: int = 2
    """Then align the contour of the mesh rendered at the estimate (full contour, true perspective) this many times."""
    chamfer_cap_px: float = 6.0
    """Distances to the nearest query edge are capped here (robust chamfer)."""

    def __post_init__(self):
        if int(self.n_templates) < 1:
            raise InputError(f"n_templates: expected a positive integer, got {self.n_templates!r}")
        if not 0.5 <= float(self.inplane_step_deg) <= 180.0:
            raise InputError(f"inplane_step_deg: expected 0.5..180, got {self.inplane_step_deg!r}")
        if not 1.0 < float(self.distance_diameters) <= 100.0:
            raise InputError(f"distance_diameters: expected 1..100, got {self.distance_diameters!r}")
        if int(self.template_px) < 32:
            raise InputError(f"template_px: expected >= 32, got {self.template_px!r}")
        r = int(self.region_px)
        if r % _SIZE_MULTIPLE or r < int(self.template_px) + 2 * _BORDER_PX + 16:
            raise InputError(f"region_px: expected a multiple of {_SIZE_MULTIPLE} of at least "
                             f"template_px + {2 * _BORDER_PX + 16}, got {self.region_px!r}")
        if not self.scales or any(not (0.2 <= float(g) <= 5.0) for g in self.scales):
            raise InputError(f"scales: expected factors in 0.2..5, got {self.scales!r}")
        if not self.thresholds or any(not 0.0 < float(x) <= 100.0 for x in self.thresholds):
            raise InputError(f"thresholds: expected percentages in (0, 100], got {self.thresholds!r}")
        if self.refine_shift_px < 0 or not 0.0 <= self.refine_scale < 0.5:
            raise InputError("refine_shift_px / refine_scale: expected >= 0 and 0..0.5")

    @property
    def n_inplane(self) -> int:
        """In-plane rotations per viewpoint."""
        return max(1, int(round(360.0 / float(self.inplane_step_deg))))


@dataclass
class Line2DTemplates:
    """The LINE-2D templates of one mesh, indexed by LINE-2D's template id.

    detector : ``cv2.linemod.Detector`` holding the templates under ``class_id``.
    cam_from_obj : (T, 4, 4) float64, mm; the pose each template shows (in-plane rotation included).
    focal : (T,) float64, pixels; the template camera's focal length.
    center_px : (T, 2) float64, template-image pixel where the object's centre (``mesh.center``) projects.
    box : (T, 4) int, LINE-2D's feature box [x, y, w, h] of each template in its image (a match's x, y
        is where this box's top-left lands in the query).
    features : list of (F, 2) float64, each template's full-resolution features relative to its box.
    distance : float, mm; the templates' camera distance to the object centre (``distance_diameters`` x diameter).
    build_seconds : float.
    """

    detector: object
    class_id: str
    cam_from_obj: np.ndarray
    focal: np.ndarray
    center_px: np.ndarray
    box: np.ndarray
    features: list
    distance: float
    build_seconds: float = 0.0

    @property
    def n(self) -> int:
        """Number of templates (viewpoints x in-plane steps, less any without features)."""
        return len(self.cam_from_obj)


def _silhouette_hull(mask: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Convex hull (P, 2) float64 of a mask's pixel centres, relative to ``center`` (2,) px."""
    ys, xs = np.nonzero(mask)
    pts = np.stack([xs, ys], 1).astype(np.float32)
    return cv2.convexHull(pts).reshape(-1, 2).astype(np.float64) - center


def _inplane_warp(hull: np.ndarray, center: np.ndarray, angle: float, *, side_px: int, canvas: int):
    """Affine map (2, 3) rotating a render about ``center`` by ``angle`` (the camera's ``Rz(angle)``) and
    scaling its silhouette box (``hull`` relative to ``center``) to ``side_px``, centred in a ``canvas``
    image; plus the scale."""
    c, s = np.cos(angle), np.sin(angle)
    Q = np.array([[c, -s], [s, c]])  # u' - c = Q (u - c) is the image of x_cam' = Rz x_cam
    rot = hull @ Q.T
    lo, hi = rot.min(0) - 0.5, rot.max(0) + 0.5  # pixel edges, not centres
    scale = side_px / float(max(hi - lo))
    offset = 0.5 * (canvas - 1) - scale * 0.5 * (lo + hi)
    A = np.hstack([scale * Q, (offset - scale * Q @ center)[:, None]])
    return A, scale


def _add_template(detector, class_id: str, rgb: np.ndarray, mask: np.ndarray):
    """addTemplate of a render (black background), retried on white for objects too dark to show a
    silhouette on black; returns (template id or -1, feature box)."""
    m8 = mask.astype(np.uint8) * 255
    tid, box = detector.addTemplate([rgb], class_id, m8)
    if tid < 0:
        tid, box = detector.addTemplate([np.where(mask[..., None], rgb, np.uint8(255))], class_id, m8)
    return tid, box


def build_line2d_templates(mesh: Mesh, renderer: Renderer, config: Line2DConfig = Line2DConfig(), *,
                           class_id: str = "obj") -> Line2DTemplates:
    """Render the N viewpoints of ``mesh`` once and add ``N * n_inplane`` LINE-2D templates.

    Parameters
    ----------
    mesh : Mesh (mm).
    renderer : Renderer.
    config : Line2DConfig.
    class_id : LINE-2D class name of the templates.

    Returns
    -------
    Line2DTemplates
    """
    t0 = time.perf_counter()
    c = config
    S = int(c.template_px)
    canvas = S + 32
    distance = float(c.distance_diameters) * mesh.diameter
    views = template_poses(int(c.n_templates), mesh.center, distance)
    # Render so that the diameter spans 1.5 S: templates are then mostly downscaled, never far upscaled.
    f_render = 1.5 * S * distance / mesh.diameter
    size = int(np.ceil(2.0 * S / 16.0) * 16)
    K_render = np.array([[f_render, 0.0, 0.5 * (size - 1)], [0.0, f_render, 0.5 * (size - 1)], [0.0, 0.0, 1.0]])
    renders = renderer.render_many(mesh, list(views), K_render, (size, size), light=TEMPLATE_LIGHT)
    detector = cv2.linemod.getDefaultLINE()
    center = K_render[:2, 2]
    angles = 2.0 * np.pi * np.arange(c.n_inplane) / c.n_inplane
    poses, focal, cpx, boxes, feats = [], [], [], [], []
    for view, r in zip(views, renders):
        if r.mask.sum() < 16:
            continue
        hull = _silhouette_hull(r.mask, center)
        for a in angles:
            A, scale = _inplane_warp(hull, center, a, side_px=S, canvas=canvas)
            rgb = cv2.warpAffine(r.rgb, A, (canvas, canvas), flags=cv2.INTER_LINEAR)
            m = cv2.warpAffine(r.mask.astype(np.uint8) * 255, A, (canvas, canvas), flags=cv2.INTER_LINEAR) > 127
            tid, box = _add_template(detector, class_id, rgb, m)
            if tid < 0:
                continue
            if tid != len(poses):  # LINE-2D numbers templates 0, 1, ... per class
                raise RuntimeError(f"LINE-2D returned template id {tid}, expected {len(poses)}")
            poses.append(make_pose(rotation_about_z(a), np.zeros(3)) @ view)
            focal.append(scale * f_render)
            cpx.append(A[:, :2] @ center + A[:, 2])
            boxes.append(box)
            f0 = detector.getTemplates(class_id, tid)[0]
            feats.append(np.array([(f.x, f.y) for f in f0.features], dtype=np.float64))
    if not poses:
        raise InputError(f"mesh {mesh.name!r}: LINE-2D found no silhouette features in any template")
    out = Line2DTemplates(detector, class_id, np.stack(poses), np.asarray(focal), np.stack(cpx),
                          np.asarray(boxes, dtype=np.int64).reshape(-1, 4), feats, distance,
                          build_seconds=time.perf_counter() - t0)
    log.info("LINE-2D: %d templates of %s in %.2f s", out.n, mesh.name, out.build_seconds)
    return out


# -- pose from a match -------------------------------------------------------------------------
def _ray_rotation(ray: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking the optical axis (0, 0, 1) onto the unit ``ray``."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, ray)
    n = np.linalg.norm(axis)
    if n < 1e-12:
        return np.eye(3)
    angle = np.arctan2(n, float(ray[2]))
    R, _ = cv2.Rodrigues(axis / n * angle)
    return R


def pose_from_match(tpl: Line2DTemplates, template_id: int, center_crop: np.ndarray, scale: float,
                    K_crop: np.ndarray, mesh_center: np.ndarray) -> np.ndarray:
    """``cam_from_obj`` (4, 4) of a template matched with its object centre at ``center_crop`` (2,) crop px,
    at ``scale`` times the template's size, in a crop of camera ``K_crop`` (3, 3).

    The template shows the object on its optical axis at distance d. Seen along the ray r through the
    matched centre, the same view is the template's rotation turned by the rotation taking the axis onto
    r; the distance along r is ``d * f / (f_template * scale)``, times ``cos(alpha)^-1.5`` because an
    object off the axis by alpha is imaged magnified by that factor (square root of the area factor).
    """
    ray = np.linalg.solve(K_crop, np.array([center_crop[0], center_crop[1], 1.0]))
    ray /= np.linalg.norm(ray)
    f = float(np.sqrt(K_crop[0, 0] * K_crop[1, 1]))
    magnification = float(ray[2]) ** -1.5
    rho = tpl.distance * f * magnification / (tpl.focal[template_id] * scale)
    R = _ray_rotation(ray) @ tpl.cam_from_obj[template_id, :3, :3]
    return make_pose(R, rho * ray - R @ mesh_center)


def _query_edges(region: np.ndarray, mask: Optional[np.ndarray]) -> np.ndarray:
    """Distance (H, W) float32 to the nearest query edge: the mask's inner outline (where LINE-2D puts a
    template's features: the mask minus its erosion), else Canny edges."""
    if mask is not None:
        m8 = mask.astype(np.uint8)
        edges = (m8 - cv2.erode(m8, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)) > 0
    else:
        gray = cv2.cvtColor(region, cv2.COLOR_BGR2GRAY)
        edges = cv2.Canny(cv2.GaussianBlur(gray, (0, 0), 1.0), *LINE2D_CANNY_THRESHOLDS, L2gradient=True) > 0
    if not edges.any():
        return np.full(region.shape[:2], np.inf, np.float32)
    return cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 3)


def _chamfer_costs(dist: np.ndarray, pts: np.ndarray, center: np.ndarray, shifts: np.ndarray, scales: np.ndarray,
                   cap: float) -> np.ndarray:
    """Capped mean distance (S, X, Y) of ``pts`` (F, 2) scaled about ``center`` by each of ``scales`` (S,) and
    shifted by each of ``shifts`` (X,) x (Y,) px; distances read bilinearly (outside the map: ``cap``)."""
    rel = pts - center
    base = center + scales[:, None, None] * rel[None]  # (S, F, 2)
    u = base[:, None, None, :, 0] + shifts[None, :, None, None]  # (S, X, 1, F)
    v = base[:, None, None, :, 1] + shifts[None, None, :, None]  # (S, 1, Y, F)
    u, v = np.broadcast_arrays(u, v)
    n = u.shape[0] * u.shape[1] * u.shape[2]
    d = cv2.remap(dist, u.reshape(n, -1).astype(np.float32), v.reshape(n, -1).astype(np.float32), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=float(cap))
    return np.minimum(d, cap).mean(-1).reshape(u.shape[:3])


def _refine_offset(dist: np.ndarray, pts: np.ndarray, center: np.ndarray, *, shift_px: int, rel_scale: float,
                   cap: float) -> tuple:
    """Shift (2,) and scale about ``center`` (2,) of the feature points ``pts`` (F, 2) minimising the capped
    mean distance to the query edges, coarse (1 px, 2 %) then fine (0.25 px, 0.5 %); returns (shift, scale)."""
    shift, scale = np.zeros(2), 1.0
    coarse = (np.arange(-shift_px, shift_px + 1, dtype=np.float64),
              1.0 + 0.02 * np.arange(-int(round(rel_scale / 0.02)), int(round(rel_scale / 0.02)) + 1))
    fine = (0.25 * np.arange(-4, 5, dtype=np.float64), 0.005 * np.arange(-4, 5, dtype=np.float64))
    for step, (shifts, scales) in enumerate((coarse, fine)):
        scales = scales if step == 0 else scale + scales
        pts_now = pts + shift
        cost = _chamfer_costs(dist, pts_now, center + shift, shifts, scales, cap)
        # Prefer the unrefined match on ties: a flat cost says nothing.
        i0 = (int(np.argmin(np.abs(scales - scale))), len(shifts) // 2, len(shifts) // 2)
        i = np.unravel_index(int(np.argmin(cost)), cost.shape)
        if cost[i] < cost[i0] - 1e-6:
            shift = shift + np.array([shifts[i[1]], shifts[i[2]]])
            scale = float(scales[i[0]])
    return shift, scale


def _render_refine(renderer: Renderer, mesh: Mesh, pose: np.ndarray, crop: Crop, dist: np.ndarray, *,
                   shift_px: int, rel_scale: float, cap: float) -> np.ndarray:
    """One chamfer alignment of the contour of ``mesh`` rendered at ``pose`` (4, 4) in the crop to the query's
    edge distance map ``dist``: a 2D shift of the object's centre and a scale (1 / distance); the rotation
    follows the ray through the centre. Returns the updated ``cam_from_obj``."""
    size = crop.size
    out = renderer.render(mesh, pose, crop.K, (size, size), color=False)
    m8 = out.mask.astype(np.uint8)
    ys, xs = np.nonzero(m8 - cv2.erode(m8, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT))
    if len(xs) < 8:
        return pose
    pts = np.stack([xs, ys], 1).astype(np.float64)[:: max(1, len(xs) // _CONTOUR_POINTS)]
    X = pose[:3, :3] @ mesh.center + pose[:3, 3]
    uvw = crop.K @ X
    center = uvw[:2] / uvw[2]
    shift, scale = _refine_offset(dist, pts, center, shift_px=shift_px, rel_scale=rel_scale, cap=cap)
    ray_old = X / np.linalg.norm(X)
    ray = np.linalg.solve(crop.K, np.array([center[0] + shift[0], center[1] + shift[1], 1.0]))
    ray /= np.linalg.norm(ray)
    R = _ray_rotation(ray) @ _ray_rotation(ray_old).T @ pose[:3, :3]
    return make_pose(R, np.linalg.norm(X) / scale * ray - R @ mesh.center)


class Line2DEstimator(CatalogEstimator):
    """LINE-2D (OpenCV contrib ``cv2.linemod``) pose estimator with :class:`~refpose_cv.PoseEstimator`'s interface.

    Parameters
    ----------
    meshes : a Mesh, a mesh path, or a dict ``obj_id -> Mesh | path``.
    config : Line2DConfig.
    cache_dir, use_cache : accepted for interface parity and ignored: the templates are rebuilt on first
        use of each object (about 2-4 s on 2 CPU cores) and that time is reported under ``templates``.
    mesh_units : units of mesh files given by path ("mm" default, "cm", "m").
    renderer : an existing Renderer to share; otherwise one is created and owned.
    """

    def __init__(self, meshes, *, config: Line2DConfig = Line2DConfig(), cache_dir=None, use_cache: bool = True,
                 mesh_units: str = "mm", renderer: Optional[Renderer] = None):
        if not isinstance(config, Line2DConfig):
            raise InputTypeError(f"config: expected Line2DConfig, got {type(config).__name__}")
        self.config = config
        self._init_catalog(meshes, mesh_units=mesh_units, renderer=renderer)
        self._templates: dict = {}

    def close(self) -> None:
        """Free the GL context (when owned) and the templates."""
        super().close()
        self._templates.clear()

    def template_bank(self, obj_id=None) -> Line2DTemplates:
        """The LINE-2D templates of ``obj_id``, built on first use."""
        key = self._resolve_id(obj_id)
        tpl = self._templates.get(key)
        if tpl is None:
            tpl = build_line2d_templates(self.mesh(key), self._renderer, self.config, class_id=str(key))
            self._templates[key] = tpl
        return tpl

    # -- estimation ------------------------------------------------------------------------
    def _query(self, image, mask, bbox, K, g: float) -> tuple:
        """The query region for scale factor g: (crop, region (R, R, 3) uint8, region mask or None)."""
        c = self.config
        crop = make_crop(bbox, K, size=c.region_px, enlarge=c.region_px * g / c.template_px)
        region = crop_image(image, crop)
        rmask = None
        if mask is not None and c.use_mask:
            rmask = crop_image(mask, crop, interpolation=cv2.INTER_NEAREST)
            region = np.where(rmask[..., None], region, np.uint8(0))
        return crop, region, rmask

    def estimate(self, image_bgr: np.ndarray, K, *, bbox=None, mask=None, obj_id=None) -> PoseResult:
        """Estimate the 6D pose of one object by LINE-2D template matching.

        Parameters
        ----------
        image_bgr : (H, W, 3) uint8 BGR (or (H, W) gray), as ``cv2.imread`` returns.
        K : (3, 3) camera matrix of the image.
        bbox : [x, y, w, h] detection box in pixels (BOP convention); derived from ``mask`` if omitted.
        mask : (H, W) bool/uint8 visible mask of the object (optional; the object is put on black).
        obj_id : which object (needed when the estimator holds several).

        Returns
        -------
        PoseResult with ``score`` = the LINE-2D similarity / 100 and timings ``templates`` (first-use
        build), ``selection`` (matching), ``refinement`` (chamfer offset/scale) and ``total``; on failure
        ``success`` is False. Bad input raises a ValueError/TypeError subclass naming the argument.
        """
        self._check_open()
        t_start = time.perf_counter()
        image, K, bbox, mask = validate_query(image_bgr, K, bbox, mask)
        key, mesh, tpl, seconds = self._object(obj_id)
        timings = {"templates": seconds}

        t0 = time.perf_counter()
        best = self._best_match(tpl, [self._query(image, mask, bbox, K, float(g)) for g in self.config.scales])
        timings["selection"] = time.perf_counter() - t0
        if best is None:
            timings["refinement"] = 0.0
            timings["total"] = time.perf_counter() - t_start
            return PoseResult.failure(f"LINE-2D: no template matched above {min(self.config.thresholds):g} % "
                                      "similarity", timings=timings, obj_id=key)

        t0 = time.perf_counter()
        pose, unrefined = self._pose_of_match(tpl, mesh, *best)
        timings["refinement"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - t_start
        reason = pose_implausibility(pose, K, bbox, mesh, self._renderer)
        if reason:
            return PoseResult.failure(f"LINE-2D: {reason}", timings=timings, obj_id=key)
        return PoseResult.from_pose(pose, score=float(best[0].similarity) / 100.0, timings=timings, obj_id=key,
                                    coarse_cam_from_obj=unrefined)

    def _best_match(self, tpl: Line2DTemplates, queries: list):
        """(match, crop, region, region mask) of the best similarity over all scale factors, or None.

        The thresholds are tried in turn, highest first: a high one prunes LINE-2D's candidates early.
        """
        best = None
        for threshold in self.config.thresholds:
            for crop, region, rmask in queries:
                matches, _ = tpl.detector.match([region], float(threshold), [tpl.class_id])
                if matches and (best is None or matches[0].similarity > best[0].similarity):
                    best = (matches[0], crop, region, rmask)
            if best is not None:
                break
        return best

    def _pose_of_match(self, tpl: Line2DTemplates, mesh: Mesh, match, crop: Crop, region, rmask) -> tuple:
        """(refined ``cam_from_obj``, unrefined one), both (4, 4) mm, of a LINE-2D match."""
        c = self.config
        tid = int(match.template_id)
        origin = np.array([match.x, match.y], dtype=np.float64)  # the template box's top-left in the region
        center = tpl.center_px[tid] - tpl.box[tid, :2] + origin
        scale = 1.0
        unrefined = pose_from_match(tpl, tid, center, 1.0, crop.K, mesh.center)
        if not c.refine:
            return unrefined, unrefined
        # LINE-2D reports offsets on a 5 px grid and scales from a discrete set: align its features first.
        dist = _query_edges(region, rmask)
        if not np.isfinite(dist).any():
            return pose_from_match(tpl, tid, center, scale, crop.K, mesh.center), unrefined
        shift, scale = _refine_offset(dist, tpl.features[tid] + origin, center, shift_px=c.refine_shift_px,
                                      rel_scale=c.refine_scale, cap=c.chamfer_cap_px)
        pose = pose_from_match(tpl, tid, center + shift, scale, crop.K, mesh.center)
        # Then the whole contour of the mesh rendered at the estimate (true perspective).
        for it in range(c.render_refine_iterations):
            pose = _render_refine(self._renderer, mesh, pose, crop, dist, shift_px=2 if it else c.refine_shift_px,
                                  rel_scale=c.refine_scale / (2 if it else 1), cap=c.chamfer_cap_px)
        return pose, unrefined
