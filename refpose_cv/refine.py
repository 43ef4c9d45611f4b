"""Classical render-and-compare refinement (the counterpart of the paper's learned refiner).

Each of the M iterations (paper: M = 5): crop the query around the object's projection at
the current pose, render the reference I_r, G_r there, compute DIS flow query -> reference,
carry G_r onto the query, and solve PnP from the current pose. The iterations stop early
once the update falls below the convergence thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import cv2
import numpy as np

from .config import RefineParams
from .constants import BACKGROUND_RING_PX, RIM_ERODE_PX
from .contour import boundary_trust, contour_matches, query_edges, subpixel_mask_matches, tangential_motion
from .crop import Crop, ImageQuery, crop_image, make_crop
from .flow import FlowEstimator, flow_and_valid, warp_geometry
from .geometry import make_pose, project_points, rotation_angle_deg
from .light_fit import fit_light_at
from .mesh import Mesh
from .photometric import NORMALIZE_SIGMA, local_normalize, to_gray
from .pnp import PnPResult, RansacParams, correspondences_from_map, solve_pnp
from .pnp_weighted import refine_point_line_lm, solve_pnp_weighted
from .render import Light, Renderer, RenderOutput
from .resolution import degrade_to, upsampling_factor
from .scoring import render_compare_score
from .templates import TEMPLATE_LIGHT

__all__ = ["RefineState", "refine_classical", "projected_bbox", "FirstStep", "first_step", "query_light_at"]


@dataclass(frozen=True)
class RefineState:
    """Where a refinement stands.

    cam_from_obj : (4, 4) float64 mm, current estimate.
    iterations : updates applied so far.
    converged : the last update was below the thresholds.
    agreement : render-and-compare score in [0, 1] at ``cam_from_obj`` (:func:`~refpose_cv.scoring.render_compare_score`).
    view : the query crop and reference render at ``cam_from_obj`` that measured ``agreement`` (set by
        :func:`refine_classical`), with the query and parameters it was made for; a later
        :func:`refine_classical` from this state reuses it instead of rendering the same pose again.
    light : with ``RefineParams.query_light``, the light the reference is shaded under, fitted to the query at
        this refinement's first view (:func:`~refpose_cv.light_fit.fit_light_at`) and kept for its later
        iterations; None before that, and with the template light.
    """

    cam_from_obj: np.ndarray
    iterations: int = 0
    converged: bool = False
    agreement: float = 0.0
    view: Optional["_ViewMemo"] = field(default=None, repr=False, compare=False)
    light: Optional[Light] = None


def projected_bbox(mesh: Mesh, cam_from_obj: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Box [x, y, w, h] (float64 px) of the mesh's bounding-box corners projected at a pose."""
    lo, hi = mesh.bbox_min, mesh.bbox_max
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    uv = project_points(corners, cam_from_obj, K)
    a, b = uv.min(0), uv.max(0)
    return np.array([a[0], a[1], max(b[0] - a[0], 2.0), max(b[1] - a[1], 2.0)])


def _textured(gray_u8: np.ndarray, mask: np.ndarray, *, keep: float = 0.5) -> np.ndarray:
    """Pixels of ``mask`` whose local structure (smallest structure-tensor eigenvalue) is in the top
    ``keep`` share: DIS interpolates flow across flat regions, and those pixels carry little information."""
    if not mask.any():
        return mask
    ev = cv2.cornerMinEigenVal(gray_u8, 5, 3)
    thr = np.quantile(ev[mask], 1.0 - keep)
    return mask & (ev >= thr)


