"""The benchmark behind ``refpose bench``: RefPose variants against the LINE-2D peer on one synthetic BOP set.

A script of the source checkout, not part of the installed package: ``refpose bench`` loads it from the
``benchmarks/`` folder beside ``cli/`` (:func:`cli.bench.load_bench_module`), and each variant runs it as
``python benchmarks/bench.py --worker SPEC.json``.

What it does, in order:

1. Makes (or reuses) a synthetic BOP dataset with :mod:`refpose_cv.synth` from meshes the pipeline was not
   tuned on: pybullet_data's everyday objects and its ``random_urdfs`` shapes numbered 500 and above (only
   when pybullet is installed), plus procedural shapes; one fixed seed.
2. Runs :func:`~refpose_cv.bop.run.run_bop_estimation` once per variant, each in a fresh Python process so
   that its peak resident memory (``ru_maxrss``) is the variant's own, all on the same targets with
   ground-truth detections (``bbox_visib`` and ``mask_visib``). Each variant gets an empty template cache,
   so template building is paid, and timed, by every variant alike.
3. Scores each results CSV with :func:`~refpose_cv.bop.evaluate.evaluate_bop19` (AR, AR_VSD, AR_MSSD,
   AR_MSPD) and draws a montage of its best and worst cases (estimate and ground-truth contours).
4. Writes one table, ``bench.md`` and ``bench.json``, beside the variants' folders.

Seconds per object are means over the successful estimates of each stage reported in
:attr:`~refpose_cv.estimator.PoseResult.timings` (``templates`` includes the first-use build, amortised).
"""

from __future__ import annotations

import datetime
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Literal, Optional, Sequence

import numpy as np

from refpose_cv.constants import SYNTH_DIAMETER_RANGE_MM
from refpose_cv.errors import DatasetError, InputError, RefPoseError

__all__ = [
    "BenchError",
    "BenchVariant",
    "BenchDatasetSpec",
    "VariantResult",
    "BenchReport",
    "available_variants",
    "make_bench_dataset",
    "run_benchmark",
    "BenchOptions",
    "TABLE_COLUMNS",
    "STAGES",
    "DEFAULT_VARIANTS",
    "QUICK_VARIANTS",
]

log = logging.getLogger(__name__)

