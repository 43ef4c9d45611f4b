"""Where is each target lost? A per-target diagnosis of the pipeline's stages on a BOP set.

For every target the estimator runs once with a ``trace`` (see :meth:`PoseEstimator.estimate`), and the
intermediate results are compared with the ground truth, counting the object's declared symmetries
(``models_info.json``, expanded as the BOP toolkit does by :mod:`refpose_cv.bop.symmetry`):

* hit@k: one of the k best ranked template candidates is within ``hit_deg`` of the truth;
* flip: the final rotation is 150-180 degrees off;
* stage: ``ok`` (final within ``hit_deg``), ``no_candidate`` (no hit in the 16 best candidates),
  ``not_chosen`` (a hit among them, but the winning hypothesis' seed is not one), ``warping`` (the
  winning seed is a hit but its P0 is not) or ``refinement`` (P0 is a hit, the refined pose is not);
* the translation error of the winner's P0 and of the final pose, relative to the diameter;
* shape_sym: the object's *shape* (colours ignored, :func:`refpose_cv.mesh_symmetry.detect_symmetries`) has a
  symmetry that its declared ones lack (a textured object with a symmetric shape, issue 9's flip target: a flip
  there is an appearance error), and flip_shape: the final rotation within ``hit_deg`` of such an undeclared
  shape symmetry of the truth (the precise notion of that flip; ``flip`` counts 150-180 degrees off).

A candidate's rotation ``Rz(angle) @ R_template`` is the object as seen along the crop's central ray;
it is compared with the truth after rotating that ray onto the optical axis (an object off the image
centre is seen from a slightly different direction than its camera-frame rotation says).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

from .bop.symmetry import get_symmetry_transformations
from .geometry import ray_rotation

__all__ = ["DiagnoseParams", "TargetDiagnosis", "symmetric_rotation_errors_deg", "ray_rotation",
           "undeclared_shape_rotations", "shape_flip_fields", "diagnose_trace", "diagnose_bop", "summarize",
           "markdown_table", "records_to_dicts", "bop_estimates"]

log = logging.getLogger(__name__)

STAGES = ("ok", "no_candidate", "not_chosen", "warping", "refinement")


@dataclass(frozen=True)
class DiagnoseParams:
    """Thresholds of the diagnosis.

    hit_deg : a rotation within this many degrees of the truth (up to symmetry) is a hit.
    flip_deg : a final rotation error at least this large is a flip (up to 180).
    ks : the k of the hit@k columns (at most 16: the trace keeps the 16 best candidates).
    sym_step : BOP's ``max_sym_disc_step`` for continuous symmetries.
    shape_apart_deg : a shape symmetry at least this far from every declared one is undeclared (twice
        ``hit_deg``: a pose within ``hit_deg`` of it is never within ``hit_deg`` of the truth).
    """

    hit_deg: float = 15.0
    flip_deg: float = 150.0
    ks: tuple = (1, 4, 16)
    sym_step: float = 0.01
    shape_apart_deg: float = 30.0


@dataclass(frozen=True)
class TargetDiagnosis:
    """The diagnosis of one target (one GT instance). Angles in degrees; translation errors / diameter.

    first_hit : rank (0-based) of the first candidate within ``hit_deg`` among the 16 best, -1 if none.
    seed_err : smallest error among the hypotheses' seeds; chosen_seed_err, coarse_err, final_err:
        of the winning hypothesis' seed, its P0 and the final pose. best_hyp_err: smallest error
        among the hypotheses after their first refinement iterations.
    seconds : the estimate's time without first-use template building; score, cam_from_obj: its
        score and (4, 4) mm pose (None when it failed). selection_seconds: the template selection's share.
    from_keypoints : the winning hypothesis came from keypoints (``keypoint_hypotheses``), not from the
        template candidates; its seed is then its P0.
    keypoint_err : smallest error among the keypoint hypotheses' P0 (180 when there was none).
    coarse_cam_from_obj : (4, 4) mm, the winning hypothesis' P0 (also when the final pose failed).
    shape_sym : the object's shape has a symmetry its declared ones lack (:func:`undeclared_shape_rotations`).
    flip_shape : the final rotation is within ``hit_deg`` of the truth turned by such a symmetry.
    """

    scene_id: int
    im_id: int
    obj_id: int
    masked: bool
    success: bool
    first_hit: int
    seed_err: float
    chosen_seed_err: float
    coarse_err: float
    best_hyp_err: float
    final_err: float
    flip: bool
    stage: str
    t_err_coarse: float
    t_err_final: float
    seconds: float
    score: float = 0.0
    cam_from_obj: Optional[np.ndarray] = None
    selection_seconds: float = 0.0
    from_keypoints: bool = False
    keypoint_err: float = 180.0
    coarse_cam_from_obj: Optional[np.ndarray] = None
    shape_sym: bool = False
    flip_shape: bool = False


def symmetric_rotation_errors_deg(R_est: np.ndarray, R_gt: np.ndarray, sym_R: np.ndarray) -> np.ndarray:
    """Rotation errors (n,) float64 degrees of estimates against the truth, up to the object's symmetries.

    Parameters
    ----------
    R_est : (n, 3, 3) or (3, 3) rotations of ``cam_from_obj``.
    R_gt : (3, 3) the true rotation.
    sym_R : (S, 3, 3) rotations of ``obj_from_obj_sym`` (identity included): the truth looks the same at
        ``R_gt @ sym_R[s]``.
    """
    R_est = np.asarray(R_est, dtype=np.float64).reshape(-1, 3, 3)
    truths = np.einsum("ij,sjk->sik", np.asarray(R_gt, dtype=np.float64), np.asarray(sym_R, dtype=np.float64))
    # trace(R_est^T R_true) for every (estimate, symmetric truth) pair.
    tr = np.einsum("nij,sij->ns", R_est, truths)
    cos = np.clip((tr.max(axis=1) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def undeclared_shape_rotations(mesh, declared_R: np.ndarray, params: DiagnoseParams = DiagnoseParams()) -> np.ndarray:
    """The rotations (U, 3, 3) float64 of ``obj_from_obj_sym`` that map ``mesh``'s shape (colours ignored) onto
    itself and are at least ``params.shape_apart_deg`` from every declared one; (0, 3, 3) when there is none.

    mesh : :class:`~refpose_cv.mesh.Mesh`, mm. declared_R : (S, 3, 3) the declared symmetries' rotations (identity
    included), as :func:`~refpose_cv.bop.symmetry.get_symmetry_transformations` expands them. Deterministic (the
    detection's samples are drawn from seed 0); costs about a second per mesh: cache it per object.
    """
    from .mesh_symmetry import SymmetryParams, detect_symmetries

    discrete, continuous = detect_symmetries(mesh, SymmetryParams(shape_only=True), rng=0)
    shape_R = get_symmetry_transformations({"symmetries_discrete": discrete, "symmetries_continuous": continuous},
                                           params.sym_step)[0]
    apart = symmetric_rotation_errors_deg(shape_R, np.eye(3), declared_R) >= params.shape_apart_deg
    return shape_R[apart]


def shape_flip_fields(final_pose: Optional[np.ndarray], gt_pose: np.ndarray, undeclared_R: np.ndarray,
                      params: DiagnoseParams = DiagnoseParams()) -> dict:
    """``shape_sym`` and ``flip_shape`` of :class:`TargetDiagnosis` for one estimate.

    final_pose, gt_pose : (4, 4) ``cam_from_obj`` mm (final_pose None when the estimate failed).
    undeclared_R : (U, 3, 3) the object's undeclared shape symmetries (:func:`undeclared_shape_rotations`).
    """
    if not len(undeclared_R):
        return dict(shape_sym=False, flip_shape=False)
    near = final_pose is not None and float(symmetric_rotation_errors_deg(
        final_pose[:3, :3], gt_pose[:3, :3], undeclared_R)[0]) < params.hit_deg
    return dict(shape_sym=True, flip_shape=bool(near))


def _stage(final_err, first_hit, chosen_seed_err, coarse_err, hit_deg) -> str:
    if final_err < hit_deg:
        return "ok"
    if first_hit < 0:
        return "no_candidate"
    if chosen_seed_err >= hit_deg:
        return "not_chosen"
    return "warping" if coarse_err >= hit_deg else "refinement"


def diagnose_trace(trace: dict, final_pose: Optional[np.ndarray], gt_pose: np.ndarray, sym_R: np.ndarray,
                   diameter: float, *, crop_size: int, params: DiagnoseParams = DiagnoseParams()) -> dict:
    """The diagnosis fields of one estimate from its trace (see :meth:`PoseEstimator.estimate`).

    final_pose, gt_pose : (4, 4) ``cam_from_obj`` mm (final_pose None when the estimate failed).
    Returns a dict with the fields of :class:`TargetDiagnosis` from ``first_hit`` to ``t_err_final``,
    ``from_keypoints`` and ``keypoint_err``.
    """
    R_gt, t_gt = gt_pose[:3, :3], gt_pose[:3, 3]
    ray = ray_rotation(trace["crop_K"], crop_size)
    cand_err = symmetric_rotation_errors_deg(np.einsum("ij,njk->nik", ray, trace["ranked_R"]), R_gt, sym_R)
    hits = np.nonzero(cand_err < params.hit_deg)[0]
    seed_err = symmetric_rotation_errors_deg(np.einsum("ij,njk->nik", ray, trace["seeds_R"]), R_gt, sym_R)
    best = int(trace["best"])
    coarse = trace["coarse"][best]
    hyp_err = symmetric_rotation_errors_deg(np.stack([p[:3, :3] for p, _ in trace["hypotheses"]]), R_gt, sym_R)
    coarse_err = float(symmetric_rotation_errors_deg(coarse[:3, :3], R_gt, sym_R)[0])
    # Hypotheses after the template ones came from keypoints (the estimator's trace "keypoint_from").
    from_kp = best >= int(trace.get("keypoint_from", len(seed_err)))
    chosen_seed_err = coarse_err if from_kp else float(seed_err[best])
    kp_P0 = trace["coarse"][int(trace.get("keypoint_from", len(trace["coarse"]))):]
    kp_err = float(symmetric_rotation_errors_deg(kp_P0[:, :3, :3], R_gt, sym_R).min()) if len(kp_P0) else 180.0
    if final_pose is None:
        final_err, t_final = 180.0, float("inf")
    else:
        final_err = float(symmetric_rotation_errors_deg(final_pose[:3, :3], R_gt, sym_R)[0])
        t_final = float(np.linalg.norm(final_pose[:3, 3] - t_gt) / diameter)
    first_hit = int(hits[0]) if len(hits) else -1
    return dict(first_hit=first_hit, seed_err=float(seed_err.min()), chosen_seed_err=chosen_seed_err,
                coarse_err=coarse_err, best_hyp_err=float(hyp_err.min()), final_err=final_err,
                flip=bool(final_err >= params.flip_deg),
                stage=_stage(final_err, first_hit, chosen_seed_err, coarse_err, params.hit_deg),
                t_err_coarse=float(np.linalg.norm(coarse[:3, 3] - t_gt) / diameter), t_err_final=t_final,
                from_keypoints=bool(from_kp), keypoint_err=kp_err)


def _instances(image, obj_id: int, count: int, use_masks: bool) -> list:
    """(GtInstance, bbox, mask or None) of the ``count`` most visible instances, as ``gt_detections`` picks them."""
    inst = sorted((g for g in image.gt if g.obj_id == obj_id),
                  key=lambda g: -(g.visib_fract if g.visib_fract is not None else 1.0))
    out = []
    for g in inst[:count]:
        mask = None
        if use_masks and image.mask_visib_dir is not None and image.mask_visib_path(g.gt_id).is_file():
            mask = image.load_mask_visib(g.gt_id)
            if not mask.any():
                continue
        bbox = g.bbox_visib if g.bbox_visib is not None and g.bbox_visib[2] > 0 else None
        if bbox is None and mask is None:
            continue
        out.append((g, bbox, mask))
    return out


def _symmetries(ds, obj_id: int, mesh_of, params: DiagnoseParams, sym_cache: dict) -> tuple:
    """(declared (S, 3, 3), undeclared shape symmetries (U, 3, 3)) of ``obj_id``, computed once per object into
    ``sym_cache``; ``mesh_of(obj_id)`` gives its mesh (mm)."""
    if obj_id not in sym_cache:
        declared = get_symmetry_transformations(ds.models_info[obj_id], params.sym_step)[0]
        sym_cache[obj_id] = (declared, undeclared_shape_rotations(mesh_of(obj_id), declared, params))
    return sym_cache[obj_id]


def _diagnose_image(est, ds, image, targets, use_masks, params, sym_cache) -> list:
    rgb = image.load_rgb()
    out = []
    for t in targets:
        info = ds.models_info[t.obj_id]
        declared, undeclared = _symmetries(ds, t.obj_id, est.mesh, params, sym_cache)
        for g, bbox, mask in _instances(image, t.obj_id, t.inst_count, use_masks):
            trace: dict = {}
            res = est.estimate(rgb, image.K, bbox=bbox, mask=mask, obj_id=t.obj_id, trace=trace)
            # Template building happens once per object; it is not part of an estimate's cost.
            seconds = res.timings.get("total", 0.0) - res.timings.get("templates", 0.0)
            if "hypotheses" not in trace:
                log.warning("scene %d image %d obj %d: no trace (%s)", t.scene_id, t.im_id, t.obj_id, res.reason)
                continue
            final = res.cam_from_obj if res.success else None
            fields = diagnose_trace(trace, final, g.cam_from_obj, declared, info.diameter,
                                    crop_size=est.config.crop_size, params=params)
            fields.update(shape_flip_fields(final, g.cam_from_obj, undeclared, params))
            out.append(TargetDiagnosis(t.scene_id, t.im_id, t.obj_id, mask is not None, bool(res.success),
                                       seconds=seconds, score=float(res.score),
                                       cam_from_obj=final,
                                       selection_seconds=res.timings.get("selection", 0.0),
                                       coarse_cam_from_obj=trace["coarse"][int(trace["best"])].copy(), **fields))
    return out


def diagnose_bop(dataset_dir, estimator, *, split: str = "test", use_masks: bool = True,
                 max_images: Optional[int] = None, params: DiagnoseParams = DiagnoseParams(),
                 progress: bool = True) -> list:
    """Run ``estimator`` on every target of a BOP split with GT boxes (and visible masks when
    ``use_masks`` and the dataset has them) and diagnose each; returns a list of :class:`TargetDiagnosis`."""
    from tqdm import tqdm

    from .bop.dataset import read_bop_dataset, targets_from_gt

    ds = read_bop_dataset(dataset_dir, split=split)
    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    keys = sorted(by_image)[:max_images]
    out, scenes, sym_cache = [], {}, {}
    for scene_id, im_id in tqdm(keys, desc="diagnose", unit="img", disable=not progress):
        if scene_id not in scenes:
            scenes.clear()
            scenes[scene_id] = ds.load_scene(scene_id)
        image = scenes[scene_id].images[im_id]
        out.extend(_diagnose_image(estimator, ds, image, by_image[(scene_id, im_id)], use_masks, params, sym_cache))
    return out


def summarize(records: list, params: DiagnoseParams = DiagnoseParams()) -> dict:
    """Rates over ``records`` (TargetDiagnosis): n, hit@k, flip, stage shares, median translation errors,
    share of targets whose translation refinement improved, mean seconds; and over the targets whose shape has an
    undeclared symmetry (``shape_sym``): their count sym_n, flip rate sym_flip and flip_shape rate sym_flip_shape
    (0 when there are none)."""
    if not records:
        return {"n": 0}
    first = np.array([r.first_hit for r in records])
    s = {"n": len(records)}
    for k in params.ks:
        s[f"hit@{k}"] = float(np.mean((first >= 0) & (first < k)))
    s["final<15"] = float(np.mean([r.final_err < params.hit_deg for r in records]))
    s["flip"] = float(np.mean([r.flip for r in records]))
    for st in STAGES[1:]:
        s[st] = float(np.mean([r.stage == st for r in records]))
    tc = np.array([r.t_err_coarse for r in records])
    tf = np.array([r.t_err_final for r in records])
    s["t_coarse_med"] = float(np.median(tc))
    s["t_final_med"] = float(np.median(tf))
    s["t_refine_better"] = float(np.mean(tf < tc))
    s["kp_hit"] = float(np.mean([r.keypoint_err < params.hit_deg for r in records]))
    s["kp_won"] = float(np.mean([r.from_keypoints for r in records]))
    s["s_per_obj"] = float(np.mean([r.seconds for r in records]))
    s["sel_s_per_obj"] = float(np.mean([r.selection_seconds for r in records]))
    sym = [r for r in records if r.shape_sym]
    s["sym_n"] = len(sym)
    s["sym_flip"] = float(np.mean([r.flip for r in sym])) if sym else 0.0
    s["sym_flip_shape"] = float(np.mean([r.flip_shape for r in sym])) if sym else 0.0
    return s


_COLUMNS = ("n", "hit@1", "hit@4", "hit@16", "final<15", "flip", "no_candidate", "not_chosen", "warping",
            "refinement", "t_coarse_med", "t_final_med", "t_refine_better", "kp_hit", "kp_won", "s_per_obj",
            "sel_s_per_obj", "sym_n", "sym_flip", "sym_flip_shape")


def markdown_table(records: list, params: DiagnoseParams = DiagnoseParams()) -> str:
    """A Markdown table: one row per object, then all targets."""
    groups = {}
    for r in records:
        groups.setdefault(r.obj_id, []).append(r)
    rows = [(f"obj {o}", summarize(rs, params)) for o, rs in sorted(groups.items())]
    rows.append(("all", summarize(records, params)))
    cols = [c for c in _COLUMNS if not c.startswith("hit@") or int(c[4:]) in params.ks]
    lines = ["| object | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for name, s in rows:
        cells = [str(s[c]) if c in ("n", "sym_n") else f"{s[c]:.2f}" for c in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def records_to_dicts(records: list) -> list:
    """JSON-ready dicts of TargetDiagnosis records (poses as nested lists)."""
    out = []
    for r in records:
        d = asdict(r)
        d["cam_from_obj"] = None if r.cam_from_obj is None else r.cam_from_obj.tolist()
        d["coarse_cam_from_obj"] = None if r.coarse_cam_from_obj is None else np.asarray(r.coarse_cam_from_obj).tolist()
        out.append(d)
    return out


def bop_estimates(records: list) -> list:
    """The successful estimates of ``records`` as :class:`~refpose_cv.bop.results.PoseEstimate` (BOP19 rows;
    the time of an image is the sum of its targets' seconds)."""
    from .bop.results import PoseEstimate

    per_image: dict = {}
    for r in records:
        per_image[(r.scene_id, r.im_id)] = per_image.get((r.scene_id, r.im_id), 0.0) + r.seconds
    return [PoseEstimate.from_pose(r.scene_id, r.im_id, r.obj_id, r.score, r.cam_from_obj,
                                   per_image[(r.scene_id, r.im_id)]) for r in records if r.cam_from_obj is not None]
