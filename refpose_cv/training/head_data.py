"""Training data of the selection head: rendered queries, the encoder selector's top-K pairs, their labels.

A query is rendered as :func:`refpose_cv.training.data.sample_query` renders them (a training object at a
uniform random rotation over a photo or procedural background, light, occluders, sensor effects, detector
jitter), and cropped as the estimator crops. Half the queries keep their visible mask, half only their box
with the estimate the estimator makes (``box_mask``: "grabcut" by default, as the earlier heads' data, or
"learned_grabcut", the estimator's default since the seventh session). The frozen encoder runs ONCE here:
what is stored per pair is the head's input (:func:`~refpose_cv.selection.encoder_head.pair_inputs`, float16),
so training runs the head only.

Pairs: the training-free encoder selector's top-K of each query (the pairs the head re-ranks at run time:
hard negatives by construction), in the order of ``encoder_output``: the stride-16 similarity (default, the
heads up to v3) or the mean of the stride-8 and stride-16 ones ("both", the estimator's default since the
seventh session; selection head v4). The head's inputs are the stride-16 correlations either way. A pair is
positive when ``Rz(angle) R_template``, turned onto the crop's ray as ``bop diagnose`` does, is within
``positive_deg`` of the truth.

Objects: :func:`refpose_cv.training.data.object_set` ("train": pybullet_data's everyday meshes, random_urdfs
ids < 500 and procedural shapes), never a BOP set's objects; the everyday meshes include the synthetic
bench's bunny and torus (``refpose_cv.training.refine_data.BENCH_EVERYDAY``).

Harder queries, closer to real photographs (:data:`HARD_QUERIES`, the second head's data; all off by default,
which renders the first head's data): objects as small as real detections (rendered small at 640 x 480, so the
crop upsamples a low-resolution object), a per-query number of distractors drawn from procedural shapes and
other training objects' meshes, mostly in front of the object (partial occlusion, with a minimum visible
fraction), stronger specular light and colour cast, a lower effective resolution (area down- and linear
up-sampling of the image), stronger noise and JPEG compression.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..atomic import write_npz_atomic
from ..config import TemplateParams, check_model_file, model_file
from ..crop import bbox_from_mask, crop_image, make_crop
from ..diagnose import ray_rotation
from ..encoder import AppearanceEncoder
from ..errors import InputError
from ..geometry import rotation_about_z
from ..objmask import box_object_mask
from ..render import Renderer
from ..selection.base import QueryCrop, inplane_angles
from ..selection.encoder_head import pair_inputs, top_pairs
from ..selection.encoder_selector import EncoderSelector, standardize
from ..synth import SynthConfig, load_photos, procedural_objects, render_image
from ..templates import build_template_bank
from .data import _jitter_box

__all__ = ["HeadDataConfig", "HARD_QUERIES", "make_object_queries", "kept_pairs", "generate_head_data", "data_selector",
           "candidate_errors_deg", "degrade_image", "query_synth_config", "render_scene_query", "object_parts"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HeadDataConfig:
    """How the selection head's training queries are rendered and which pairs are kept."""

    n_objects_procedural: int = 30
    """Procedural training shapes (with the pybullet everyday meshes and ``n_objects_urdf`` random_urdfs)."""
    n_objects_urdf: int = 30
    """random_urdfs meshes (ids < 500) among the training objects."""
    everyday: bool = True
    """Include pybullet_data's everyday meshes."""
    queries_per_object: int = 40
    """Rendered queries per object."""
    top_k: int = 32
    """Training-free top-K pairs kept per query (the pairs the head re-ranks)."""
    n_templates: int = 128
    """[N] templates per object (as the estimator)."""
    n_inplane: int = 36
    """In-plane angles A (as the estimator)."""
    crop_size: int = 256
    """Crop side S (as the estimator)."""
    crop_enlarge: float = 1.4
    """Crop side / box side (as the estimator)."""
    mask_fraction: float = 0.5
    """Fraction of queries that keep their visible mask; the others get the GrabCut estimate from the box."""
    positive_deg: float = 15.0
    """A pair within this rotation error of the truth is positive (the hit criterion of ``bop diagnose``)."""
    box_jitter: float = 0.08
    """Detector jitter: box centre shift and size change, fraction of the box size (uniform, +-)."""
    min_visible_px: int = 400
    """Queries with fewer visible pixels are redrawn."""
    seed: int = 0
    """Objects and renders."""
    # -- harder queries, closer to real photographs (selection head v2; the defaults render the first head's data)
    size_fraction: tuple = (0.2, 0.5)
    """Projected object diameter / image height (uniform), rendered at 640 x 480: small objects are rendered at
    their low resolution, and the crop upsamples them as it does real detections."""
    distractors: tuple = (0, 2)
    """Range (inclusive) of the number of distractors and occluders."""
    distractors_per_query: bool = False
    """Draw the number of distractors per query (else once per object, as the first head's data)."""
    mesh_distractors: int = 0
    """Other training objects (their textured meshes) added to the 4 procedural shapes of the distractor pool."""
    occluder_prob: float = 0.7
    """Probability that a distractor is placed in front of the object (near its centre)."""
    min_visible_fraction: float = 0.0
    """Queries whose visible mask is a smaller fraction of the whole silhouette are redrawn."""
    specular_range: tuple = (0.0, 0.3)
    """Specular light intensity range."""
    color_jitter: float = 0.06
    """Per-channel gain / offset jitter of the image (relative): white balance and exposure."""
    noise_sigma: tuple = (0.0, 5.0)
    """Gaussian noise standard deviation range, grey levels."""
    degrade_prob: float = 0.0
    """Probability of a lower effective resolution: the image area-downsampled by a factor in
    ``degrade_factor`` and linearly upsampled back (a softer lens and sensor than the renderer's)."""
    degrade_factor: tuple = (1.3, 2.5)
    """Down-sampling factor range of ``degrade_prob``."""
    jpeg_prob: float = 0.0
    """Probability of JPEG compression of the image (after the degradation)."""
    jpeg_quality: tuple = (35, 90)
    """JPEG quality range (inclusive) of ``jpeg_prob``."""
    render_seed: Optional[int] = None
    """Seed of the renders (default ``seed``): another value gives other queries of the same objects."""
    # -- a wider list (sixth session, branch wide: the head re-ranking more than the encoder's top 32)
    far_pairs: int = 0
    """Pairs drawn uniformly (without replacement) from outside the training-free top ``top_k``, appended after
    them: far negatives, so a head re-ranking a long list learns to keep such pairs down. 0 (default) keeps the
    pairs and the random stream of the earlier heads' data."""
    # -- the run-time order and box masks (eighth session, branch head8: selection head v4)
    encoder_output: str = "feat16"
    """The training-free order whose top ``top_k`` pairs are kept (and whose standardised scores are the head's
    prior): "feat16" (default: the earlier heads' data) or "both" (the mean of the stride-8 and stride-16
    similarities, the estimator's ``encoder_output`` since the seventh session). The head's inputs are the
    stride-16 correlations either way, as at run time."""
    box_mask: str = "grabcut"
    """The mask estimate of the queries that keep only their box: "grabcut" (default: the earlier heads' data,
    :func:`~refpose_cv.objmask.box_object_mask`) or "learned_grabcut" (the estimator's ``box_mask`` since the
    seventh session: the box segmenter's probability seeding GrabCut, :func:`~refpose_cv.boxseg.learned_box_mask`)."""
    # -- the encoder (seventeenth session, branch head17: selection head v6 on EfficientNet-Lite0's features)
    encoder_model: str = "appearance_encoder.onnx"
    """The frozen encoder whose features rank the pools and make the head's inputs, as
    ``EstimatorConfig.encoder_model``: a shipped file name of ``models_onnx/`` or a path. The default (MobileNetV2)
    is every earlier head's; "appearance_encoder_lite0.onnx" is EfficientNet-Lite0's (selection head v6). The box
    segmenter of ``box_mask="learned_grabcut"`` keeps its own (MobileNetV2) encoder, as at run time."""

    def __post_init__(self):
        for name, low in (("top_k", 1), ("far_pairs", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise InputError(f"{name}: expected an integer >= {low}, got {value!r}")
        for name, allowed in (("encoder_output", ("feat16", "both")), ("box_mask", ("grabcut", "learned_grabcut"))):
            if getattr(self, name) not in allowed:
                raise InputError(f"{name}: expected one of {allowed}, got {getattr(self, name)!r}")
        check_model_file("encoder_model", self.encoder_model, "appearance_encoder_lite0.onnx")


HARD_QUERIES = dict(size_fraction=(0.08, 0.4), distractors=(1, 5), distractors_per_query=True, mesh_distractors=6,
                    occluder_prob=0.85, min_visible_fraction=0.35, specular_range=(0.0, 0.6), color_jitter=0.15,
                    noise_sigma=(0.0, 8.0), degrade_prob=0.6, degrade_factor=(1.3, 2.5), jpeg_prob=0.7,
                    jpeg_quality=(35, 90), render_seed=1)
"""The :class:`HeadDataConfig` changes of the second head's data (``refpose train head --hard``)."""


def query_synth_config(config: HeadDataConfig, n_distractors: int) -> SynthConfig:
    """The scene settings of one query: one object, ``n_distractors`` distractors, the config's size and light."""
    return SynthConfig(objects_per_image=1, distractors=int(n_distractors), size_fraction=tuple(config.size_fraction),
                       occluder_prob=config.occluder_prob, specular_range=tuple(config.specular_range),
                       color_jitter=config.color_jitter, noise_sigma=tuple(config.noise_sigma))


def degrade_image(rgb: np.ndarray, rng, config: HeadDataConfig) -> np.ndarray:
    """A lower effective resolution (with ``degrade_prob``) and JPEG compression (with ``jpeg_prob``).

    Parameters
    ----------
    rgb : ndarray (H, W, 3) uint8 BGR, the rendered image.
    rng : numpy.random.Generator; not drawn from when both probabilities are 0.
    config : HeadDataConfig

    Returns
    -------
    ndarray (H, W, 3) uint8 BGR.
    """
    H, W = rgb.shape[:2]
    out = rgb
    if config.degrade_prob > 0 and rng.random() < config.degrade_prob:
        f = float(rng.uniform(*config.degrade_factor))
        small = cv2.resize(out, (max(1, round(W / f)), max(1, round(H / f))), interpolation=cv2.INTER_AREA)
        out = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
    if config.jpeg_prob > 0 and rng.random() < config.jpeg_prob:
        q = int(rng.integers(int(config.jpeg_quality[0]), int(config.jpeg_quality[1]) + 1))
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


def candidate_errors_deg(R_gt: np.ndarray, template_R: np.ndarray, angles: np.ndarray, a_idx: np.ndarray,
                         n_idx: np.ndarray, K_crop: np.ndarray, size: int) -> np.ndarray:
    """Rotation errors (K,) degrees of candidates ``ray @ Rz(angle) @ R_n`` against ``R_gt`` (as diagnose counts)."""
    ray = ray_rotation(K_crop, size)
    R = np.stack([ray @ rotation_about_z(angles[a]) @ template_R[n] for a, n in zip(a_idx, n_idx)])
    tr = np.einsum("kij,ij->k", R, np.asarray(R_gt, np.float64))
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def render_scene_query(renderer, obj, rng, config: HeadDataConfig, synth, photos, distractors) -> Optional[tuple]:
    """One rendered query image before cropping: (image (H, W, 3) uint8 BGR after :func:`degrade_image`, its camera
    K (3, 3), the jittered detection box [x, y, w, h] px, the instance (``mask_visib`` (H, W) bool,
    ``cam_from_obj`` (4, 4) mm)), or None when too little is visible."""
    image = render_image(renderer, [obj], synth, rng, distractors=distractors, photos=photos)
    inst = image.instances[0]
    visible = int(inst.mask_visib.sum())
    if visible < config.min_visible_px or visible < config.min_visible_fraction * max(1, int(inst.mask.sum())):
        return None
    rgb = degrade_image(image.rgb, rng, config)
    bbox = _jitter_box(bbox_from_mask(inst.mask_visib), rng, config.box_jitter)
    H, W = image.rgb.shape[:2]
    x0, y0 = max(0.0, bbox[0]), max(0.0, bbox[1])
    bbox = np.array([x0, y0, min(bbox[0] + bbox[2], W - 1) - x0, min(bbox[1] + bbox[3], H - 1) - y0])
    if bbox[2] < 4 or bbox[3] < 4:
        return None
    return rgb, image.K, bbox, inst


def _render_query(renderer, obj, rng, config: HeadDataConfig, synth, photos, distractors,
                  mask_from_box=box_object_mask) -> Optional[tuple]:
    """One query: (QueryCrop, crop K, cam_from_obj (4, 4) of the truth, has_mask), or None when too little is
    visible. ``mask_from_box(image, bbox)``: the (H, W) bool mask estimate (or None) of a box-only query."""
    scene = render_scene_query(renderer, obj, rng, config, synth, photos, distractors)
    if scene is None:
        return None
    rgb, K, bbox, inst = scene
    has_mask = bool(rng.random() < config.mask_fraction)
    mask = inst.mask_visib if has_mask else mask_from_box(rgb, bbox)
    crop = make_crop(bbox, K, size=config.crop_size, enlarge=config.crop_enlarge)
    q_mask = None if mask is None else crop_image(mask, crop, interpolation=cv2.INTER_NEAREST).astype(bool)
    return QueryCrop(crop_image(rgb, crop), q_mask), crop.K, inst.cam_from_obj, has_mask


def kept_pairs(base: np.ndarray, config: HeadDataConfig, rng) -> np.ndarray:
    """Flat indices of the pairs kept of a (A, N) training-free table: its ``top_k`` best, best first, then
    ``far_pairs`` drawn from the others (``rng`` is not used when ``far_pairs`` is 0)."""
    top = top_pairs(base, config.top_k)
    if config.far_pairs <= 0:
        return top
    rest = np.setdiff1d(np.arange(base.size), top)
    far = rng.choice(rest, size=min(int(config.far_pairs), len(rest)), replace=False)
    return np.concatenate([top, far])


def _query_record(selector: EncoderSelector, bank, q: tuple, angles: np.ndarray, config: HeadDataConfig,
                  rng=None) -> dict:
    """The kept pairs of one query (:func:`kept_pairs`): head inputs (K, 27, h, w) float16, labels, errors,
    training-free scores."""
    query, K_crop, gt, has_mask = q
    qf = selector.query_features(query, angles)
    base = selector.score_query_features(qf, bank.features)  # the order of config.encoder_output
    top = kept_pairs(base, config, rng)
    a, n = np.divmod(top, base.shape[1])
    unit, weight = qf["feat16"]
    x = pair_inputs(unit, weight, bank.features["enc_feat_feat16"], bank.features["enc_mask_feat16"], a, n,
                    side=selector.encoder.feature_size)
    err = candidate_errors_deg(gt[:3, :3], bank.cam_from_obj[:, :3, :3], angles, a, n, K_crop, config.crop_size)
    return {"inputs": x.astype(np.float16), "err": err.astype(np.float32),
            "base_z": standardize(base).ravel()[top], "has_mask": has_mask}


def _distractor_pool(obj, others, rng, config: HeadDataConfig, photos) -> list:
    """4 procedural shapes plus ``mesh_distractors`` of the other training objects (never ``obj`` itself)."""
    pool = procedural_objects(4, rng, diameter_range=(40.0, 200.0), texture_size=128, photos=photos)
    others = [o for o in others if o is not obj]
    if config.mesh_distractors and others:
        pick = rng.choice(len(others), size=min(config.mesh_distractors, len(others)), replace=False)
        pool += [others[int(i)] for i in pick]
    return pool


def data_selector(config: HeadDataConfig, threads: int = 1) -> EncoderSelector:
    """The training-free selector whose order gives the kept pairs: ``config.encoder_output``'s maps, the
    estimator's other encoder settings (input size 128, outside weight 0.5, no black background), on
    ``config.encoder_model``'s encoder."""
    return EncoderSelector(AppearanceEncoder(model_file(config.encoder_model), intra_op_num_threads=threads),
                           output=config.encoder_output)


def _box_masker(config: HeadDataConfig, stack: contextlib.ExitStack, threads: int):
    """The ``mask_from_box(image, bbox)`` of ``config.box_mask``; "learned_grabcut" opens the box segmenter in
    ``stack`` (closed with it)."""
    if config.box_mask == "grabcut":
        return box_object_mask
    from ..boxseg import BoxSegmenter, estimate_box_mask

    segmenter = stack.enter_context(BoxSegmenter(threads=threads))
    return lambda image, bbox: estimate_box_mask(config.box_mask, image, bbox, segmenter)


def make_object_queries(obj, seed, config: HeadDataConfig, *, threads: int = 1, others=()) -> dict:
    """All queries of one object (one renderer, one template bank, one encoder session); ``others``: the other
    training objects, the pool of ``config.mesh_distractors``.

    Returns
    -------
    dict: ``inputs`` (Q, K, 27, h, w) float16, ``err`` (Q, K) float32 degrees, ``base_z`` (Q, K) float32,
    ``has_mask`` (Q,) bool, ``seconds``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    lo, hi = (int(v) for v in config.distractors)
    synth = query_synth_config(config, rng.integers(lo, hi + 1))
    photos = load_photos()
    distractors = _distractor_pool(obj, others, rng, config, photos)
    angles = inplane_angles(config.n_inplane)
    recs = []
    with contextlib.ExitStack() as stack:
        selector = stack.enter_context(data_selector(config, threads))
        renderer = stack.enter_context(Renderer())
        mask_from_box = _box_masker(config, stack, threads)
        bank = build_template_bank(obj.mesh, renderer, selector,
                                   TemplateParams(config.n_templates, config.crop_size, config.crop_enlarge),
                                   use_cache=False)
        for _ in range(config.queries_per_object):
            if config.distractors_per_query:
                synth = query_synth_config(config, rng.integers(lo, hi + 1))
            for _attempt in range(5):
                q = _render_query(renderer, obj, rng, config, synth, photos, distractors, mask_from_box)
                if q is not None:
                    recs.append(_query_record(selector, bank, q, angles, config, rng))
                    break
    out = {k: np.stack([r[k] for r in recs]) for k in ("inputs", "err", "base_z", "has_mask")}
    out["seconds"] = time.perf_counter() - t0
    return out


def _stamped(text: str, config) -> str:
    """A parts folder's stored configuration with the fields it predates at their defaults (the behaviour it was
    made with), as sorted JSON."""
    return json.dumps({**asdict(type(config)()), **json.loads(text)}, sort_keys=True)


def object_parts(parts: Path, objects: list, seeds: list, make, *, max_seconds: Optional[float] = None,
                 on_object=None) -> list:
    """Each object's records, made by ``make(obj, seed_sequence)`` (a dict of arrays with ``seconds``) and kept in
    ``parts/obj_XXXX.npz`` as soon as they are done, or read back from there (a run that was stopped goes on).

    With ``max_seconds``, no new object is started after that much wall time (the list then ends early);
    ``on_object(done, total, seconds)`` reports progress. Returns the records of the first objects, in order.
    """
    results, t0 = [], time.perf_counter()
    for i, (obj, sq) in enumerate(zip(objects, seeds)):
        part = parts / f"obj_{i:04d}.npz"
        if not part.is_file():
            if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
                log.info("stopping after %d of %d objects (max_seconds)", i, len(objects))
                break
            write_npz_atomic(part, make(obj, sq))
        with np.load(part) as z:
            results.append({k: z[k] for k in z.files})
        if on_object:
            on_object(i + 1, len(objects), float(results[-1]["seconds"]))
    return results


def generate_head_data(path, config: HeadDataConfig, *, objects=None, on_object=None, threads: int = 1,
                       max_seconds: Optional[float] = None, max_objects: Optional[int] = None,
                       make_queries=make_object_queries) -> Path:
    """Render every training object's queries and write them to ``path`` (.npz), resuming object by object.

    Each object's queries go to ``<path>.parts/obj_XXXX.npz`` as they are done, so an interrupted run
    continues where it stopped; the parts are then concatenated into ``path`` with ``query_object`` (Q,).
    ``objects`` defaults to ``object_set("train", ...)`` with the config's counts; ``on_object(done, total,
    seconds)`` reports progress. With ``max_seconds``, no new object is started after that much wall time
    (the objects done so far are written; a later call goes on). ``max_objects`` keeps the first objects only.
    ``make_queries(obj, seed, config, threads=, others=)``: one object's records (default
    :func:`make_object_queries`; the verifier's data, :mod:`refpose_cv.training.verifier_data`, passes its own);
    ``others`` is the whole object list (the pool of ``mesh_distractors``).
    """
    from .data import object_set

    path = Path(path)
    if objects is None:
        objects = object_set("train", n_procedural=config.n_objects_procedural, n_urdf=config.n_objects_urdf,
                             everyday=config.everyday, seed=config.seed)
    objects = list(objects)[:max_objects]
    parts = path.with_name(path.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    # Parts of another configuration must not be mixed in.
    stamp, cfg_json = parts / "config.json", json.dumps(asdict(config), sort_keys=True)
    if stamp.is_file() and _stamped(stamp.read_text(), config) != cfg_json:
        raise InputError(f"path: {parts} holds queries of another configuration ({stamp.read_text()}); "
                         "use another folder")
    stamp.write_text(cfg_json)
    render_seed = config.seed if config.render_seed is None else config.render_seed
    seeds = np.random.SeedSequence(render_seed).spawn(len(objects))
    results = object_parts(parts, objects, seeds, lambda obj, sq: make_queries(obj, sq, config, threads=threads,
                                                                                others=objects),
                           max_seconds=max_seconds, on_object=on_object)
    # The head's four arrays, + "kind" of the verifier's pipeline data (refpose_cv.training.verifier_data).
    keys = ["inputs", "err", "base_z", "has_mask"] + (["kind"] if "kind" in results[0] else [])
    data = {k: np.concatenate([r[k] for r in results]) for k in keys}
    data["query_object"] = np.concatenate([np.full(len(r["err"]), i, np.int64) for i, r in enumerate(results)])
    data["object_source"] = np.array([o.source for o in objects[:len(results)]])
    data["config"] = np.array(json.dumps(asdict(config)))
    write_npz_atomic(path, data)
    return path
