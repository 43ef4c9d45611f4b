"""Training data of the learned verifier: rendered queries, hypotheses near and far from the truth, labels.

The verifier (:class:`refpose_cv.verifier.HeadVerifier` with ``models_onnx/verifier.onnx``) scores a refined
hypothesis by its render against the query; it must tell the truth from poses that keep its outline. Queries are
those of the selection head (:func:`refpose_cv.training.head_data._render_query`: a training object over a
photo or procedural background, clutter, half with the visible mask, half box-only with the GrabCut estimate).
Each query gets ``hypotheses`` poses, in random order:

- positives: the truth turned by 0..``positive_max_deg`` about a random axis and shifted by up to
  ``trans_rel`` of the diameter (a hypothesis after its first refinement iterations is near, not at, the truth);
- flips: the truth's silhouette-keeping flips (:func:`refpose_cv.flips.flip_candidates`), perturbed the same way;
- far: the truth turned by ``far_deg`` (uniform) about a random axis.

A pose is positive when its rotation is within ``positive_deg`` of the truth (the hit rule of ``bop diagnose``;
the training objects declare no symmetries). Stored per hypothesis is the head's input
(:func:`refpose_cv.verifier.verifier_inputs`, float16) in the layout of the selection head's data, so
:func:`refpose_cv.training.head_train.train_head` trains the verifier unchanged (its ``prior`` is 0 here).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from ..encoder import AppearanceEncoder
from ..errors import InputError
from ..flips import flip_candidates
from ..render import Renderer
from ..selection.encoder_selector import EncoderSelector
from ..synth import SynthConfig, load_photos, procedural_objects
from ..verifier import verifier_inputs
from .head_data import HeadDataConfig, _render_query

__all__ = ["VerifierDataConfig", "make_verifier_queries", "hypotheses_around", "pipeline_poses", "KIND"]

KIND = {"hypothesis": 0, "flip": 1, "final": 2, "synthetic": 3}
"""``kind`` of a stored hypothesis of the "pipeline" data: a hypothesis after its first iterations, a flip
candidate the pipeline's verifier rated, the final pose, a synthetic fill (:func:`hypotheses_around`)."""


@dataclass(frozen=True)
class VerifierDataConfig(HeadDataConfig):
    """The selection head's query settings plus the hypotheses drawn around each query's truth."""

    positives: int = 3
    """Poses near the truth per query."""
    flips: int = 3
    """Perturbed silhouette-keeping flips of the truth per query."""
    far: int = 2
    """Poses ``far_deg`` off per query."""
    positive_max_deg: float = 12.0
    """Largest rotation of a positive (and of the perturbation of a flip), degrees."""
    trans_rel: float = 0.04
    """Largest translation perturbation, fraction of the object's diameter."""
    far_deg: tuple = (20.0, 90.0)
    """Rotation range of the far poses, degrees."""
    # -- verifier v2 (sixth session, branch verify2): the pipeline's own hypotheses as hard negatives
    hypothesis_source: str = "synthetic"
    """"synthetic": the hypotheses above, drawn around the truth (the first verifier's data). "pipeline": the real
    :class:`~refpose_cv.estimator.PoseEstimator` (default configuration) estimates each query and its own poses
    are kept (:func:`pipeline_poses`): the hypotheses after their first iterations, the flip candidates its
    verifier rated, its final pose; ``positives + flips + far`` per query, filled up with the synthetic ones."""
    hard_fraction: float = 0.5
    """"pipeline": fraction of the queries rendered photo-like (:data:`~refpose_cv.training.head_data.HARD_QUERIES`,
    the second head's data); the others as the first head's."""

    def __post_init__(self):
        super().__post_init__()
        if self.encoder_model != HeadDataConfig.encoder_model:
            raise InputError(f"encoder_model: the verifier's data runs the shipped encoder "
                             f"({HeadDataConfig.encoder_model!r}) only, got {self.encoder_model!r}")


def _turned(cam_from_obj: np.ndarray, diameter: float, rng, lo_deg: float, hi_deg: float, trans_rel: float) -> np.ndarray:
    """(4, 4) the pose turned by a uniform angle in [lo, hi] degrees about a random camera-frame axis through the
    object's origin, and shifted by up to ``trans_rel * diameter`` mm."""
    axis = rng.normal(size=3)
    R_d, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(rng.uniform(lo_deg, hi_deg)))
    d = rng.normal(size=3)
    d *= rng.uniform(0.0, 1.0) * trans_rel * diameter / np.linalg.norm(d)
    out = np.array(cam_from_obj, np.float64)
    out[:3, :3] = R_d @ out[:3, :3]
    out[:3, 3] += d
    return out