def _reference_on_background(ref_rgb, ref_mask, query_rgb, background: str, query_mask=None,
                             fill_px: int = 9) -> np.ndarray:
    """The rendered reference over a background, so that its rim shows contrast like the query's.

    ``"query"``: the query crop itself (same clutter at the rim, but flow near the rim then prefers
    zero motion); ``"mean"``: the query's mean colour around the object (rim contrast without
    texture to lock onto); ``"black"``: the renderer's own background; ``"query_filled"``: the query crop with
    the object's region (``query_mask`` (S, S) bool, or None, united with ``ref_mask``, dilated by a
    ``fill_px`` square kernel) filled by that mean colour, so that the clutter stays and no copy of the query's own
    object lies around the render.
    """
    if background == "black":
        return ref_rgb
    if background in ("mean", "query_filled"):
        ring = cv2.dilate(ref_mask.astype(np.uint8), np.ones((BACKGROUND_RING_PX, BACKGROUND_RING_PX), np.uint8)).astype(bool) & ~ref_mask
        fill = query_rgb[ring].mean(axis=0) if ring.any() else query_rgb.reshape(-1, 3).mean(axis=0)
        out = np.empty(query_rgb.shape, np.uint8)
        out[...] = fill.astype(np.uint8)
        if background == "query_filled":
            region = ref_mask if query_mask is None else ref_mask | np.asarray(query_mask, bool)
            region = cv2.dilate(region.astype(np.uint8), np.ones((fill_px, fill_px), np.uint8))
            out = cv2.copyTo(np.ascontiguousarray(query_rgb, np.uint8), 1 - region, out)
    else:
        out = np.array(query_rgb, np.uint8, order="C")
    # OpenCV's masked copy: np.where(ref_mask[..., None], ref_rgb, background) bit for bit, ~2x faster.
    return cv2.copyTo(np.ascontiguousarray(ref_rgb), np.ascontiguousarray(ref_mask, bool).view(np.uint8), out)


@dataclass(frozen=True)
class _View:
    """The query and the reference render at one pose, on the crop around the pose's projection.

    crop : the crop; rgb : (S, S, 3) uint8 query crop; norm : (S, S) uint8, its locally normalised gray;
    mask : (S, S) bool query mask or None; ref : the (sharp) render at the pose; upsampling : the factor s the
    reference's appearance is degraded by before it is compared with the query (1: compared sharp);
    untrusted : (S, S) bool, the query's ``untrusted`` mask boundary on the crop, or None; light : the light
    ``ref`` is shaded under.
    """

    crop: Crop
    rgb: np.ndarray
    norm: np.ndarray
    mask: Optional[np.ndarray]
    ref: RenderOutput
    upsampling: float = 1.0
    untrusted: Optional[np.ndarray] = None
    light: Light = TEMPLATE_LIGHT


@dataclass(frozen=True)
class _ViewMemo:
    """A :class:`_View` with what it was made from: the query (by identity), the mesh, the pose and the crop."""

    view: _View
    query: ImageQuery
    mesh: Mesh
    pose: np.ndarray
    size: int
    enlarge: float
    match_resolution: bool = False

    def matches(self, query: ImageQuery, mesh: Mesh, pose: np.ndarray, params: RefineParams,
                light: Optional[Light] = None) -> bool:
        """Whether ``_view_at(query, pose, mesh, ., params, light)`` would make this very view (same inputs; a
        ``light`` of None, one to be fitted, matches the view's own)."""
        return (self.query is query and self.mesh is mesh and self.size == params.size
                and self.enlarge == params.enlarge and self.match_resolution == params.match_resolution
                and np.array_equal(self.pose, pose) and (light is None or self.view.light == light))


def _query_crop(query: ImageQuery, pose: np.ndarray, mesh: Mesh, params: RefineParams) -> tuple:
    """(crop, query crop (S, S, 3) uint8, its mask (S, S) bool or None) around the mesh projected at ``pose``."""
    crop = make_crop(projected_bbox(mesh, pose, query.K), query.K, size=params.size, enlarge=params.enlarge)
    q_mask = None if query.mask is None else crop_image(query.mask, crop, interpolation=cv2.INTER_NEAREST)
    return crop, crop_image(query.image, crop), q_mask


def query_light_at(query: ImageQuery, pose: np.ndarray, mesh: Mesh, renderer: Renderer, params: RefineParams) -> Light:
    """The query's light fitted on the refinement crop at ``pose`` (4, 4) mm
    (:func:`~refpose_cv.light_fit.fit_light_at`; ``TEMPLATE_LIGHT`` where the fit is ill-posed)."""
    crop, q_rgb, q_mask = _query_crop(query, pose, mesh, params)
    return fit_light_at(renderer, mesh, pose, crop.K, q_rgb, q_mask, TEMPLATE_LIGHT, params.light_fit).light


