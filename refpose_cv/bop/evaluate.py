"""BOP19 evaluation of 6D localisation results: AR = mean(AR_VSD, AR_MSSD, AR_MSPD).

What is computed, following the BOP toolkit (``scripts/eval_bop19_pose.py``, ``eval_calc_errors.py``,
``eval_calc_scores.py``, ``bop_toolkit_lib/pose_matching.py``, ``score.py``) with its default settings:

1. Targets (``test_targets_bop19.json``): per (scene, image, object) an ``inst_count``. The valid GT
   instances of an image are, per target object, its ``inst_count`` most visible ones (by ``visib_fract``;
   the toolkit's ``visib_gt_min = -1``; the targets file itself lists only instances at least 10 % visible).
2. Estimates: per target, the ``inst_count`` estimates of that object with the highest score (``n_top = -1``);
   each gets its error w.r.t. every GT instance of the same object in the image.
3. Errors: MSSD / diameter (infinite when the centres are a diameter or more apart), MSPD x 640 / image
   width, VSD per tau (1 when the projected bounding spheres do not overlap), delta = 15 mm (5 mm on ITODD),
   BOP19 visibility, step cost, normalised by the diameter.
4. Matching, separately for every threshold: estimates in decreasing score, each matched to the unmatched
   valid GT with the lowest error below the threshold (strictly). A GT without a matching estimate,
   including a target with no estimate at all, counts as a miss.
5. Recall = matched valid GT / valid GT over the whole dataset; AR_MSSD and AR_MSPD average 10 recalls
   (MSSD thresholds 0.05..0.5 of the diameter, MSPD 5..50 px), AR_VSD 100 (tau and theta in 0.05..0.5).

Without depth images VSD cannot be computed; AR_VSD is then None and AR = mean(AR_MSSD, AR_MSPD), which
is *not* the BOP19 score (the result says so in ``notes``).
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass, field
from typing import Mapping, Optional, Sequence

import numpy as np

from ..errors import DatasetError, InputError
from .dataset import BopDataset, BopImage, BopTarget, GtInstance
from .pose_error import _vsd_from_dist, depth_to_dist, mspd, mssd, sphere_projections_overlap
from .results import PoseEstimate, image_times, mean_time_per_image
from .symmetry import get_symmetry_transformations

__all__ = [
    "Bop19Config",
    "Bop19Scores",
    "evaluate_bop19",
    "valid_gt_mask",
    "match_greedy",
    "most_visible",
    "per_instance_errors",
    "InstanceError",
    "MISSING_VISIB_FRACT",
    "VSD_TAUS",
    "VSD_THETAS",
    "MSSD_THRESHOLDS",
    "MSPD_THRESHOLDS",
]

log = logging.getLogger(__name__)

# The toolkit builds these with np.arange; the same floats are used so that comparisons agree to the bit.
VSD_TAUS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))  # fractions of the diameter
VSD_THETAS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))  # VSD correctness thresholds
MSSD_THRESHOLDS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))  # fractions of the diameter
MSPD_THRESHOLDS = tuple(float(x) for x in np.arange(5, 51, 5))  # px at a 640-px-wide image

_METRICS = ("vsd", "mssd", "mspd")

MISSING_VISIB_FRACT = 1.0
"""``visib_fract`` taken for a GT instance without ``scene_gt_info.json`` when instances are ordered by
visibility outside the BOP19 evaluation (which requires the file): such an instance counts as fully visible."""


@dataclass(frozen=True)
class Bop19Config:
    """Settings of the BOP19 evaluation; the defaults are the BOP Challenge's.

    Attributes
    ----------
    vsd_delta : float or None
        Visibility tolerance delta of VSD in mm; None = BOP's per-dataset value (5 for ``itodd``, else 15).
    vsd_taus : tuple of float
        VSD misalignment tolerances tau, fractions of the diameter (0.05..0.5).
    vsd_thetas : tuple of float
        VSD correctness thresholds theta (0.05..0.5).
    mssd_thresholds : tuple of float
        MSSD thresholds, fractions of the diameter (0.05..0.5).
    mspd_thresholds : tuple of float
        MSPD thresholds in px, for an image ``mspd_reference_width`` wide (5..50).
    mspd_reference_width : float
        MSPD errors are scaled by ``mspd_reference_width / image width`` (640).
    max_sym_disc_step : float
        Discretisation of continuous symmetries (see :func:`get_symmetry_transformations`; 0.01).
    """

    vsd_delta: Optional[float] = None
    vsd_taus: tuple = VSD_TAUS
    vsd_thetas: tuple = VSD_THETAS
    mssd_thresholds: tuple = MSSD_THRESHOLDS
    mspd_thresholds: tuple = MSPD_THRESHOLDS
    mspd_reference_width: float = 640.0
    max_sym_disc_step: float = 0.01

    def delta_for(self, dataset_name: str) -> float:
        """VSD delta (mm) for a dataset folder name."""
        if self.vsd_delta is not None:
            return float(self.vsd_delta)
        return 5.0 if dataset_name.lower() == "itodd" else 15.0


@dataclass(frozen=True, eq=False)
class Bop19Scores:
    """Result of :func:`evaluate_bop19`.

    Attributes
    ----------
    ar : float
        mean(AR_VSD, AR_MSSD, AR_MSPD); mean(AR_MSSD, AR_MSPD) when VSD is unavailable.
    ar_vsd : float or None
        None when the dataset has no depth images (or VSD was switched off).
    ar_mssd, ar_mspd : float.
    recall_vsd : ndarray of shape (n_taus, n_thetas) or None; recall per (tau, theta).
    recall_mssd : ndarray of shape (n_thresholds,); recall per threshold.
    recall_mspd : ndarray of shape (n_thresholds,).
    obj_recalls : mapping obj_id -> {"ar", "vsd", "mssd", "mspd"} -> float or None
        Per object, each metric's recall averaged over its thresholds, and their mean.
    obj_target_counts : mapping obj_id -> int, valid GT instances of each object.
    mean_time_per_image : float or None
        Seconds, over the images of the results; None when any time is unknown (negative).
    n_targets : int, valid GT instances (the denominator of every recall).
    n_images : int, target images.
    n_estimates : int, estimates evaluated (the top ``inst_count`` of each target).
    notes : tuple of str, anything that makes the numbers differ from a full BOP19 evaluation.
    """

    ar: float
    ar_vsd: Optional[float]
    ar_mssd: float
    ar_mspd: float
    recall_vsd: Optional[np.ndarray]
    recall_mssd: np.ndarray
    recall_mspd: np.ndarray
    obj_recalls: Mapping[int, Mapping[str, Optional[float]]]
    obj_target_counts: Mapping[int, int]
    mean_time_per_image: Optional[float]
    n_targets: int
    n_images: int
    n_estimates: int
    notes: tuple = ()

    @property
    def vsd_available(self) -> bool:
        return self.ar_vsd is not None

    def to_dict(self) -> dict:
        """JSON-ready summary: ``AR``, ``AR_VSD`` (null when unavailable), ``AR_MSSD``, ``AR_MSPD`` and details."""
        return {
            "AR": self.ar,
            "AR_VSD": self.ar_vsd,
            "AR_MSSD": self.ar_mssd,
            "AR_MSPD": self.ar_mspd,
            "mean_time_per_image_s": self.mean_time_per_image,
            "recalls": {
                "vsd": None if self.recall_vsd is None else self.recall_vsd.tolist(),
                "mssd": self.recall_mssd.tolist(),
                "mspd": self.recall_mspd.tolist(),
            },
            "per_object": {
                str(o): dict(r, targets=self.obj_target_counts[o]) for o, r in self.obj_recalls.items()
            },
            "n_targets": self.n_targets,
            "n_images": self.n_images,
            "n_estimates": self.n_estimates,
            "notes": list(self.notes),
        }


# -- matching kernels -------------------------------------------------------------------
def valid_gt_mask(gt: Sequence[GtInstance], inst_counts: Mapping[int, int]) -> np.ndarray:
    """Which GT instances of an image are evaluated: per object its ``inst_count`` most visible ones.

    Parameters
    ----------
    gt : sequence of :class:`GtInstance` with ``visib_fract`` set (``scene_gt_info.json``).
    inst_counts : mapping obj_id -> inst_count of the image's targets.

    Returns
    -------
    ndarray of shape (len(gt),), bool.
    """
    for g in gt:
        if g.visib_fract is None:
            raise DatasetError(f"GT instance {g.gt_id} (obj {g.obj_id}) has no visib_fract: scene_gt_info.json needed")
    left = dict(inst_counts)
    valid = np.zeros(len(gt), dtype=bool)
    # Stable sort by decreasing visibility: equal fractions keep the file order, as in the toolkit.
    for i in sorted(range(len(gt)), key=lambda i: gt[i].visib_fract, reverse=True):
        o = gt[i].obj_id
        if left.get(o, 0) > 0:
            valid[i] = True
            left[o] -= 1
    return valid


def match_greedy(errors: np.ndarray, valid: np.ndarray, threshold: float) -> np.ndarray:
    """The toolkit's greedy matching of estimates (rows, in decreasing score) to GT instances (columns).

    Each estimate in turn takes the still unmatched valid GT with the lowest error strictly below
    ``threshold`` (the first such GT on ties); each GT is matched at most once.

    Parameters
    ----------
    errors : ndarray of shape (E, G), estimates sorted by decreasing score.
    valid : ndarray of shape (G,), bool.
    threshold : float.

    Returns
    -------
    ndarray of shape (E,), int: the matched GT column of each estimate, -1 for none.
    """
    errors = np.asarray(errors, dtype=np.float64)
    free = np.asarray(valid, dtype=bool).copy()
    out = np.full(len(errors), -1, dtype=np.int64)
    for e in range(len(errors)):
        ok = free & (errors[e] < threshold)
        if ok.any():
            j = int(np.argmin(np.where(ok, errors[e], np.inf)))
            out[e] = j
            free[j] = False
    return out


def most_visible(gt: Sequence[GtInstance], obj_id, count: Optional[int]) -> list:
    """The ``count`` (all when None) most visible GT instances of ``obj_id``, by decreasing ``visib_fract``
    (:data:`MISSING_VISIB_FRACT` when unknown); equal fractions keep the file order, as in the toolkit."""
    inst = [g for g in gt if g.obj_id == obj_id]
    inst.sort(key=lambda g: -(g.visib_fract if g.visib_fract is not None else MISSING_VISIB_FRACT))
    return inst if count is None else inst[: max(int(count), 0)]


@dataclass(frozen=True, eq=False)
class InstanceError:
    """The errors of the estimate matched to one GT instance (see :func:`per_instance_errors`).

    gt : the GtInstance.
    estimate : index of the matched estimate in the sequence given, -1 when none is left for this instance.
    mssd_rel : MSSD / diameter (inf without an estimate).
    re_deg : rotation error in degrees, to the symmetric GT pose that gives the MSSD (inf without an estimate).
    te_mm : translation error in mm, to that same pose (inf without an estimate).
    """

    gt: GtInstance
    estimate: int
    mssd_rel: float
    re_deg: float
    te_mm: float


def _sym_errors(R_est, t_est, g: GtInstance, pts: np.ndarray, syms) -> tuple:
    """(MSSD, rotation error deg, translation error mm) to the symmetric GT pose with the smallest MSSD."""
    from ..geometry import rotation_angle_deg
    from .pose_error import _gt_sym_poses, _max_sq_dist, _symmetries

    R_est, t_est = np.asarray(R_est, dtype=np.float64), np.asarray(t_est, dtype=np.float64).reshape(3)
    R, t = _gt_sym_poses(g.R, g.t, *_symmetries(syms))
    sq = _max_sq_dist(pts @ R_est.T + t_est, pts, R, t, None)
    s = int(np.argmin(sq))
    return float(np.sqrt(sq[s])), rotation_angle_deg(R[s], R_est), float(np.linalg.norm(t[s] - t_est))


def per_instance_errors(gt: Sequence[GtInstance], estimates: Sequence, *, obj_id, diameter: float,
                        pts: np.ndarray, syms=None, inst_count: Optional[int] = None) -> list:
    """Match the estimates of one object in one image to its GT instances and give each instance's errors.

    The same steps as the BOP toolkit's evaluation (``pose_matching.match_poses``): the ``inst_count`` most
    visible instances of ``obj_id`` are evaluated (:func:`most_visible`); the ``inst_count`` best-scored
    estimates are taken in decreasing score, and each is matched greedily (:func:`match_greedy`) to the still
    unmatched instance with the lowest symmetry-aware MSSD.

    Parameters
    ----------
    gt : the image's GT instances (any objects; only those of ``obj_id`` are used).
    estimates : sequence of objects with ``R`` (3, 3), ``t`` (3,) mm and ``score`` (e.g. PoseEstimate), of ``obj_id``.
    obj_id : the object.
    diameter : float, mm.
    pts : ndarray of shape (N, 3), float64, mm, model points.
    syms : (R (S, 3, 3), t (S, 3)) from :func:`get_symmetry_transformations`; None = no symmetry.
    inst_count : instances to find (BOP's target ``inst_count``); None = every instance.

    Returns
    -------
    list of InstanceError, one per evaluated instance, most visible first.
    """
    gts = most_visible(gt, obj_id, inst_count)
    order = sorted(range(len(estimates)), key=lambda i: -float(estimates[i].score))
    order = order if inst_count is None else order[: max(int(inst_count), 0)]
    errs = np.full((len(order), len(gts), 3), np.inf)
    for a, i in enumerate(order):
        for j, g in enumerate(gts):
            errs[a, j] = _sym_errors(estimates[i].R, estimates[i].t, g, pts, syms)
    errs[..., 0] /= float(diameter)
    match = match_greedy(errs[..., 0], np.ones(len(gts), dtype=bool), np.inf)
    out = [InstanceError(g, -1, np.inf, np.inf, np.inf) for g in gts]
    for a, j in enumerate(match):
        if j >= 0:
            out[j] = InstanceError(gts[j], order[a], *(float(v) for v in errs[a, j]))
    return out


def _match_counts(errors: np.ndarray, valid: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """Number of matched GT per threshold, (n_thresholds,) int."""
    ths = np.asarray(thresholds, dtype=np.float64)
    if errors.shape[0] == 0 or not valid.any():
        return np.zeros(len(ths), dtype=np.int64)
    if errors.shape[1] == 1:
        # One GT: it is matched as soon as any estimate is below the threshold.
        return ((errors[:, 0].min() < ths) & valid[0]).astype(np.int64)
    return np.array([np.count_nonzero(match_greedy(errors, valid, th) >= 0) for th in ths], dtype=np.int64)


# -- per-object data ---------------------------------------------------------------------
@dataclass
class _ObjectModel:
    """What the metrics need of one object; built once per evaluation."""

    diameter: float
    pts: np.ndarray  # (N, 3) float64 mm, vertices of the evaluation model
    syms: tuple  # (R (S, 3, 3), t (S, 3))
    mesh: object = None  # refpose_cv.mesh.Mesh, loaded for VSD only


def _load_points(path) -> np.ndarray:
    import trimesh

    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many kinds of errors on bad files
        raise DatasetError(f"could not read model {path}: {exc}") from exc
    geoms = list(loaded.dump()) if isinstance(loaded, trimesh.Scene) else [loaded]
    pts = [np.asarray(g.vertices, dtype=np.float64) for g in geoms if hasattr(g, "vertices")]
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(pts) == 0:
        raise DatasetError(f"model {path} has no vertices")
    return pts


@dataclass
class _Tally:
    """True positives and target counts, per object."""

    n_vsd: tuple
    n_mssd: int
    n_mspd: int
    tp: dict = field(default_factory=dict)
    targets: dict = field(default_factory=dict)

    def add(self, obj_id: int, n_valid: int, tp_vsd, tp_mssd, tp_mspd):
        if obj_id not in self.tp:
            self.tp[obj_id] = {
                "vsd": np.zeros(self.n_vsd, dtype=np.int64),
                "mssd": np.zeros(self.n_mssd, dtype=np.int64),
                "mspd": np.zeros(self.n_mspd, dtype=np.int64),
            }
            self.targets[obj_id] = 0
        self.targets[obj_id] += n_valid
        t = self.tp[obj_id]
        if tp_vsd is not None:
            t["vsd"] += tp_vsd
        t["mssd"] += tp_mssd
        t["mspd"] += tp_mspd


# -- evaluation --------------------------------------------------------------------------
def _group_targets(targets: Sequence[BopTarget]) -> dict:
    """``{scene_id: {im_id: {obj_id: inst_count}}}``, file order kept."""
    org: dict = {}
    for t in targets:
        if not isinstance(t, BopTarget):
            raise InputError(f"targets: expected BopTarget items, got {type(t).__name__}")
        org.setdefault(t.scene_id, {}).setdefault(t.im_id, {})[t.obj_id] = t.inst_count
    return org


def _group_estimates(estimates: Sequence[PoseEstimate]) -> dict:
    org: dict = {}
    for k, e in enumerate(estimates):
        if not isinstance(e, PoseEstimate):
            raise InputError(f"estimates[{k}]: expected a PoseEstimate, got {type(e).__name__}")
        org.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    return org


class _Evaluator:
    """Holds the per-call caches (models, renderer) of one :func:`evaluate_bop19` run."""

    def __init__(self, dataset: BopDataset, config: Bop19Config, renderer, use_vsd: bool):
        self.ds = dataset
        self.cfg = config
        self.renderer = renderer
        self.use_vsd = use_vsd
        self.delta = config.delta_for(dataset.name)
        self.models: dict = {}

    def model(self, obj_id: int) -> _ObjectModel:
        m = self.models.get(obj_id)
        if m is None:
            info = self.ds.models_info.get(obj_id)
            if info is None:
                raise DatasetError(f"obj_id {obj_id} is not in {self.ds.models_dir / 'models_info.json'}")
            path = self.ds.model_path(obj_id, for_eval=True)
            m = _ObjectModel(
                diameter=info.diameter,
                pts=_load_points(path),
                syms=get_symmetry_transformations(info, self.cfg.max_sym_disc_step),
            )
            if self.use_vsd:
                from ..mesh import load_mesh

                m.mesh = load_mesh(path, argname=f"model of obj {obj_id}")
            self.models[obj_id] = m
        return m

    def render_dist(self, mesh, R, t, K, size) -> np.ndarray:
        from ..geometry import make_pose

        depth = self.renderer.render(mesh, make_pose(R, t), K, size, color=False).depth
        return depth_to_dist(depth, K)

    def image(self, im: BopImage, inst_counts: Mapping[int, int], ests_by: dict, tally: _Tally) -> int:
        """Errors and matches of one target image; returns the number of estimates evaluated."""
        cfg = self.cfg
        valid = valid_gt_mask(im.gt, inst_counts)
        dist_test = depth_to_dist(im.load_depth(), im.K) if self.use_vsd else None
        gt_dist_cache: dict = {}
        n_evaluated = 0
        for obj_id, inst_count in inst_counts.items():
            gts = [g for g in im.gt if g.obj_id == obj_id]
            v = np.array([valid[g.gt_id] for g in gts], dtype=bool)
            # The toolkit keeps the inst_count best-scored estimates per target (n_top = -1); stable sort.
            ests = sorted(ests_by.get((im.scene_id, im.im_id, obj_id), ()), key=lambda e: e.score, reverse=True)
            ests = ests[: max(inst_count, 0)]
            n_evaluated += len(ests)
            if not gts or not ests:
                tally.add(obj_id, int(v.sum()), 0 if self.use_vsd else None, 0, 0)
                continue
            e_mssd, e_mspd, e_vsd = self.errors(im, self.model(obj_id), ests, gts, dist_test, gt_dist_cache)
            tp_vsd = None
            if self.use_vsd:
                tp_vsd = np.stack([_match_counts(e_tau, v, cfg.vsd_thetas) for e_tau in e_vsd])
            tally.add(
                obj_id, int(v.sum()), tp_vsd,
                _match_counts(e_mssd, v, cfg.mssd_thresholds), _match_counts(e_mspd, v, cfg.mspd_thresholds),
            )
        return n_evaluated

    def errors(self, im: BopImage, m: _ObjectModel, ests, gts, dist_test, gt_dist_cache: dict):
        """Errors of each estimate w.r.t. each GT of its object: MSSD / diameter (E, G), scaled MSPD (E, G),
        VSD (n_taus, E, G)."""
        mspd_factor = self.cfg.mspd_reference_width / float(im.width)
        e_mssd = np.empty((len(ests), len(gts)))
        e_mspd = np.empty((len(ests), len(gts)))
        e_vsd = np.ones((len(self.cfg.vsd_taus), len(ests), len(gts)))
        for i, est in enumerate(ests):
            dist_est = None
            for j, g in enumerate(gts):
                # MSSD is only computed when the bounding spheres overlap, else it is infinite (as in BOP).
                if np.linalg.norm(est.t - g.t) < m.diameter:
                    e_mssd[i, j] = mssd(est.R, est.t, g.R, g.t, m.pts, m.syms) / m.diameter
                else:
                    e_mssd[i, j] = np.inf
                e_mspd[i, j] = mspd_factor * mspd(est.R, est.t, g.R, g.t, im.K, m.pts, m.syms)
                # VSD stays 1 when the projected bounding spheres are apart; renders are made only when needed.
                if self.use_vsd and sphere_projections_overlap(0.5 * m.diameter, est.t, g.t):
                    if dist_est is None:
                        dist_est = self.render_dist(m.mesh, est.R, est.t, im.K, dist_test.shape)
                    if g.gt_id not in gt_dist_cache:
                        gt_dist_cache[g.gt_id] = self.render_dist(m.mesh, g.R, g.t, im.K, dist_test.shape)
                    e_vsd[:, i, j] = _vsd_from_dist(
                        dist_est, gt_dist_cache[g.gt_id], dist_test, delta=self.delta,
                        taus=self.cfg.vsd_taus, scale=m.diameter, cost_type="step",
                    )
        return e_mssd, e_mspd, e_vsd


def _depth_coverage(dataset: BopDataset, org: dict) -> tuple:
    """(target images with depth, all target images) and the loaded scenes."""
    scenes, with_depth, total = {}, 0, 0
    for scene_id, ims in org.items():
        if scene_id not in dataset.scene_ids:
            raise DatasetError(f"targets name scene {scene_id}, which is not a folder of {dataset.split_dir}")
        scene = dataset.load_scene(scene_id)
        if not scene.has_gt:
            raise DatasetError(f"missing ground-truth file: {scene.path / 'scene_gt.json'}")
        if not scene.has_gt_info:
            raise DatasetError(f"missing ground-truth info file: {scene.path / 'scene_gt_info.json'}")
        for im_id in ims:
            im = scene.images.get(im_id)
            if im is None:
                why = scene.image_errors.get(im_id)
                raise DatasetError(f"targets name image {im_id} of scene {scene_id}, not in {scene.path}"
                                   + (f" ({why})" if why else ""))
            total += 1
            with_depth += im.has_depth
        scenes[scene_id] = scene
    return with_depth, total, scenes


def _known_scenes_only(dataset: BopDataset, estimates: Sequence[PoseEstimate], notes: list) -> list:
    """The estimates of the dataset's scenes; rows of other scenes are dropped (from the timing too), with a warning."""
    known = set(dataset.scene_ids)
    kept = [e for e in estimates if e.scene_id in known]
    if len(kept) < len(estimates):
        unknown = sorted({e.scene_id for e in estimates} - known)
        note = (f"{len(estimates) - len(kept)} estimates of scenes {unknown[:10]} that are not in "
                f"{dataset.split_dir} were ignored (left out of the mean time too)")
        log.warning("%s", note)
        notes.append(note)
    return kept


def _recall(tp: np.ndarray, n: int) -> np.ndarray:
    return tp / float(n) if n > 0 else np.zeros(tp.shape)


def evaluate_bop19(
    dataset: BopDataset,
    estimates: Sequence[PoseEstimate],
    *,
    targets: Optional[Sequence[BopTarget]] = None,
    config: Bop19Config = Bop19Config(),
    with_vsd: Optional[bool] = None,
    renderer=None,
    progress: bool = True,
) -> Bop19Scores:
    """BOP19 average recall of pose estimates on a dataset split.

    Parameters
    ----------
    dataset : BopDataset
        From :func:`refpose_cv.bop.read_bop_dataset`; its split folders need ``scene_gt.json`` and
        ``scene_gt_info.json``, and ``depth/`` for VSD.
    estimates : sequence of PoseEstimate
        E.g. from :func:`refpose_cv.bop.read_bop_results`; estimates of non-target images are ignored, and
        those of scenes that are not in the split are dropped with a warning (and a note in the scores),
        from the mean time too.
    targets : sequence of BopTarget, optional
        Default: the dataset's ``test_targets_bop19.json``.
    config : Bop19Config
        Thresholds and VSD settings (BOP's by default).
    with_vsd : bool or None
        None: compute VSD when every target image has a depth image, else report it unavailable.
        True: require depth (DatasetError otherwise). False: skip VSD.
    renderer : refpose_cv.render.Renderer, optional
        Used for VSD; one is created (and closed) when not given.
    progress : bool
        Show a tqdm progress bar over the target images (stderr).

    Returns
    -------
    Bop19Scores
    """
    if targets is None:
        targets = dataset.load_targets()
    org = _group_targets(targets)
    notes = []
    estimates = _known_scenes_only(dataset, estimates, notes)
    ests_by = _group_estimates(estimates)
    image_times(estimates)  # rows of one image must agree on the time, as the toolkit demands
    with_depth, n_images, scenes = _depth_coverage(dataset, org)
    use_vsd, vsd_notes = _vsd_choice(with_vsd, with_depth, n_images)
    notes.extend(vsd_notes)
    cfg = config
    tally = _Tally((len(cfg.vsd_taus), len(cfg.vsd_thetas)), len(cfg.mssd_thresholds), len(cfg.mspd_thresholds))
    with _renderer_for(use_vsd, renderer) as r:
        ev = _Evaluator(dataset, cfg, r, use_vsd)
        n_estimates = _evaluate_images(ev, org, scenes, ests_by, tally, n_images=n_images, progress=progress)
    if n_estimates < len(estimates):
        log.info("%d of %d estimates were not evaluated (not a target, or beyond a target's inst_count "
                 "best-scored estimates)", len(estimates) - n_estimates, len(estimates))
    return _scores(tally, use_vsd, estimates, n_images, n_estimates, tuple(notes))


def _renderer_for(use_vsd: bool, renderer):
    """``renderer``, or one made (and closed) here when VSD needs one and none was given."""
    if not use_vsd:
        return contextlib.nullcontext(renderer)
    from ..render import renderer_or_own

    return renderer_or_own(renderer)


def _vsd_choice(with_vsd: Optional[bool], with_depth: int, n_images: int) -> tuple:
    """(whether VSD is computed, notes) for :func:`evaluate_bop19`'s ``with_vsd`` and the depth coverage."""
    use_vsd = with_vsd if with_vsd is not None else (n_images > 0 and with_depth == n_images)
    if with_vsd and with_depth < n_images:
        raise DatasetError(
            f"VSD needs depth images: {n_images - with_depth} of {n_images} target images have no depth/ file"
        )
    if use_vsd:
        return True, ()
    reason = ("switched off" if with_vsd is False else
              f"the dataset has no depth images for {n_images - with_depth} of {n_images} target images")
    return False, (f"AR_VSD unavailable ({reason}); AR = mean(AR_MSSD, AR_MSPD), not the BOP19 AR",)


def _evaluate_images(ev: _Evaluator, org: dict, scenes: dict, ests_by: dict, tally: _Tally, *, n_images: int,
                     progress: bool) -> int:
    """Tally every target image; returns the number of estimates evaluated."""
    from tqdm import tqdm

    n_estimates = 0
    with tqdm(total=n_images, desc="bop eval", unit="image", disable=not progress, leave=False) as bar:
        for scene_id, ims in org.items():
            scene = scenes[scene_id]
            for im_id, inst_counts in ims.items():
                n_estimates += ev.image(scene.images[im_id], inst_counts, ests_by, tally)
                bar.update(1)
    return n_estimates


def _scores(tally: _Tally, use_vsd: bool, estimates, n_images: int, n_estimates: int, notes: tuple) -> Bop19Scores:
    n_targets = int(sum(tally.targets.values()))
    total = {k: sum((t[k] for t in tally.tp.values()), np.zeros(s, dtype=np.int64))
             for k, s in (("vsd", tally.n_vsd), ("mssd", tally.n_mssd), ("mspd", tally.n_mspd))}
    rec = {k: _recall(v, n_targets) for k, v in total.items()}
    ar_vsd = float(rec["vsd"].mean()) if use_vsd else None
    ar_mssd, ar_mspd = float(rec["mssd"].mean()), float(rec["mspd"].mean())
    parts = [a for a in (ar_vsd, ar_mssd, ar_mspd) if a is not None]
    obj_recalls = {}
    for o in sorted(tally.tp):
        r = {k: float(_recall(tally.tp[o][k], tally.targets[o]).mean()) for k in _METRICS}
        if not use_vsd:
            r["vsd"] = None
        r["ar"] = float(np.mean([r[k] for k in _METRICS if r[k] is not None]))
        obj_recalls[o] = {"ar": r["ar"], "vsd": r["vsd"], "mssd": r["mssd"], "mspd": r["mspd"]}
    return Bop19Scores(
        ar=float(np.mean(parts)),
        ar_vsd=ar_vsd,
        ar_mssd=ar_mssd,
        ar_mspd=ar_mspd,
        recall_vsd=rec["vsd"] if use_vsd else None,
        recall_mssd=rec["mssd"],
        recall_mspd=rec["mspd"],
        obj_recalls=obj_recalls,
        obj_target_counts=dict(tally.targets),
        mean_time_per_image=mean_time_per_image(estimates),
        n_targets=n_targets,
        n_images=n_images,
        n_estimates=n_estimates,
        notes=notes,
    )
