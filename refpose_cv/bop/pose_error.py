"""Pose error functions of the BOP benchmark, vectorised with numpy.

Each function reproduces the BOP toolkit's ``bop_toolkit_lib.pose_error`` (Hodan et al.):

* :func:`mssd` - Maximum Symmetry-aware Surface Distance (BOP Challenge 2019), mm;
* :func:`mspd` - Maximum Symmetry-aware Projection Distance (BOP Challenge 2019), px;
* :func:`vsd` - Visible Surface Discrepancy (Hodan, Michel et al., ECCV 2018), per tau, no unit;
* :func:`add`, :func:`adi` - average distance of model points, without / with indistinguishable views
  (Hinterstoisser et al., ACCV 2012), mm;
* :func:`re` - rotation error, degrees; :func:`te` - translation error, mm.

Poses are ``cam_from_obj`` (``x_cam = R @ x_obj + t``), t in mm; ``t`` may be given as (3,) or (3, 1).
Symmetries are the ``(R_sym, t_sym)`` pair returned by
:func:`refpose_cv.bop.symmetry.get_symmetry_transformations`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np

from ..errors import InputError, InputTypeError

__all__ = [
    "mssd",
    "mspd",
    "add",
    "adi",
    "re",
    "te",
    "vsd",
    "vsd_render",
    "VsdParams",
    "depth_to_dist",
    "sphere_projections_overlap",
]

# Upper bound of float64 elements in one temporary (S, N, 3) block of the symmetric metrics.
_BLOCK_ELEMS = 3_000_000


# -- input checks ----------------------------------------------------------------------
def _rotation(R, name: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.size != 9:
        raise InputError(f"{name}: expected a 3x3 rotation, got shape {R.shape}")
    return R.reshape(3, 3)


def _translation(t, name: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.size != 3:
        raise InputError(f"{name}: expected 3 translation values (mm), got shape {t.shape}")
    return t.reshape(3)


def _points(pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"pts: expected model points of shape (N, 3) with N > 0, got {pts.shape}")
    return pts


def _symmetries(syms) -> tuple[np.ndarray, np.ndarray]:
    if syms is None:
        return np.eye(3)[None], np.zeros((1, 3))
    try:
        R_s, t_s = syms
        R_s = np.asarray(R_s, dtype=np.float64).reshape(-1, 3, 3)
        t_s = np.asarray(t_s, dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError) as exc:
        raise InputError("syms: expected (R (S, 3, 3), t (S, 3)) from get_symmetry_transformations") from exc
    if len(R_s) != len(t_s) or len(R_s) == 0:
        raise InputError(f"syms: R and t must hold the same S > 0 transformations, got {len(R_s)} and {len(t_s)}")
    return R_s, t_s


def _K(K) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.size != 9:
        raise InputError(f"K: expected a 3x3 camera matrix, got shape {K.shape}")
    return K.reshape(3, 3)


# -- kernels -----------------------------------------------------------------------------
def _gt_sym_poses(R_gt, t_gt, R_s, t_s):
    """``cam_from_obj_gt @ obj_from_obj_sym`` for every symmetry: R (S, 3, 3), t (S, 3)."""
    return R_gt @ R_s, t_s @ R_gt.T + t_gt


def _max_sq_dist(x_est: np.ndarray, pts: np.ndarray, R, t, project_K) -> np.ndarray:
    """max over points of ||x_est - f_s(pts)||^2 for each symmetric pose s: (S,) float64."""
    out = np.empty(len(R))
    step = max(1, _BLOCK_ELEMS // (3 * len(pts)))
    for i in range(0, len(R), step):
        # (S_block, N, 3) model points in the camera frame under each symmetric ground-truth pose.
        x = np.matmul(pts[None], np.swapaxes(R[i : i + step], 1, 2)) + t[i : i + step, None, :]
        if project_K is not None:
            x = _project_cam(x, project_K)
        diff = x - x_est[None]
        out[i : i + step] = np.einsum("snk,snk->sn", diff, diff).max(axis=1)
    return out


def _min_over_syms_of_max_dist(x_est: np.ndarray, pts: np.ndarray, R, t, project_K=None) -> float:
    """min over symmetries s of max over points of ||x_est - f_s(pts)||, f_s = (project o) pose s.

    Exact, but fast for many symmetries: the max over a subset of the points bounds each symmetry's
    max from below, so symmetries are tried by increasing bound and the search stops once the bound
    reaches the best full value. sqrt is monotonic, so squares are compared and one root is taken.
    """
    n_sub = 256
    if len(R) <= 4 or len(pts) <= 2 * n_sub:
        return float(np.sqrt(_max_sq_dist(x_est, pts, R, t, project_K).min()))
    stride = int(np.ceil(len(pts) / n_sub))
    lower = _max_sq_dist(x_est[::stride], pts[::stride], R, t, project_K)
    best = np.inf
    order = np.argsort(lower, kind="stable")
    for i in range(0, len(order), 8):
        idx = order[i : i + 8]
        if lower[idx[0]] >= best:
            break
        best = min(best, float(_max_sq_dist(x_est, pts, R[idx], t[idx], project_K).min()))
    return float(np.sqrt(best))


def _project_cam(x_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) of camera-frame points (..., 3); no guard against z <= 0, as in the toolkit."""
    uvw = x_cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return uvw[..., :2] / uvw[..., 2:3]