def _view_at(query: ImageQuery, pose: np.ndarray, mesh: Mesh, renderer: Renderer, params: RefineParams,
             light: Optional[Light] = None) -> _View:
    """Crop the query around the mesh projected at ``pose`` and render the reference there, under ``light``;
    None: ``TEMPLATE_LIGHT``, or with ``params.query_light`` the query's own (``query.light``, else fitted at this
    view: :func:`~refpose_cv.light_fit.fit_light_at`; ``TEMPLATE_LIGHT`` where the fit is ill-posed)."""
    crop, q_rgb, q_mask = _query_crop(query, pose, mesh, params)
    if light is None:
        light = TEMPLATE_LIGHT
        if params.query_light:
            light = query.light if query.light is not None else \
                fit_light_at(renderer, mesh, pose, crop.K, q_rgb, q_mask, TEMPLATE_LIGHT, params.light_fit).light
    ref = renderer.render(mesh, pose, crop.K, (params.size, params.size), light=light)
    # Resolution matching: an enlarged crop holds less detail than the sharp render.
    s = upsampling_factor(crop) if params.match_resolution else 1.0
    untrusted = None if query.untrusted is None else crop_image(query.untrusted, crop, interpolation=cv2.INTER_NEAREST)
    return _View(crop, q_rgb, local_normalize(to_gray(q_rgb)), q_mask, ref, s, untrusted, light)


def _carried_geometry(view: _View, flow: FlowEstimator, params: RefineParams) -> tuple:
    """(G_q (S, S, 3) float32 mm, valid (S, S) bool, flow (S, S, 2) float32 px): G_r carried onto the query by
    the flow query -> reference (no random draw yet), both images normalised at ``params.flow_sigma``."""
    ref = view.ref
    # Degraded after it is put on its background, so that its rim blends with that background as the query's does.
    pasted = _reference_on_background(ref.rgb, ref.mask, view.rgb, params.background, view.mask,
                                      params.fill_px)
    r = local_normalize(to_gray(degrade_to(pasted, view.upsampling)), sigma=params.flow_sigma)
    # The view's own normalised query unless refine_flow_sigma asks for another window.
    q = view.norm if params.flow_sigma == NORMALIZE_SIGMA else local_normalize(to_gray(view.rgb), sigma=params.flow_sigma)
    f, ok = flow_and_valid(flow, q, r, params.fb_check)
    # Pixels on the rim and in flat regions carry unreliable flow: keep the inner, textured ones.
    inner = cv2.erode(ref.mask.astype(np.uint8), np.ones((RIM_ERODE_PX, RIM_ERODE_PX), np.uint8)).astype(bool)
    g, valid = warp_geometry(ref.geometry, inner & _textured(r, inner), f, ok)
    if view.mask is not None:
        valid &= view.mask
    return g, valid, f


def _flow_correspondences(view: _View, flow: FlowEstimator, params: RefineParams, rng, carried=None) -> tuple:
    """(image points (n, 2) px, object points (n, 3) mm): G_r carried onto the query by flow query -> reference
    (``carried``: :func:`_carried_geometry` of this view, when computed before)."""
    g, valid, f = carried if carried is not None else _carried_geometry(view, flow, params)
    img_pts, obj_pts = correspondences_from_map(g, valid, max_points=params.max_points, rng=rng)
    if params.subpixel and len(img_pts):
        img_pts = img_pts + rounding_shift(f, img_pts)
    return img_pts, obj_pts


def rounding_shift(flow: np.ndarray, img_pts: np.ndarray) -> np.ndarray:
    """Where the query match of each nearest-neighbour-warped 3D point really is, relative to its pixel.

    The warp pairs query pixel p with the reference pixel round(p + f(p)); the flow being locally a
    translation, that reference pixel's match in the query is p + round(p + f(p)) - (p + f(p)).

    Parameters
    ----------
    flow : (S, S, 2) float32 px, query -> reference.
    img_pts : (n, 2) float64 px, integer query pixels (u, v).

    Returns
    -------
    (n, 2) float64 px, each component in [-0.5, 0.5].
    """
    u, v = img_pts[:, 0].astype(np.int64), img_pts[:, 1].astype(np.int64)
    target = img_pts + flow[v, u].astype(np.float64)
    return np.rint(target) - target