def hypotheses_around(cam_from_obj: np.ndarray, mesh, rng, config: VerifierDataConfig) -> np.ndarray:
    """(P + F + N, 4, 4) float64 mm, shuffled: positives, perturbed flips, far poses around the truth."""
    dia = float(mesh.diameter)
    out = [_turned(cam_from_obj, dia, rng, 0.0, config.positive_max_deg, config.trans_rel)
           for _ in range(config.positives)]
    family = flip_candidates(cam_from_obj, mesh)[1:]  # [0] is the truth itself
    for i in rng.choice(len(family), size=config.flips, replace=len(family) < config.flips):
        out.append(_turned(family[i], dia, rng, 0.0, config.positive_max_deg, config.trans_rel))
    out += [_turned(cam_from_obj, dia, rng, *config.far_deg, 0.0) for _ in range(config.far)]
    return np.stack(out)[rng.permutation(len(out))]


def _errors_deg(poses: np.ndarray, cam_from_obj: np.ndarray) -> np.ndarray:
    tr = np.einsum("kij,ij->k", poses[:, :3, :3], np.asarray(cam_from_obj, np.float64)[:3, :3])
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def make_verifier_queries(obj, seed, config: VerifierDataConfig, *, threads: int = 1, others=()) -> dict:
    """All queries of one object, as :func:`refpose_cv.training.head_data.make_object_queries` returns them:
    ``inputs`` (Q, H, 27, h, w) float16, ``err`` (Q, H) float32 degrees, ``base_z`` (Q, H) zeros,
    ``has_mask`` (Q,) bool, ``seconds`` (H = hypotheses per query). ``others`` (the other objects): the pool of
    the photo-like queries' mesh distractors ("pipeline" only; the synthetic data's distractors are procedural).
    With ``hypothesis_source="pipeline"`` also ``kind`` (Q, H) int8 (:data:`KIND`)."""
    if config.hypothesis_source == "pipeline":
        return make_pipeline_queries(obj, seed, config, threads=threads, others=others)
    if config.hypothesis_source != "synthetic":
        raise InputError(f"hypothesis_source: expected 'synthetic' or 'pipeline', got {config.hypothesis_source!r}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    synth = SynthConfig(objects_per_image=1, distractors=int(rng.integers(0, 3)), size_fraction=(0.2, 0.5))
    photos = load_photos()
    distractors = procedural_objects(4, rng, diameter_range=(40.0, 200.0), texture_size=128, photos=photos)
    recs = []
    with EncoderSelector(AppearanceEncoder(intra_op_num_threads=threads)) as encoder, Renderer() as renderer:
        for _ in range(config.queries_per_object):
            for _attempt in range(5):
                q = _render_query(renderer, obj, rng, config, synth, photos, distractors)
                if q is None:
                    continue
                query, K_crop, gt, has_mask = q
                poses = hypotheses_around(gt, obj.mesh, rng, config)
                x = verifier_inputs(encoder, query, K_crop, obj.mesh, renderer, poses)
                recs.append({"inputs": x.astype(np.float16), "err": _errors_deg(poses, gt).astype(np.float32),
                             "base_z": np.zeros(len(poses), np.float32), "has_mask": has_mask})
                break
    out = {k: np.stack([r[k] for r in recs]) for k in ("inputs", "err", "base_z", "has_mask")}
    out["seconds"] = time.perf_counter() - t0
    return out


def pipeline_poses(scored: np.ndarray, n_hypotheses: int, final, gt: np.ndarray, mesh, rng,
                   config: VerifierDataConfig) -> tuple:
    """The ``positives + flips + far`` poses kept of one estimate, shuffled, and their :data:`KIND`.

    Parameters
    ----------
    scored : (n, 4, 4) float64 mm, every pose the pipeline's verifier scored, in order (its ``n_hypotheses``
        hypotheses first, then flip candidates); final : (4, 4) the final pose or None (the estimate failed).
    gt : (4, 4) the truth, mm; rng : numpy Generator.

    Returns
    -------
    ((H, 4, 4) float64 poses, (H,) int8 kinds): the final pose; one right pose of the pipeline's (within
    ``positive_deg``) when it had one and the final is wrong; the others drawn at random from ``scored``;
    synthetic ones (:func:`hypotheses_around`) when there are too few.
    """
    H = config.positives + config.flips + config.far
    kinds = np.where(np.arange(len(scored)) < n_hypotheses, KIND["hypothesis"], KIND["flip"])
    poses, kind = ([final], [KIND["final"]]) if final is not None else ([], [])
    good = np.flatnonzero(_errors_deg(scored, gt) < config.positive_deg) if len(scored) else np.zeros(0, int)
    first = []
    if len(good) and not (final is not None and _errors_deg(final[None], gt)[0] < config.positive_deg):
        first = [int(rng.choice(good))]
    rest = [i for i in rng.permutation(len(scored)) if i not in first]
    for i in (first + rest)[:H - len(poses)]:
        poses.append(scored[i])
        kind.append(kinds[i])
    if len(poses) < H:
        fill = hypotheses_around(gt, mesh, rng, config)[:H - len(poses)]
        poses += list(fill)
        kind += [KIND["synthetic"]] * len(fill)
    order = rng.permutation(H)
    return np.stack(poses)[order], np.asarray(kind, np.int8)[order]


def _pipeline_record(est, scene: tuple, rng, config: VerifierDataConfig, mesh) -> Optional[dict]:
    """One query estimated by the pipeline: its kept poses' verifier inputs and labels, or None when the pipeline
    made a single hypothesis (its verifier did not run)."""
    rgb, K, bbox, inst = scene
    has_mask = bool(rng.random() < config.mask_fraction)
    trace: dict = {}
    res = est.estimate(rgb, K, bbox=bbox, mask=inst.mask_visib if has_mask else None, trace=trace)
    vq = trace.get("verifier_query")
    if vq is None:
        return None
    scored, _ = vq.scored()
    poses, kind = pipeline_poses(scored, len(trace["hypotheses"]), res.cam_from_obj if res.success else None,
                                 inst.cam_from_obj, mesh, rng, config)
    # The verifier's own view: its query crop and mask (box only: the pipeline's estimated mask), as at run time.
    x = verifier_inputs(vq.verifier.encoder, vq.query, vq.crop.K, mesh, vq.renderer, poses)
    return {"inputs": x.astype(np.float16), "err": _errors_deg(poses, inst.cam_from_obj).astype(np.float32),
            "base_z": np.zeros(len(poses), np.float32), "has_mask": has_mask, "kind": kind}


def make_pipeline_queries(obj, seed, config: VerifierDataConfig, *, threads: int = 1, others=()) -> dict:
    """:func:`make_verifier_queries` with ``hypothesis_source="pipeline"``: each query (the first head's recipe,
    or with ``hard_fraction`` the photo-like one) estimated by the real pipeline (default configuration; half
    with the visible mask, half box-only as the runtime runs), its own poses kept (:func:`pipeline_poses`)."""
    import dataclasses

    from ..config import EstimatorConfig
    from ..estimator import PoseEstimator
    from .head_data import HARD_QUERIES, _distractor_pool, query_synth_config, render_scene_query

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    photos = load_photos()
    recipes = (config, dataclasses.replace(config, **HARD_QUERIES))
    pools = [_distractor_pool(obj, others, rng, r, photos) for r in recipes]
    recs = []
    with Renderer() as renderer, PoseEstimator(obj.mesh, config=EstimatorConfig(), use_cache=False,
                                               renderer=renderer) as est:
        for _ in range(config.queries_per_object):
            hard = int(rng.random() < config.hard_fraction)
            lo, hi = (int(v) for v in recipes[hard].distractors)
            synth = query_synth_config(recipes[hard], rng.integers(lo, hi + 1))
            for _attempt in range(5):
                scene = render_scene_query(renderer, obj, rng, recipes[hard], synth, photos, pools[hard])
                rec = None if scene is None else _pipeline_record(est, scene, rng, config, obj.mesh)
                if rec is not None:
                    recs.append(rec)
                    break
    keys = ("inputs", "err", "base_z", "has_mask", "kind")
    out = {k: np.stack([r[k] for r in recs]) for k in keys}
    out["seconds"] = time.perf_counter() - t0
    return out