# -- symmetric metrics ---------------------------------------------------------------
def mssd(R_est, t_est, R_gt, t_gt, pts, syms=None) -> float:
    """Maximum Symmetry-aware Surface Distance.

    ``min_s max_i || (R_e p_i + t_e) - (R_g (R_s p_i + t_s) + t_g) ||``.

    Parameters
    ----------
    R_est, R_gt : ndarray of shape (3, 3), float64.
    t_est, t_gt : ndarray of shape (3,) or (3, 1), float64, mm.
    pts : ndarray of shape (N, 3), mm, model points (the vertices of the evaluation model).
    syms : tuple (R (S, 3, 3), t (S, 3) mm), optional
        Symmetry transformations; None means the identity only.

    Returns
    -------
    float, mm.
    """
    R_e, t_e = _rotation(R_est, "R_est"), _translation(t_est, "t_est")
    R_g, t_g = _rotation(R_gt, "R_gt"), _translation(t_gt, "t_gt")
    pts = _points(pts)
    R, t = _gt_sym_poses(R_g, t_g, *_symmetries(syms))
    return _min_over_syms_of_max_dist(pts @ R_e.T + t_e, pts, R, t)


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms=None) -> float:
    """Maximum Symmetry-aware Projection Distance.

    ``min_s max_i || proj(R_e p_i + t_e) - proj(R_g (R_s p_i + t_s) + t_g) ||``, pixels
    (BOP then scales it by 640 / image width before thresholding; that is the caller's job).

    Parameters
    ----------
    R_est, R_gt : ndarray of shape (3, 3), float64.
    t_est, t_gt : ndarray of shape (3,) or (3, 1), float64, mm.
    K : ndarray of shape (3, 3), camera matrix.
    pts : ndarray of shape (N, 3), mm.
    syms : tuple (R (S, 3, 3), t (S, 3) mm), optional.

    Returns
    -------
    float, px.
    """
    R_e, t_e = _rotation(R_est, "R_est"), _translation(t_est, "t_est")
    R_g, t_g = _rotation(R_gt, "R_gt"), _translation(t_gt, "t_gt")
    K, pts = _K(K), _points(pts)
    R, t = _gt_sym_poses(R_g, t_g, *_symmetries(syms))
    uv_est = _project_cam(pts @ R_e.T + t_e, K)
    return _min_over_syms_of_max_dist(uv_est, pts, R, t, project_K=K)