def _silhouette(view: _View, params: RefineParams) -> tuple:
    """The silhouette correspondences of a view: (image points (m, 2) px, object points (m, 3) mm)."""
    return _view_matches(view, params)[:2]


def _view_matches(view: _View, params: RefineParams) -> tuple:
    """The view's silhouette matches (:func:`~refpose_cv.contour.contour_matches`' four arrays): on the query
    mask's sub-pixel boundary (:func:`~refpose_cv.contour.subpixel_mask_matches`) with ``silhouette_subpixel``
    and a mask, otherwise on the query edges of :func:`_view_edges`."""
    if params.silhouette_subpixel and view.mask is not None:
        # Both masks blurred by one camera pixel (at least one crop pixel): the query mask is the camera's
        # sampling enlarged by the crop, a staircase of that step, which the render at crop resolution is not.
        sigma = max(1.0, upsampling_factor(view.crop))
        return subpixel_mask_matches(view.ref.mask, view.ref.geometry, view.mask, sigma_px=sigma,
                                     untrusted=view.untrusted)
    e, dirs = _view_edges(view)
    return contour_matches(view.ref.mask, view.ref.geometry, e, dirs)


def _view_edges(view: _View) -> tuple:
    """The query edges the silhouette is matched to (:func:`~refpose_cv.contour.query_edges`), less the mask
    boundary the query marks ``untrusted`` (``box_mask_snap_trust``)."""
    e, dirs = query_edges(view.norm, view.mask)
    return (e if view.untrusted is None else e & ~view.untrusted), dirs


def _copies(weight: float, n_flow: int, n_silhouette: int) -> int:
    """How many times the silhouette's ``n_silhouette`` (> 0) matches are repeated so that they weigh ``weight``
    times the ``n_flow`` flow correspondences (at least once)."""
    return max(int(np.ceil(weight * max(n_flow, 1) / n_silhouette)), 1)


def _add_contour(view: _View, img_pts: np.ndarray, obj_pts: np.ndarray, weight: float, silhouette: tuple) -> tuple:
    """The flow correspondences plus silhouette ones (``silhouette``: :func:`_silhouette` of this view), repeated
    to ``weight`` times their number.

    Silhouette correspondences constrain textureless objects, where flow has little to follow.
    """
    c_img, c_obj = silhouette
    if not len(c_img):
        return img_pts, obj_pts
    reps = _copies(weight, len(img_pts), len(c_img))
    return np.vstack([img_pts] + [c_img] * reps), np.vstack([obj_pts] + [c_obj] * reps)


# -- own-boundary silhouette term (issue 9, eighth session, branch occl8): RefineParams.occlusion_aware, .slide --
def _own_boundary(view: _View, params: RefineParams) -> bool:
    """Whether this view's silhouette matches are those of :func:`_trusted_silhouette`, made ready by
    :func:`_own_silhouette` (``silhouette_slide``, or ``occlusion_aware`` or ``silhouette_normal`` where a mask is
    known)."""
    on_mask = (params.occlusion_aware or params.silhouette_normal) and view.mask is not None
    return params.contour_weight > 0 and (params.silhouette_slide or on_mask)


def _trusted_silhouette(view: _View, image_hw: tuple, params: RefineParams) -> tuple:
    """The silhouette matches of a view on its (visible) mask with their trust: (image points (m, 2) px,
    object points (m, 3) mm, weights (m,) in [0, 1], normals (m, 2), offsets (m,) px of
    :func:`~refpose_cv.contour.contour_matches`). ``image_hw``: (H, W) of the query image, whose border cuts the
    mask where the crop extends past it. Weights are 1 unless ``occlusion_aware`` (and a mask); without a mask the
    matches are on the query's edges (:func:`~refpose_cv.contour.query_edges`)."""
    c_img, c_obj, offsets, normals = _view_matches(view, params)
    if not (params.occlusion_aware and view.mask is not None):
        return c_img, c_obj, np.ones(len(c_img)), normals, offsets
    inside = crop_image(np.ones(tuple(image_hw), np.uint8), view.crop, interpolation=cv2.INTER_NEAREST)
    w = boundary_trust(offsets, c_img, inward_tol_px=params.occlusion_inward_tol_px,
                       inward_weight=params.occlusion_inward_weight, outside=inside == 0)
    return c_img, c_obj, w, normals, offsets