STAGES = ("templates", "selection", "warping_pnp", "refinement", "total")
TABLE_COLUMNS = ("variant", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", *(f"{s} s/obj" for s in STAGES), "peak RSS MiB")
DEFAULT_VARIANTS = (
    "default-h4-m5", "classical-h4-m5", "classical-h1-m5", "classical-h4-m0", "classical-h1-m0", "onnx-h4-m5", "line2d",
)
QUICK_VARIANTS = ("classical-h1-m0", "line2d")
_DATASET_INFO = "bench_dataset.json"


class BenchError(RefPoseError, RuntimeError):
    """A benchmark variant's worker process failed (the message holds the end of its log)."""


@dataclass(frozen=True)
class BenchVariant:
    """One estimator configuration of the benchmark."""

    name: str
    """Short name, the table's first column."""
    kind: Literal["refpose", "line2d"]
    """``refpose``: :class:`~refpose_cv.PoseEstimator`; ``line2d``: :class:`~refpose_cv.peers.Line2DEstimator`."""
    params: tuple = ()
    """(field, value) pairs of the configuration (EstimatorConfig or Line2DConfig) that differ from the defaults."""
    description: str = ""
    env: tuple = ()
    """(name, value) string pairs set in the environment of the variant's worker process before it starts: for
    settings a library reads once per process (``LP_NUM_THREADS``, Mesa's llvmpipe rasteriser threads, read at the
    first GL context), which no configuration field reaches."""

    def config(self, **overrides):
        """The estimator configuration, with ``overrides`` (e.g. ``n_templates``) applied last."""
        changes = dict(self.params, **overrides)
        if self.kind == "line2d":
            from refpose_cv.peers import Line2DConfig

            return Line2DConfig(**changes)
        from refpose_cv.config import EstimatorConfig

        return EstimatorConfig().with_(**changes)


def _onnx_model_available() -> bool:
    try:
        from models_onnx import model_path
    except ImportError:
        return False
    return model_path("template_classifier.onnx").is_file()


def available_variants(*, include_onnx: Optional[bool] = None) -> dict:
    """Variants by name: the classical selector with 1 or 4 hypotheses and M = 0 or 5 refinement iterations,
    the ONNX selector (default settings; only when ``models_onnx/template_classifier.onnx`` exists, or when
    ``include_onnx`` is True), and the LINE-2D peer."""
    out = {"default-h4-m5": BenchVariant("default-h4-m5", "refpose", (("hypotheses", 4), ("refine_iterations", 5)),
                                         "RefPose defaults: encoder selector + learned head v2, keypoint hypotheses, flip check, "
                                         "4 hypotheses, M=5 (the default)")}
    # The defaults on two threads (EstimatorConfig.workers): the same poses; with their own random streams the
    # hypotheses' first iterations run in the threads too (other poses, as another seed gives).
    default = out["default-h4-m5"].params
    out["default-w2"] = BenchVariant("default-w2", "refpose", default + (("workers", 2),),
                                     "the defaults on 2 threads (coarse stage, flow checks): the default's poses")
    out["default-own-w2"] = BenchVariant("default-own-w2", "refpose",
                                         default + (("workers", 2), ("hypothesis_rng", "own")),
                                         "the defaults on 2 threads, each hypothesis its own random stream, so "
                                         "their first iterations run in the threads")
    # A speed lever of the fifth session (branch speed5), only when named: refinement's PnP RANSAC stops at 50
    # iterations instead of 150 (other poses; its AR on the decision data is in RESULTS.md "Speed, fifth session").
    out["default-r50"] = BenchVariant("default-r50", "refpose", default + (("refine_ransac_iterations", 50),),
                                      "the defaults with refinement's PnP RANSAC at 50 iterations (150 default)")
    # A speed lever of the eighth session (branch speed8), only when named: refinement's PnP on the unique
    # correspondences with a weight each (EstimatorConfig.refine_pnp_weighted; RESULTS.md "Speed, eighth session").
    out["default-pw"] = BenchVariant("default-pw", "refpose", default + (("refine_pnp_weighted", True),),
                                     "the defaults with refinement's PnP on unique, weighted correspondences")
    # Speed levers of the ninth session (branch speed9), only when named (RESULTS.md "Speed, ninth session"):
    # -k2, only the best 2 hypotheses by agreement + verifier after their first iteration go on; -k2fast, the
    # `--preset fast` (that with every other lever measured: 160 px hypothesis iterations, weighted PnP, 750 flow
    # points, no recheck; refpose_cv.presets).
    from refpose_cv.presets import PRESETS

    k2 = default + (("hypothesis_keep", 2), ("hypothesis_keep_score", "verifier"))
    out["default-k2"] = BenchVariant("default-k2", "refpose", k2,
                                     "the defaults, the best 2 hypotheses after one iteration go on")
    out["default-k2fast"] = BenchVariant("default-k2fast", "refpose", default + tuple(PRESETS["fast"].items()),
                                         "the fast preset (--preset fast): default-k2 at 160 px, weighted PnP, "
                                         "750 flow points, no flip recheck")
    # The fifteenth session's neighbours of the default, only when named: the serial path (workers=1, the same
    # poses), and the other mask presets of its flip work (branch flip15; RESULTS.md "Flips on symmetric shapes"):
    # the fourteenth session's (no flip recheck), the recheck without the spin family, the spin family (12) in both
    # checks.
    out["default-w1"] = BenchVariant("default-w1", "refpose", default + (("workers", 1),),
                                     "the defaults on 1 thread (the serial path): the default's poses")
    # The renderer before the seventeenth session's default, only when named (RESULTS.md "Defaults of the seventeenth
    # session"): llvmpipe with two rasteriser threads (one per core here) instead of drawing on the calling thread
    # (Renderer(raster_threads=0)); the renders, so the poses, are the same bit for bit.
    out["default-lp2"] = BenchVariant("default-lp2", "refpose", default,
                                      "the defaults with LP_NUM_THREADS=2 (llvmpipe's two rasteriser threads, the "
                                      "renderer before the seventeenth session): the default's poses",
                                      env=(("LP_NUM_THREADS", "2"),))
    # The sixteenth session's default, only when named: no flip refined before the recheck compares it
    # (RESULTS.md "Defaults of the seventeenth session").
    out["default-r0"] = BenchVariant("default-r0", "refpose", default + (("flip_refine_top", 0),),
                                     "the defaults with flip_refine_top=0, the sixteenth session's default")
    for name, preset, what in (("default-fm", "fast_masks", "no flip recheck, the fourteenth session's default"),
                               ("default-rc", "fast_masks_recheck", "the flip recheck without the spin family"),
                               ("default-spin", "fast_masks_spin", "the spin family (12) in both flip checks"),
                               ("default-s6r", "fast_masks_spin6r",
                                "the spin family (6) in the recheck only, the fifteenth session's default")):
        out[name] = BenchVariant(name, "refpose", default + (("mask_preset", preset),),
                                 f"the defaults with mask_preset={preset!r} (masked queries: {what})")
    # The classical variants are the pipeline of 3b3cee2: classical selector, no keypoints, no flip check,
    # no encoder term and no verifier in the final choice.
    classical = (("selector", "classical"), ("keypoint_hypotheses", 0), ("flip_measure", "none"),
                 ("final_encoder_weight", 0.0), ("final_verifier", "none"))
    for h in (4, 1):
        for m in (5, 0):
            name = f"classical-h{h}-m{m}"
            hyp = "hypothesis" if h == 1 else "hypotheses"
            out[name] = BenchVariant(name, "refpose", classical + (("hypotheses", h), ("refine_iterations", m)),
                                     f"RefPose, classical selector, no keypoints or flip check, {h} {hyp}, M={m}")
    if include_onnx or (include_onnx is None and _onnx_model_available()):
        onnx = classical[1:] + (("selector", "onnx"), ("hypotheses", 4), ("refine_iterations", 5))
        out["onnx-h4-m5"] = BenchVariant("onnx-h4-m5", "refpose", onnx,
                                         "RefPose, ONNX template classifier, 4 hypotheses, M=5")
    out["line2d"] = BenchVariant("line2d", "line2d", (), "LINE-2D peer (cv2.linemod.getDefaultLINE): N views x "
                                                         "in-plane steps (default 128 x 30), 4 scales, mask; "
                                                         "contour-chamfer refinement of offset and scale")
    return out


# -- the dataset ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BenchDatasetSpec:
    """The synthetic dataset the benchmark makes."""

    images: int = 50
    """Images (one scene folder)."""
    objects: int = 6
    """Objects: a third procedural, the rest pybullet_data meshes (half everyday objects, half random_urdfs
    numbered >= 500); all procedural when pybullet is not installed."""
    objects_per_image: int = 3
    seed: int = 50
    width: int = 640
    height: int = 480
    pybullet: bool = True
    """Use pybullet_data meshes when pybullet is installed."""
    min_random_urdf: int = 500
    """Lowest ``random_urdfs`` number drawn (the lower ones may have been looked at during development)."""

    def __post_init__(self):
        for name in ("images", "objects", "objects_per_image"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name}: expected a positive integer, got {getattr(self, name)!r}")


def _bench_objects(spec: BenchDatasetSpec, rng) -> tuple:
    """(SynthObjects, their source names) for ``spec``."""
    from refpose_cv.synth import load_mesh_objects, procedural_objects, pybullet_mesh_paths
    from refpose_cv.synth.sources import PYBULLET_OBJECTS

    pyb_rng, proc_rng = rng.spawn(2)
    paths = []
    if spec.pybullet:
        try:
            every = pybullet_mesh_paths("objects")
            shapes = [p for p in pybullet_mesh_paths("random_urdfs")
                      if os.path.basename(os.path.dirname(p)).isdigit()
                      and int(os.path.basename(os.path.dirname(p))) >= spec.min_random_urdf]
        except InputError as exc:
            log.warning("bench dataset: %s; procedural objects only", exc)
            every, shapes = [], []
        n_pyb = spec.objects - spec.objects // 3 if (every or shapes) else 0
        n_every = min(len(every), n_pyb // 2)
        n_shapes = min(len(shapes), n_pyb - n_every)
        paths = [every[i] for i in pyb_rng.permutation(len(every))[:n_every]]
        paths += [shapes[i] for i in pyb_rng.permutation(len(shapes))[:n_shapes]]
    objects = load_mesh_objects(paths, units="m", diameter_range=SYNTH_DIAMETER_RANGE_MM, rng=pyb_rng,
                                argname="pybullet") if paths else []
    names = []
    for p in paths:
        rel = next((e for e in PYBULLET_OBJECTS if p.endswith(e)), None)
        names.append(f"pybullet:{rel}" if rel else f"pybullet:random_urdfs/{os.path.basename(p)}")
    n_proc = spec.objects - len(objects)
    procs = procedural_objects(n_proc, proc_rng, diameter_range=SYNTH_DIAMETER_RANGE_MM)
    names += [o.source or f"procedural:{o.mesh.name}" for o in procs]
    return objects + procs, names


def make_bench_dataset(out_dir, spec: BenchDatasetSpec = BenchDatasetSpec(), *, overwrite: bool = False) -> dict:
    """Generate the benchmark's synthetic BOP dataset in ``out_dir`` (or keep the one already there, if it
    was made with the same ``spec``); returns its description (spec, object sources, counts).

    Parameters
    ----------
    out_dir : folder of the dataset (``camera.json``, ``models/``, ``test/000000/``).
    spec : BenchDatasetSpec.
    overwrite : regenerate even when a dataset of the same spec is there.
    """
    from refpose_cv.atomic import write_json_atomic
    from refpose_cv.synth import SynthConfig, generate_dataset

    out_dir = Path(out_dir)
    info_path = out_dir / _DATASET_INFO
    if info_path.is_file() and not overwrite:
        try:
            info = json.loads(info_path.read_text())
            if info.get("spec") == asdict(spec):
                log.info("bench: reusing the dataset in %s", out_dir)
                return info
        except ValueError:
            pass
    rng = np.random.default_rng(spec.seed)
    obj_rng, gen_rng = rng.spawn(2)
    objects, names = _bench_objects(spec, obj_rng)
    config = SynthConfig(width=spec.width, height=spec.height, n_scenes=1, images_per_scene=spec.images,
                         objects_per_image=min(spec.objects_per_image, len(objects)))
    summary = generate_dataset(out_dir, objects, config, gen_rng, overwrite=True)
    info = {"spec": asdict(spec), "objects": {str(i + 1): n for i, n in enumerate(names)},
            "n_images": summary.n_images, "n_instances": summary.n_instances, "n_targets": summary.n_targets,
            "seconds": summary.seconds}
    write_json_atomic(info_path, info)
    return info


# -- one variant, in its own process ------------------------------------------------------------------------
def _peak_rss_mib() -> float:
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2**20 if sys.platform == "darwin" else rss / 1024.0  # bytes on macOS, KiB on Linux


def _worker(spec_path: str) -> int:
    """Body of the variant process: estimate every target, write ``run.json`` beside the CSV."""
    import functools

    from refpose_cv.atomic import write_json_atomic
    from refpose_cv.bop.run import BopRunOptions, run_bop_estimation

    spec = json.loads(Path(spec_path).read_text())
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    variant = BenchVariant(spec["name"], spec["kind"], tuple(tuple(p) for p in spec["params"]))
    config = variant.config(**spec["overrides"])
    if variant.kind == "line2d":
        from refpose_cv.peers import Line2DEstimator as Estimator
    else:
        from refpose_cv.estimator import PoseEstimator as Estimator
    factory = functools.partial(Estimator.from_bop_models, config=config, cache_dir=spec["cache_dir"])
    t0 = time.perf_counter()
    report = run_bop_estimation(spec["dataset"], spec["csv"], estimator_factory=factory,
                                options=BopRunOptions(max_images=spec["max_images"], progress=False))
    write_json_atomic(Path(spec["csv"]).with_name("run.json"), {
        "wall_s": time.perf_counter() - t0, "peak_rss_mib": _peak_rss_mib(), "n_images": report.n_images,
        "n_targets": report.n_targets, "n_estimates": len(report.estimates), "failures": report.failures,
        "stage_seconds_per_object": report.stage_means(), "per_object_timings": report.timings,
        "config": asdict(config)})
    return 0


def _run_variant_process(variant: BenchVariant, dataset_dir: Path, folder: Path, *, max_images, overrides: dict) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    cache = folder / "template_cache"
    shutil.rmtree(cache, ignore_errors=True)  # every variant builds its templates, and is timed doing it
    spec = {"name": variant.name, "kind": variant.kind, "params": [list(p) for p in variant.params],
            "overrides": overrides, "dataset": str(dataset_dir), "csv": str(folder / "results.csv"),
            "cache_dir": str(cache), "max_images": max_images, "env": dict(variant.env)}
    spec_path = folder / "spec.json"
    spec_path.write_text(json.dumps(spec, indent=2))
    env = {**os.environ, **dict(variant.env)}
    root = str(Path(__file__).resolve().parents[1])  # so the worker imports this very checkout
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    log_path = folder / "worker.log"
    with open(log_path, "w") as fh:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", str(spec_path)],
                              stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=root)
    shutil.rmtree(cache, ignore_errors=True)
    if proc.returncode != 0:
        tail = log_path.read_text(errors="replace")[-2000:]
        raise BenchError(f"variant {variant.name}: worker exited with {proc.returncode}; end of {log_path}:\n{tail}")
    return json.loads((folder / "run.json").read_text())


# -- scoring and pictures -------------------------------------------------------------------------------------
@dataclass
class VariantResult:
    """What one variant scored and cost.

    scores : dict of :meth:`~refpose_cv.bop.evaluate.Bop19Scores.to_dict`.
    stage_seconds : dict stage -> mean seconds per object.
    peak_rss_mib : float, the variant process's peak resident memory, MiB.
    """

    variant: BenchVariant
    scores: dict
    stage_seconds: dict
    peak_rss_mib: float
    wall_s: float
    n_estimates: int
    n_failures: int
    folder: str
    montage: Optional[str] = None
    config: dict = field(default_factory=dict)
    build_s_per_object: Optional[float] = None
    """Template time summed over the estimates, divided by the number of objects: about one build each."""

    def row(self) -> dict:
        """The table row, keyed by :data:`TABLE_COLUMNS`."""
        s = self.scores
        r = {"variant": self.variant.name, "AR": s["AR"], "AR_VSD": s["AR_VSD"], "AR_MSSD": s["AR_MSSD"],
             "AR_MSPD": s["AR_MSPD"]}
        for st in STAGES:
            r[f"{st} s/obj"] = self.stage_seconds.get(st)
        r["peak RSS MiB"] = self.peak_rss_mib
        return r


def _selected_targets(ds, max_images: Optional[int]) -> tuple:
    """The targets of the images ``run_bop_estimation`` estimates (its first ``max_images`` in sorted order)."""
    from refpose_cv.bop.dataset import targets_from_gt

    targets = ds.load_targets() if ds.targets_path.is_file() else targets_from_gt(ds)
    keys = sorted({(t.scene_id, t.im_id) for t in targets})
    if max_images is not None:
        keys = keys[:max_images]
    keep = set(keys)
    return tuple(t for t in targets if (t.scene_id, t.im_id) in keep)


def _case_errors(ds, estimates, targets, *, n_points: int = 1000) -> list:
    """One case per evaluated GT instance of each target: (MSSD / diameter or inf, scene_id, im_id, obj_id, gt,
    estimate or None), estimates matched to instances as the BOP evaluation does
    (:func:`~refpose_cv.bop.evaluate.per_instance_errors`, symmetries discretised as in BOP19)."""
    from refpose_cv.bop.evaluate import Bop19Config, per_instance_errors
    from refpose_cv.bop.symmetry import get_symmetry_transformations
    from refpose_cv.mesh import load_mesh

    by_target: dict = {}
    for e in estimates:
        by_target.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    pts, syms, cases, scenes = {}, {}, [], {}
    rng = np.random.default_rng(0)
    for t in targets:
        if t.scene_id not in scenes:
            scenes.clear()
            scenes[t.scene_id] = ds.load_scene(t.scene_id)
        im = scenes[t.scene_id].images[t.im_id]
        if t.obj_id not in pts:
            v = load_mesh(ds.model_path(t.obj_id, for_eval=True)).vertices.astype(np.float64)
            pts[t.obj_id] = v[rng.choice(len(v), min(n_points, len(v)), replace=False)]
            syms[t.obj_id] = get_symmetry_transformations(ds.models_info[t.obj_id], Bop19Config().max_sym_disc_step)
        ests = by_target.get((t.scene_id, t.im_id, t.obj_id), [])
        for m in per_instance_errors(im.gt, ests, obj_id=t.obj_id, diameter=ds.models_info[t.obj_id].diameter,
                                     pts=pts[t.obj_id], syms=syms[t.obj_id], inst_count=t.inst_count):
            est = ests[m.estimate] if m.estimate >= 0 else None
            cases.append((m.mssd_rel, t.scene_id, t.im_id, t.obj_id, m.gt, est))
    return cases


def _tile(ds, renderer, case, meshes: dict, scenes: dict) -> np.ndarray:
    """The image around one case with its estimated (green) and ground-truth (blue) contours."""
    from refpose_cv.geometry import make_pose
    from refpose_cv.mesh import load_mesh
    from refpose_cv.viz import overlay

    err, scene_id, im_id, obj_id, g, est = case
    if scene_id not in scenes:
        scenes.clear()
        scenes[scene_id] = ds.load_scene(scene_id)
    im = scenes[scene_id].images[im_id]
    if obj_id not in meshes:
        meshes[obj_id] = load_mesh(ds.model_path(obj_id))
    image = im.load_rgb()
    est_pose = None if est is None else make_pose(est.R, est.t)
    pic = overlay(image, renderer, [(meshes[obj_id], est_pose, g.cam_from_obj)], im.K)
    box = g.bbox_obj if g.bbox_obj is not None and g.bbox_obj[2] > 0 else (0, 0, image.shape[1], image.shape[0])
    x, y, w, h = box
    side = int(max(96, 1.8 * max(w, h)))
    cx, cy = x + w / 2.0, y + h / 2.0
    x0 = int(np.clip(cx - side / 2, 0, max(0, image.shape[1] - side)))
    y0 = int(np.clip(cy - side / 2, 0, max(0, image.shape[0] - side)))
    return pic[y0 : y0 + side, x0 : x0 + side]


def _montage(ds, renderer, cases: list, path: Path, *, n: int) -> Optional[str]:
    """Best ``n`` cases (first row) and worst ``n`` (second row) as one PNG."""
    from refpose_cv.atomic import write_image_atomic
    from refpose_cv.viz import montage

    if not cases:
        return None
    order = sorted(range(len(cases)), key=lambda i: (cases[i][0], i))
    best = order[: min(n, (len(order) + 1) // 2)]
    worst = [i for i in order[::-1] if i not in best][:n]
    meshes, scenes, tiles, captions = {}, {}, [], []
    for label, idx in (("best", best), ("worst", worst)):
        for i in idx:
            c = cases[i]
            tiles.append(_tile(ds, renderer, c, meshes, scenes))
            what = "no estimate" if c[5] is None else f"MSSD {c[0]:.2f} d"
            captions.append(f"{label}: s{c[1]} im{c[2]} obj{c[3]} {what}")
        while len(tiles) % n:
            tiles.append(np.zeros((32, 32, 3), np.uint8))
            captions.append("")
    write_image_atomic(path, montage(tiles, columns=n, tile_width=240, captions=captions))
    return str(path)


# -- the report ---------------------------------------------------------------------------------------------
def _fmt(v, digits: int) -> str:
    if v is None:
        return "n/a"
    return f"{v:.{digits}f}"


@dataclass
class BenchReport:
    """All variants of one benchmark run."""

    results: list
    dataset: dict
    date: str
    machine: str
    command: str
    out_dir: str
    code: str = ""
    errors: dict = field(default_factory=dict)
    load_average: tuple = ()
    """1-minute load average of the machine at the start and the end of the run (other work slows timings)."""

    def table_rows(self) -> list:
        return [r.row() for r in self.results]

    def to_markdown(self) -> str:
        """The table with its date, machine, command and dataset, as markdown."""
        head = "| " + " | ".join(TABLE_COLUMNS) + " |"
        sep = "|" + "|".join(["---"] + ["---:"] * (len(TABLE_COLUMNS) - 1)) + "|"
        lines = [head, sep]
        for row in self.table_rows():
            cells = [row["variant"]] + [_fmt(row[c], 3) for c in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")]
            cells += [_fmt(row[f"{s} s/obj"], 3) for s in STAGES] + [_fmt(row["peak RSS MiB"], 0)]
            lines.append("| " + " | ".join(cells) + " |")
        d = self.dataset
        objs = ", ".join(f"{k}: {v}" for k, v in d.get("objects", {}).items()) or "see the dataset's models/"
        notes = [
            f"Date: {self.date}. Machine: {self.machine}. Code: {self.code}."
            + (f" Load average (1 min) at start / end: {self.load_average[0]:.1f} / {self.load_average[1]:.1f}."
               if len(self.load_average) == 2 else ""),
            f"Command: `{self.command}`" if self.command else None,
            f"Dataset: {d.get('path')} ({d.get('n_images_evaluated')} images, {d.get('n_targets_evaluated')} "
            f"targets; objects {objs}); ground-truth detections (bbox_visib + mask_visib).",
            "AR = mean(AR_VSD, AR_MSSD, AR_MSPD) (BOP19). Seconds per object are means over the successful "
            "estimates of each stage; 'templates' includes the first-use template build (amortised) with an "
            "empty cache for every variant; 'n/a' = a stage the method does not have. Peak RSS: ru_maxrss of "
            "the variant's own process.",
            "",
            "| variant | what | estimates | failures | template build s/object | wall s |",
            "|---|---|---:|---:|---:|---:|",
        ]
        for r in self.results:
            notes.append(f"| {r.variant.name} | {r.variant.description} | {r.n_estimates} | {r.n_failures} | "
                         f"{_fmt(r.build_s_per_object, 2)} | {r.wall_s:.0f} |")
        for name, err in self.errors.items():
            notes.append(f"\nVariant {name} failed and is not in the table: {err.splitlines()[0]}")
        return "\n".join(lines) + "\n\n" + "\n".join(n for n in notes if n is not None) + "\n"

    def to_dict(self) -> dict:
        return {
            "date": self.date, "machine": self.machine, "code": self.code, "command": self.command,
            "dataset": self.dataset, "errors": self.errors, "load_average": list(self.load_average),
            "columns": list(TABLE_COLUMNS), "rows": self.table_rows(),
            "variants": [{"name": r.variant.name, "kind": r.variant.kind, "description": r.variant.description,
                          "config": r.config, "scores": r.scores, "stage_seconds_per_object": r.stage_seconds,
                          "peak_rss_mib": r.peak_rss_mib, "wall_s": r.wall_s, "n_estimates": r.n_estimates,
                          "n_failures": r.n_failures, "build_s_per_object": r.build_s_per_object,
                          "folder": r.folder, "montage": r.montage}
                         for r in self.results],
        }


def machine_description() -> str:
    """E.g. ``"2-core CPU (Intel(R) Xeon(R) ...), Linux x86_64, no GPU used"``."""
    model = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            model = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), model)
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (f"{cores}-core CPU{f' ({model})' if model else ''}, {platform.system()} {platform.machine()}, "
            "no GPU used (rendering: moderngl EGL)")


def _load_average() -> Optional[float]:
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def code_version() -> str:
    """``git describe``-like text of the checkout this module runs from (commit, and whether it has changes)."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    if not commit:
        return "unknown (not a git checkout)"
    return f"commit {commit}" + (" with uncommitted changes to tracked files" if dirty else "")


@dataclass(frozen=True)
class BenchOptions:
    """What :func:`run_benchmark` runs, beside its output folder."""

    dataset_dir: Optional[str] = None
    """A BOP dataset to reuse; None makes the synthetic one of ``spec`` in ``OUT/dataset``."""
    spec: BenchDatasetSpec = BenchDatasetSpec()
    """The dataset made."""
    variants: Optional[tuple] = None
    """Names from :func:`available_variants`; None: :data:`DEFAULT_VARIANTS` (those available)."""
    max_images: Optional[int] = None
    """Estimate only the first images (sorted by scene, image); the evaluation uses the same ones."""
    n_templates: Optional[int] = None
    """Override N of every variant (RefPose and LINE-2D alike)."""
    inplane_step_deg: Optional[float] = None
    """Override the LINE-2D peer's in-plane step."""
    refiner: Optional[str] = None
    """Override the refiner (classical | learned | hybrid) of every RefPose variant."""
    montage_cases: int = 4
    """Best and worst cases drawn per variant."""
    command: str = ""
    """The command line, recorded in the report."""

    def overrides(self, variant: BenchVariant) -> dict:
        """Configuration fields every variant of this run changes."""
        out = {}
        if self.n_templates is not None:
            out["n_templates"] = int(self.n_templates)
        if self.inplane_step_deg is not None and variant.kind == "line2d":
            out["inplane_step_deg"] = float(self.inplane_step_deg)
        if self.refiner is not None and variant.kind == "refpose":
            out["refiner"] = str(self.refiner)
        return out


def _variant_names(variants: Optional[Sequence[str]], known: dict) -> list:
    if variants is None:
        return [v for v in DEFAULT_VARIANTS if v in known]
    names = list(dict.fromkeys(variants))
    unknown = [v for v in names if v not in known]
    if unknown:
        raise InputError(f"variants: unknown {unknown}; available: {sorted(known)} (onnx-h4-m5 needs "
                         "models_onnx/template_classifier.onnx)")
    return names


def _bench_dataset(out_dir: Path, options: BenchOptions) -> tuple:
    """(dataset folder, its description, the BopDataset, the targets evaluated)."""
    from refpose_cv.bop.dataset import read_bop_dataset

    if options.dataset_dir is None:
        dataset_dir = out_dir / "dataset"
        info = make_bench_dataset(dataset_dir, options.spec)
    else:
        dataset_dir = Path(options.dataset_dir)
        info_path = dataset_dir / _DATASET_INFO
        info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    ds = read_bop_dataset(dataset_dir)
    targets = _selected_targets(ds, options.max_images)
    if not targets:
        raise DatasetError(f"dataset {dataset_dir}: no targets to estimate")
    info = dict(info, path=str(dataset_dir), n_images_evaluated=len({(t.scene_id, t.im_id) for t in targets}),
                n_targets_evaluated=sum(t.inst_count for t in targets))
    return dataset_dir, info, ds, targets


def _score_variant(v: BenchVariant, run: dict, ds, targets, renderer, folder: Path, montage_cases: int) -> VariantResult:
    """Evaluate one variant's results CSV, draw its montage and gather its row."""
    from refpose_cv.atomic import write_json_atomic
    from refpose_cv.bop.evaluate import evaluate_bop19
    from refpose_cv.bop.results import read_bop_results

    estimates = read_bop_results(folder / "results.csv") if (folder / "results.csv").is_file() else []
    scores = evaluate_bop19(ds, estimates, targets=targets, renderer=renderer, progress=False)
    write_json_atomic(folder / "scores.json", scores.to_dict())
    cases = _case_errors(ds, estimates, targets)
    picture = _montage(ds, renderer, cases, folder / "montage.png", n=montage_cases)
    n_objects = len({t.obj_id for t in targets})
    build = sum(t.get("templates", 0.0) for t in run["per_object_timings"]) / max(n_objects, 1)
    return VariantResult(v, scores.to_dict(), run["stage_seconds_per_object"], run["peak_rss_mib"], run["wall_s"],
                         run["n_estimates"], len(run["failures"]), str(folder), picture, run.get("config", {}), build)


def run_benchmark(out_dir, options: BenchOptions = BenchOptions(), *,
                  on_variant: Optional[Callable[[VariantResult], None]] = None) -> BenchReport:
    """Run the benchmark and write ``bench.md``, ``bench.json`` and one folder per variant into ``out_dir``.

    Parameters
    ----------
    out_dir : output folder.
    options : BenchOptions.
    on_variant : called with each :class:`VariantResult` as it is done.

    Returns
    -------
    BenchReport; a variant whose process fails is left out of the table and named in ``errors``.
    """
    from refpose_cv.atomic import write_json_atomic, write_text_atomic
    from refpose_cv.render import Renderer

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    load_start = _load_average()
    known = available_variants()
    names = _variant_names(options.variants, known)
    dataset_dir, info, ds, targets = _bench_dataset(out_dir, options)
    results, errors = [], {}
    with Renderer() as renderer:
        for name in names:
            v, folder = known[name], out_dir / name
            log.info("bench: running %s", name)
            try:
                run = _run_variant_process(v, dataset_dir, folder, max_images=options.max_images,
                                           overrides=options.overrides(v))
            except BenchError as exc:  # one broken variant must not lose the others' results
                log.error("%s", exc)
                errors[name] = str(exc)
                continue
            results.append(_score_variant(v, run, ds, targets, renderer, folder, options.montage_cases))
            if on_variant is not None:
                on_variant(results[-1])
    report = BenchReport(results, info, datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                         machine_description(), options.command, str(out_dir), code_version(), errors,
                         tuple(x for x in (load_start, _load_average()) if x is not None))
    write_text_atomic(out_dir / "bench.md", report.to_markdown())
    write_json_atomic(out_dir / "bench.json", report.to_dict())
    return report


if __name__ == "__main__":  # the variant worker: python benchmarks/bench.py --worker SPEC.json
    if len(sys.argv) != 3 or sys.argv[1] != "--worker":
        sys.exit("usage: python benchmarks/bench.py --worker SPEC.json (run by refpose bench)")
    sys.exit(_worker(sys.argv[2]))