# -- classic metrics -----------------------------------------------------------------
def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """Average distance of corresponding model points (ADD), mm.

    Parameters as :func:`mssd` (no symmetries).
    """
    R_e, t_e = _rotation(R_est, "R_est"), _translation(t_est, "t_est")
    R_g, t_g = _rotation(R_gt, "R_gt"), _translation(t_gt, "t_gt")
    pts = _points(pts)
    diff = pts @ (R_e - R_g).T + (t_e - t_g)
    return float(np.linalg.norm(diff, axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts) -> float:
    """Average distance to the closest model point (ADI / ADD-S), mm.

    For each model point in the ground-truth pose, the distance to the nearest model point in the
    estimated pose, averaged. Exact brute-force nearest neighbours in blocks (no KD-tree needed).
    """
    R_e, t_e = _rotation(R_est, "R_est"), _translation(t_est, "t_est")
    R_g, t_g = _rotation(R_gt, "R_gt"), _translation(t_gt, "t_gt")
    pts = _points(pts)
    x_est = pts @ R_e.T + t_e
    x_gt = pts @ R_g.T + t_g
    step = max(1, _BLOCK_ELEMS // (3 * len(pts)))
    nn = np.empty(len(pts))
    for i in range(0, len(pts), step):
        d2 = np.sum((x_gt[i : i + step, None, :] - x_est[None]) ** 2, axis=-1)
        nn[i : i + step] = np.sqrt(d2.min(axis=1))
    return float(nn.mean())


def re(R_est, R_gt) -> float:
    """Rotation error: angle of ``R_est @ R_gt^-1``, degrees in [0, 180]."""
    R_e, R_g = _rotation(R_est, "R_est"), _rotation(R_gt, "R_gt")
    c = 0.5 * (np.trace(R_e @ np.linalg.inv(R_g)) - 1.0)
    return float(np.degrees(np.arccos(min(1.0, max(-1.0, float(c))))))


def te(t_est, t_gt) -> float:
    """Translation error ``||t_gt - t_est||``, mm."""
    return float(np.linalg.norm(_translation(t_gt, "t_gt") - _translation(t_est, "t_est")))


# -- VSD -----------------------------------------------------------------------------
def depth_to_dist(depth: np.ndarray, K) -> np.ndarray:
    """Distance from the camera centre of each pixel's 3D point.

    Parameters
    ----------
    depth : ndarray of shape (H, W), mm, 0 = no data.
    K : ndarray of shape (3, 3).

    Returns
    -------
    ndarray of shape (H, W), float64, mm (0 where ``depth`` is 0).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise InputError(f"depth: expected an (H, W) depth image, got shape {depth.shape}")
    K = _K(K)
    h, w = depth.shape
    # Same arithmetic as the toolkit's depth_im_to_dist_im_fast, so that results agree to the last bits.
    x = ((np.arange(w) - K[0, 2]) / np.float64(K[0, 0]))[None, :]
    y = ((np.arange(h) - K[1, 2]) / np.float64(K[1, 1]))[:, None]
    return np.sqrt((x * depth) ** 2 + (y * depth) ** 2 + depth.astype(np.float64) ** 2)


def _visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """BOP19 visibility: model surface in front of (or within delta of) the scene, or no scene depth."""
    diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return ((diff <= delta) | (dist_test == 0)) & (dist_model > 0)


def _vsd_from_dist(dist_est, dist_gt, dist_test, *, delta, taus, scale, cost_type) -> np.ndarray:
    """VSD per tau from distance images; ``scale`` divides the pixel distances (diameter or 1)."""
    visib_gt = _visible(dist_test, dist_gt, delta)
    # The estimate is also visible where the GT is, so that self-occlusion is not penalised (ECCVW'16, eq. 14).
    visib_est = _visible(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    union_count = int(np.count_nonzero(visib_gt | visib_est))
    taus = np.asarray(taus, dtype=np.float64).reshape(-1)
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(np.count_nonzero(inter))
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if scale != 1.0:
        dists = dists / scale
    if cost_type == "step":
        costs = np.count_nonzero(dists[None, :] >= taus[:, None], axis=1).astype(np.float64)
    else:  # "tlinear": truncated linear cost of the original VSD (ECCVW'16)
        costs = np.minimum(dists[None, :] / taus[:, None], 1.0).sum(axis=1)
    return (costs + comp_count) / float(union_count)


@dataclass(frozen=True)
class VsdParams:
    """The arguments of the Visible Surface Discrepancy that travel together (BOP toolkit's ``vsd`` keywords).

    Checked on construction (:class:`~refpose_cv.errors.InputError` naming the field).
    """

    delta: float
    """Tolerance of the visibility test, mm (BOP: 15 mm; 5 mm for ITODD)."""
    taus: tuple
    """Misalignment tolerances; fractions of the diameter if ``normalized_by_diameter``, else mm."""
    normalized_by_diameter: bool = True
    """Divide the pixel-wise distance differences by the object's diameter."""
    cost_type: Literal["step", "tlinear"] = "step"
    """Pixel matching cost: ``step`` (BOP since SIXD 2017) or truncated linear (ECCVW'16)."""

    def __post_init__(self):
        if self.cost_type not in ("step", "tlinear"):
            raise InputError(f"cost_type: expected 'step' or 'tlinear', got {self.cost_type!r}")
        taus = np.asarray(self.taus, dtype=np.float64).reshape(-1)
        if len(taus) == 0 or not np.all(taus > 0):
            raise InputError(f"taus: expected positive misalignment tolerances, got {taus.tolist()}")
        if not (np.isfinite(self.delta) and self.delta >= 0):
            raise InputError(f"delta: expected a non-negative tolerance in mm, got {self.delta!r}")
        object.__setattr__(self, "taus", tuple(float(x) for x in taus))
        object.__setattr__(self, "delta", float(self.delta))

    def scale(self, diameter: Optional[float]) -> float:
        """What the pixel distances are divided by: ``diameter`` (checked) or 1."""
        if not self.normalized_by_diameter:
            return 1.0
        if diameter is None or not (np.isfinite(diameter) and diameter > 0):
            raise InputError(
                f"diameter: a positive diameter (mm) is needed with normalized_by_diameter, got {diameter!r}"
            )
        return float(diameter)


def vsd(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K,
    params: VsdParams,
    *,
    diameter: Optional[float] = None,
) -> np.ndarray:
    """Visible Surface Discrepancy from depth images, BOP19 visibility (missing test depth = visible).

    Parameters
    ----------
    depth_est, depth_gt : ndarray of shape (H, W), mm, 0 = background
        The model rendered at the estimated and the ground-truth pose.
    depth_test : ndarray of shape (H, W), mm, 0 = no data
        The depth image of the test scene.
    K : ndarray of shape (3, 3).
    params : VsdParams
        delta (mm), taus, normalized_by_diameter, cost_type.
    diameter : float, mm, optional
        Object diameter; needed with ``params.normalized_by_diameter``.

    Returns
    -------
    ndarray of shape (len(taus),), float64 in [0, 1]: the error for each tau (1 when both masks are empty).
    """
    if not isinstance(params, VsdParams):
        raise InputTypeError(f"params: expected VsdParams, got {type(params).__name__}")
    K, scale = _K(K), params.scale(diameter)
    shapes = {np.shape(depth_est), np.shape(depth_gt), np.shape(depth_test)}
    if len(shapes) != 1:
        raise InputError(f"depth_est, depth_gt, depth_test: expected one (H, W) shape, got {sorted(shapes)}")
    return _vsd_from_dist(
        depth_to_dist(depth_est, K), depth_to_dist(depth_gt, K), depth_to_dist(depth_test, K),
        delta=params.delta, taus=np.asarray(params.taus), scale=scale, cost_type=params.cost_type,
    )


def vsd_render(
    cam_from_obj_est,
    cam_from_obj_gt,
    depth_test: np.ndarray,
    K,
    mesh,
    renderer,
    params: VsdParams,
    *,
    diameter: Optional[float] = None,
) -> np.ndarray:
    """VSD of two poses: renders the model's depth at both with a :class:`refpose_cv.render.Renderer`.

    Parameters
    ----------
    cam_from_obj_est, cam_from_obj_gt : ndarray of shape (4, 4), or a pair (R (3, 3), t (3,) mm).
    depth_test : ndarray of shape (H, W), mm, 0 = no data; the renders are made at this size.
    K : ndarray of shape (3, 3).
    mesh : :class:`refpose_cv.mesh.Mesh` (mm).
    renderer : :class:`refpose_cv.render.Renderer`.
    params : VsdParams, see :func:`vsd`.
    diameter : float, mm, optional
        Defaults to ``mesh.diameter`` (BOP uses ``models_info.json``; pass that for agreement).

    Returns
    -------
    ndarray of shape (len(taus),), float64.
    """
    depth_test = np.asarray(depth_test)
    if depth_test.ndim != 2:
        raise InputError(f"depth_test: expected an (H, W) depth image, got shape {depth_test.shape}")
    if diameter is None:
        diameter = mesh.diameter
    size = depth_test.shape
    K = _K(K)
    depth_est = renderer.render(mesh, _pose(cam_from_obj_est, "cam_from_obj_est"), K, size, color=False).depth
    depth_gt = renderer.render(mesh, _pose(cam_from_obj_gt, "cam_from_obj_gt"), K, size, color=False).depth
    return vsd(depth_est, depth_gt, depth_test, K, params, diameter=diameter)


def _pose(pose, name: str) -> np.ndarray:
    """(4, 4) float64 from a (4, 4) / (3, 4) matrix or an (R, t) pair."""
    from ..geometry import make_pose

    if isinstance(pose, (tuple, list)) and len(pose) == 2:
        return make_pose(_rotation(pose[0], f"{name} R"), _translation(pose[1], f"{name} t"))
    T = np.asarray(pose, dtype=np.float64)
    if T.shape not in ((4, 4), (3, 4)):
        raise InputError(f"{name}: expected a (4, 4) pose or an (R, t) pair, got shape {T.shape}")
    return make_pose(_rotation(T[:3, :3], name), _translation(T[:3, 3], name))


def sphere_projections_overlap(radius: float, t_a, t_b) -> bool:
    """Whether the image projections of two spheres of ``radius`` (mm) centred at ``t_a``, ``t_b`` overlap.

    The toolkit's approximation, used to skip VSD of poses far apart (their VSD is then 1).
    """
    a, b = _translation(t_a, "t_a"), _translation(t_b, "t_b")
    if a[2] == 0 or b[2] == 0:
        return False
    dist = np.linalg.norm(a[:2] / a[2] - b[:2] / b[2])
    return bool(dist < radius * (1.0 / a[2] + 1.0 / b[2]))