def _own_silhouette(params: RefineParams, silhouette: tuple, carried: tuple) -> tuple:
    """The matches of :func:`_trusted_silhouette` as :func:`_solve` takes them: (image points (m, 2) px, object
    points (m, 3) mm, weights (m,) float64 of mean 1, so that the silhouette's total weight stays
    ``contour_weight`` times the flow correspondences'); with ``silhouette_slide`` each image point moved along
    the contour by the flow's motion there (:func:`~refpose_cv.contour.tangential_motion`; ``carried``:
    :func:`_carried_geometry` of the view)."""
    c_img, c_obj, w, normals, offsets = silhouette
    if not len(c_img) or not float(w.sum()) > 0:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0)
    if params.silhouette_slide:
        _, valid, f = carried
        c_img = c_img + tangential_motion(f, valid, c_img - offsets[:, None] * normals, normals)
    return c_img, c_obj, w * (len(w) / float(w.sum()))


def _add_trusted_contour(img_pts: np.ndarray, obj_pts: np.ndarray, weight: float, silhouette: tuple) -> tuple:
    """The flow correspondences plus the weighted silhouette ones of :func:`_own_silhouette`, each repeated
    its weight times the copy count of :func:`_add_contour` (rounded; with every weight 1, exactly that)."""
    c_img, c_obj, w = silhouette
    if not len(c_img):
        return img_pts, obj_pts
    reps = np.rint(w * _copies(weight, len(img_pts), len(c_img))).astype(int)
    return np.vstack([img_pts, np.repeat(c_img, reps, axis=0)]), np.vstack([obj_pts, np.repeat(c_obj, reps, axis=0)])


def _contour_weights(view: _View, img_pts: np.ndarray, obj_pts: np.ndarray, weight: float, silhouette: tuple) -> tuple:
    """:func:`_add_contour` without the copies: (image points (n, 2) px, object points (n, 3) mm, weights (n,)
    float64), the flow points of weight 1 and each silhouette point of weight equal to its copy count there
    (times its own weight when ``silhouette`` carries a third array, (m,) float64 in [0, 1]), for
    :func:`~refpose_cv.pnp_weighted.solve_pnp_weighted` (``RefineParams.pnp_weighted``)."""
    c = silhouette
    ones = np.ones(len(img_pts))
    if not len(c[0]):
        return img_pts, obj_pts, ones
    reps = _copies(weight, len(img_pts), len(c[0]))
    c_w = np.full(len(c[0]), float(reps)) * (np.asarray(c[2], dtype=np.float64) if len(c) > 2 else 1.0)
    return np.vstack([img_pts, c[0]]), np.vstack([obj_pts, c[1]]), np.concatenate([ones, c_w])


def _solve(view: _View, pose: np.ndarray, img_pts: np.ndarray, obj_pts: np.ndarray, params: RefineParams, rng,
           silhouette=None):
    """One refinement PnP from ``pose`` on the flow correspondences plus the silhouette ones (when
    ``params.contour_weight`` > 0): repeated (:func:`_add_contour`, :func:`~refpose_cv.pnp.solve_pnp`) or
    weighted (``params.pnp_weighted``: :func:`_contour_weights`,
    :func:`~refpose_cv.pnp_weighted.solve_pnp_weighted`). ``silhouette``: :func:`_silhouette` of the view, or the
    weighted matches of :func:`_own_silhouette` (repeated by :func:`_add_trusted_contour`), or None."""
    ransac = RansacParams(iterations=params.pnp_ransac_iterations, solver=params.pnp_solver,
                          max_points=params.pnp_ransac_points, weighted_kernel=params.pnp_weighted_kernel)
    if params.contour_weight > 0 and silhouette is None:
        silhouette = _silhouette(view, params)
    if params.pnp_weighted:
        w = np.ones(len(img_pts))
        if params.contour_weight > 0:
            img_pts, obj_pts, w = _contour_weights(view, img_pts, obj_pts, params.contour_weight, silhouette)
        return solve_pnp_weighted(img_pts, obj_pts, w, view.crop.K, initial=pose, reproj_px=params.reproj_px,
                                  rng=rng, ransac=ransac)
    if params.contour_weight > 0 and silhouette is not None and len(silhouette) == 3:  # _own_silhouette's
        img_pts, obj_pts = _add_trusted_contour(img_pts, obj_pts, params.contour_weight, silhouette)
    elif params.contour_weight > 0:
        img_pts, obj_pts = _add_contour(view, img_pts, obj_pts, params.contour_weight, silhouette)
    return solve_pnp(img_pts, obj_pts, view.crop.K, reproj_px=params.reproj_px, initial=pose, rng=rng, ransac=ransac)


def _normal_only(view: _View, result: PnPResult, flow_pts: tuple, trusted: tuple, params: RefineParams) -> PnPResult:
    """``result`` (a successful PnP of :func:`_solve`) finished by :func:`~refpose_cv.pnp_weighted.refine_point_line_lm`
    (``silhouette_normal``): the flow correspondences ``flow_pts`` (image (n, 2) px, object (n, 3) mm) as point pairs
    of weight 1, the silhouette matches ``trusted`` (:func:`_trusted_silhouette`) along their normals only, each of
    its weight in :func:`_solve` (its trust, of mean 1, times the copy count); the inliers of each within
    ``reproj_px`` at ``result``'s pose. ``result`` itself where no silhouette match is trusted."""
    c_img, c_obj, w, normals, _ = trusted
    img_pts, obj_pts = flow_pts
    if not len(c_img) or not float(w.sum()) > 0:
        return result
    pose, K = result.cam_from_obj, view.crop.K
    weight = w * (len(w) / float(w.sum())) * _copies(params.contour_weight, len(img_pts), len(c_img))
    flow_in = np.linalg.norm(project_points(obj_pts, pose, K) - img_pts, axis=1) < params.reproj_px
    along = np.sum((project_points(c_obj, pose, K) - c_img) * normals, axis=1)
    line_in = (np.abs(along) < params.reproj_px) & (weight > 0)
    if int(flow_in.sum() + line_in.sum()) < 6:  # fewer constraints than the pose's six degrees of freedom
        return result
    R, t = refine_point_line_lm((obj_pts[flow_in], img_pts[flow_in], np.ones(int(flow_in.sum()))),
                                (c_obj[line_in], c_img[line_in], normals[line_in], weight[line_in]), K,
                                pose[:3, :3], pose[:3, 3])
    new = make_pose(R, t)
    if not np.all(np.isfinite(new)) or new[2, 3] <= 0:
        return result
    return PnPResult(new, result.inlier_ratio, result.n_points)


def _agreement(view: _View) -> float:
    """The render-and-compare score of a view (:func:`~refpose_cv.scoring.render_compare_score`).

    With resolution matching (``view.upsampling`` s > 1) both images are compared at the query's own resolution,
    S / s pixels (area resampling, as a camera sees the render): the score's edges are found with fixed gradient
    thresholds, which the blur of an enlarged crop (and of a render degraded to it) falls below.
    """
    if view.upsampling <= 1.0:
        return render_compare_score(view.norm, local_normalize(to_gray(view.ref.rgb)), view.ref.mask, view.mask)
    n = max(16, round(view.rgb.shape[0] / view.upsampling))

    def small(img, interpolation=cv2.INTER_AREA):
        return cv2.resize(img, (n, n), interpolation=interpolation)

    def small_mask(mask):
        return small(mask.astype(np.float32)) > 0.5

    q_mask = None if view.mask is None else small_mask(view.mask)
    return render_compare_score(local_normalize(to_gray(small(view.rgb))), local_normalize(to_gray(small(view.ref.rgb))),
                                small_mask(view.ref.mask), q_mask)


@dataclass(frozen=True)
class FirstStep:
    """What the first iteration from ``pose`` computes before its first random draw (:func:`first_step`): the
    view there, the flow-carried geometry and the silhouette correspondences. A worker thread can compute it
    ahead of a serial chain of refinements (:meth:`PoseEstimator._first_iterations`); the result is the same."""

    pose: np.ndarray
    view: _View
    carried: tuple
    silhouette: Optional[tuple]


def first_step(query: ImageQuery, pose: np.ndarray, mesh: Mesh, renderer: Renderer, flow: FlowEstimator,
               params: RefineParams) -> FirstStep:
    """The :class:`FirstStep` of :func:`refine_classical` from ``pose`` (4, 4) mm (arguments as there)."""
    view = _view_at(query, pose, mesh, renderer, params)
    if _own_boundary(view, params):
        silhouette = _trusted_silhouette(view, query.image.shape[:2], params)
    else:
        silhouette = _silhouette(view, params) if params.contour_weight > 0 else None
    return FirstStep(pose.copy(), view, _carried_geometry(view, flow, params), silhouette)


def _is_converged(pose: np.ndarray, new: np.ndarray, params: RefineParams) -> bool:
    """Whether the update ``pose -> new`` is below both convergence thresholds."""
    d_rot = rotation_angle_deg(pose[:3, :3], new[:3, :3])
    d_t = np.linalg.norm(new[:3, 3] - pose[:3, 3]) / max(abs(pose[2, 3]), 1.0)
    return bool(d_rot < params.converge_deg and d_t < params.converge_rel)


def refine_classical(
    query: ImageQuery,
    state: RefineState,
    mesh: Mesh,
    renderer: Renderer,
    flow: FlowEstimator,
    params: RefineParams,
    *,
    iterations: int,
    rng,
    first: Optional[FirstStep] = None,
) -> RefineState:
    """Run up to ``iterations`` updates on ``state`` and measure the agreement at the end.

    Parameters
    ----------
    query : the full image (H, W, 3) uint8, its camera K (3, 3) and the object's (H, W) bool mask or None.
    state : the starting point (a new state is returned).
    mesh, renderer : the object (mm) and the renderer of the references.
    flow : DIS flow of the updates.
    params : :class:`~refpose_cv.config.RefineParams` (from :meth:`EstimatorConfig.refine_params`).
    iterations : updates to try (the pass after them only measures).
    rng : numpy Generator of the RANSAC and point sampling.
    first : the :func:`first_step` from ``state``'s pose, computed before (for this query, mesh and params).
    """
    pose = state.cam_from_obj.copy()
    done, converged, stop, agreement = state.iterations, False, False, state.agreement
    # The light of every view: the template's, or the query's fitted at the first view and kept (state.light).
    light = state.light if params.query_light else TEMPLATE_LIGHT
    memo = state.view if state.view is not None and state.view.matches(query, mesh, pose, params, light) else None
    ahead = first if first is not None and memo is None and np.array_equal(first.pose, pose) else None
    for it in range(iterations + 1):
        # The state's own measuring render is the first view when it was made at this pose for this query.
        if it == 0 and (memo is not None or ahead is not None):
            view = memo.view if memo is not None else ahead.view
        else:
            view = _view_at(query, pose, mesh, renderer, params, light)
        light, step = view.light, (ahead if it == 0 else None)
        if it == iterations or converged or stop:
            # The last pass only measures how well the render at the final pose explains the query.
            agreement = _agreement(view)
            memo = _ViewMemo(view, query, mesh, pose.copy(), params.size, params.enlarge, params.match_resolution)
            break
        own = _own_boundary(view, params)
        carried = step.carried if step else (_carried_geometry(view, flow, params) if own else None)
        img_pts, obj_pts = _flow_correspondences(view, flow, params, rng, carried)
        silhouette = trusted = step.silhouette if step else None
        if own:
            trusted = silhouette if silhouette is not None else _trusted_silhouette(view, query.image.shape[:2], params)
            silhouette = _own_silhouette(params, trusted, carried)
        res = _solve(view, pose, img_pts, obj_pts, params, rng, silhouette)
        if res.success and own and params.silhouette_normal and view.mask is not None:
            res = _normal_only(view, res, (img_pts, obj_pts), trusted, params)
        if not res.success:
            stop = True
            continue
        converged = _is_converged(pose, res.cam_from_obj, params)
        pose = res.cam_from_obj
        done += 1
    return RefineState(pose, done, converged, agreement, view=memo, light=light if params.query_light else None)
