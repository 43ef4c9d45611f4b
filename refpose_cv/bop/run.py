"""The one batch loop of the project: images in, one record per detection out.

Every command that estimates poses over many images (``refpose estimate``, ``refpose demo``,
``refpose bop estimate``, the benchmark) describes its work as :class:`ImageTask` items and consumes
:func:`iter_images` or :func:`iter_results`. A problem of one image or one detection (an unreadable file,
a missing scene, a broken mask, a rejected detection, an estimate that fails) becomes a failed
:class:`DetectionRecord` with its reason, and the loop goes on.

:func:`estimate_image` is the work of one image; it only needs an estimator (anything with
``estimate(image, K, bbox=, mask=, obj_id=)``), so it can be mapped over images by other schedulers with one
estimator per worker. :func:`run_bop_estimation` runs the targets of a BOP dataset and writes a BOP19
results CSV; it journals every finished image, so an interrupted run resumes where it stopped
(:mod:`refpose_cv.bop._journal`).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Callable, Iterable, Iterator, Mapping, Optional, Sequence

import numpy as np

from ..errors import RefPoseError
from . import _journal
from .dataset import BopDataset, read_bop_dataset, targets_from_gt
from .detections import Detection2D, gt_detections, read_cnos_detections
from .results import PoseEstimate, write_bop_results

__all__ = [
    "ObjectRequest",
    "ImageTask",
    "DetectionRecord",
    "ImageResult",
    "estimate_image",
    "iter_images",
    "iter_results",
    "fixed_detections",
    "bop_image_tasks",
    "BopRunOptions",
    "BopRunReport",
    "RunInterrupted",
    "run_bop_estimation",
]

log = logging.getLogger(__name__)


# -- the work of one image ---------------------------------------------------------------------
def _as_tuple(items) -> tuple:
    return tuple(items)


def fixed_detections(detections: Iterable[Detection2D]) -> Callable[[], tuple]:
    """A picklable detection loader that returns ``detections`` (for :attr:`ObjectRequest.load_detections`)."""
    return functools.partial(_as_tuple, tuple(detections))


@dataclass(frozen=True)
class ObjectRequest:
    """The detections of one object asked for in an image.

    obj_id : the object's id (int for BOP data) or label (str), as the estimator knows it.
    load_detections : callable() -> sequence of :class:`~refpose_cv.bop.detections.Detection2D`; may raise a
        :class:`~refpose_cv.errors.RefPoseError` (e.g. an unreadable mask file), which fails this object only.
        An empty sequence is recorded as the failure ``"no detection"``.
    reason : non-empty when the object is known to fail before any work (e.g. a detection rejected when the
        detections file was read); it is recorded with this reason and not estimated.
    """

    obj_id: object
    load_detections: Callable[[], Sequence[Detection2D]] = fixed_detections(())
    reason: str = ""


@dataclass(frozen=True)
class ImageTask:
    """One image to estimate.

    key : hashable id of the image, e.g. ``(scene_id, im_id)`` or the image path.
    K : ndarray of shape (3, 3), float64, the camera matrix (pixels).
    load_image : callable() -> uint8 BGR (H, W, 3); may raise a RefPoseError, which fails the whole image.
    requests : tuple of :class:`ObjectRequest`, estimated in this order.
    error : non-empty when the image is known to be unusable (e.g. its scene folder is missing); every request
        then fails with this reason and nothing is read.
    """

    key: object
    K: Optional[np.ndarray]
    load_image: Optional[Callable[[], np.ndarray]]
    requests: tuple
    error: str = ""


@dataclass(frozen=True)
class DetectionRecord:
    """What became of one detection (or of an object or image that failed before any detection).

    key : the image's :attr:`ImageTask.key`.
    obj_id : the object's id or label.
    detection : the Detection2D estimated from, or None when the failure came before (no image, no detection).
    result : the estimator's PoseResult, or None when it was not called or raised.
    reason : why it failed ("" on success).
    image_seconds : wall-clock seconds spent on the whole image (reading it included), the same for every
        record of the image (BOP19's ``time``).
    """

    key: object
    obj_id: object
    detection: Optional[Detection2D] = None
    result: object = None
    reason: str = ""
    image_seconds: float = -1.0

    @property
    def success(self) -> bool:
        return self.result is not None and bool(self.result.success)


@dataclass(frozen=True, eq=False)
class ImageResult:
    """The records of one image, in request order, with the image's time.

    error : why the image could not be used ("" when it was read).
    image : the image read (uint8 BGR), only when :func:`estimate_image` was asked to keep it.
    """

    key: object
    K: Optional[np.ndarray]
    records: tuple
    seconds: float
    error: str = ""
    image: Optional[np.ndarray] = None


def _object_records(task: ImageTask, req: ObjectRequest, image, estimator) -> list:
    """The records of one request: one per detection, or one failure."""
    if req.reason:
        return [DetectionRecord(task.key, req.obj_id, reason=req.reason)]
    try:
        dets = list(req.load_detections())
    except RefPoseError as exc:
        return [DetectionRecord(task.key, req.obj_id, reason=str(exc))]
    if not dets:
        return [DetectionRecord(task.key, req.obj_id, reason="no detection")]
    out = []
    for det in dets:
        try:
            res = estimator.estimate(image, task.K, bbox=det.bbox, mask=det.get_mask(), obj_id=req.obj_id)
        except RefPoseError as exc:  # bad input of this detection: a failure, not the end of the batch
            out.append(DetectionRecord(task.key, req.obj_id, det, None, str(exc)))
            continue
        out.append(DetectionRecord(task.key, req.obj_id, det, res, "" if res.success else (res.reason or "failed")))
    return out


def estimate_image(task: ImageTask, estimator, *, keep_image: bool = False) -> ImageResult:
    """Estimate every request of one image; never raises for a problem of the image's own data.

    Parameters
    ----------
    task : ImageTask.
    estimator : object with ``estimate(image, K, *, bbox, mask, obj_id) -> PoseResult``.
    keep_image : return the image read in :attr:`ImageResult.image` (for overlays).

    Returns
    -------
    ImageResult whose records all carry the image's wall-clock time.
    """
    t0 = time.perf_counter()
    image, error = None, task.error
    if not error:
        try:
            image = task.load_image()
        except RefPoseError as exc:
            error = str(exc)
    if error:
        records = [DetectionRecord(task.key, r.obj_id, reason=error) for r in task.requests]
    else:
        records = [rec for req in task.requests for rec in _object_records(task, req, image, estimator)]
    seconds = time.perf_counter() - t0
    for r in records:
        if not r.success:
            log.warning("%s obj %s: %s", _key_text(task.key), r.obj_id, r.reason)
    records = tuple(replace(r, image_seconds=seconds) for r in records)
    return ImageResult(task.key, task.K, records, seconds, error, image if keep_image else None)


def _key_text(key) -> str:
    if isinstance(key, tuple) and len(key) == 2:
        return f"scene {key[0]} image {key[1]}"
    return str(key)


def iter_images(tasks: Iterable[ImageTask], estimator, *, keep_image: bool = False, progress: bool = False,
                total: Optional[int] = None) -> Iterator[ImageResult]:
    """:func:`estimate_image` over ``tasks``, in order, with an optional tqdm bar (stderr)."""
    from tqdm import tqdm

    for task in tqdm(tasks, desc="images", unit="img", total=total, disable=not progress):
        yield estimate_image(task, estimator, keep_image=keep_image)


def iter_results(tasks: Iterable[ImageTask], estimator, **kwargs) -> Iterator[DetectionRecord]:
    """One :class:`DetectionRecord` per detection (or failure) of every task; ``kwargs`` as :func:`iter_images`."""
    for res in iter_images(tasks, estimator, **kwargs):
        yield from res.records


# -- BOP targets as tasks ----------------------------------------------------------------------
def _targets_by_image(ds: BopDataset, targets_file) -> dict:
    tpath = Path(targets_file) if targets_file else ds.targets_path
    targets = ds.load_targets(tpath) if tpath.is_file() else targets_from_gt(ds)
    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    return by_image


def _cnos_requests(cnos, rejected: Sequence[dict], key, targets) -> tuple:
    """Requests of one image from CNOS detections: per target its ``inst_count`` best; rejected entries fail."""
    mine = [r for r in rejected if (r.get("scene_id"), r.get("im_id")) == key]
    out = []
    for t in targets:
        dets = [d for d in cnos.get(key, []) if d.obj_id == t.obj_id][: t.inst_count]
        if dets or not any(r.get("obj_id") == t.obj_id for r in mine):  # else its rejection says why
            out.append(ObjectRequest(t.obj_id, fixed_detections(dets)))
    return tuple(out) + tuple(ObjectRequest(r.get("obj_id"), reason=r["reason"]) for r in mine)


def _scene_or_error(ds: BopDataset, scene_id: int) -> tuple:
    try:
        return ds.load_scene(scene_id), ""
    except RefPoseError as exc:
        return None, f"scene {scene_id}: {exc}"


def bop_image_tasks(ds: BopDataset, by_image: Mapping, keys: Sequence, *, cnos=None,
                    rejected: Sequence[dict] = (), search: bool = False) -> Iterator[ImageTask]:
    """One :class:`ImageTask` per key ``(scene_id, im_id)`` of ``by_image`` (targets per image), in ``keys`` order.

    Scenes are read one at a time, as the tasks are consumed. ``cnos`` (from
    :func:`~refpose_cv.bop.detections.read_cnos_detections`) replaces the ground-truth detections; ``rejected``
    are its entries rejected at read time, recorded as failures of their image. ``search``: no detection at all,
    one box-less request per target (the estimator searches the whole image; :mod:`refpose_cv.detect`).
    """
    scene, scene_id, scene_error = None, None, ""
    for key in keys:
        if key[0] != scene_id:
            scene_id = key[0]
            scene, scene_error = _scene_or_error(ds, scene_id)
        targets = by_image[key]
        image = None if scene is None else scene.images.get(key[1])
        error = scene_error
        if not error and image is None:
            why = scene.image_errors.get(key[1])
            error = f"image {key[1]} is not in scene {scene_id}" + (f": {why}" if why else "")
        if error:
            yield ImageTask(key, None, None, tuple(ObjectRequest(t.obj_id) for t in targets), error)
            continue
        if search:
            requests = tuple(ObjectRequest(t.obj_id, fixed_detections([Detection2D(t.obj_id, None)])) for t in targets)
        elif cnos is None:
            requests = tuple(ObjectRequest(t.obj_id, functools.partial(gt_detections, image, t.obj_id, t.inst_count))
                             for t in targets)
        else:
            requests = _cnos_requests(cnos, rejected, key, targets)
        yield ImageTask(key, image.K, image.load_rgb, requests)


# -- a BOP run ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class BopRunOptions:
    """What :func:`run_bop_estimation` estimates and how it keeps its results."""

    split: str = "test"
    """Split folder (``test``, ``val``, ...)."""
    detections: str = "gt"
    """``"gt"`` (boxes and visible masks of the targets' GT instances), ``"none"`` (no detection: each target's
    object is searched in the whole image, one instance per target) or a CNOS / BOP default-detections JSON."""
    targets_file: Optional[str] = None
    """Targets file; default ``DATASET/test_targets_bop19.json``, else every GT instance at least 10 % visible."""
    max_images: Optional[int] = None
    """Estimate only the first images (sorted by scene, image)."""
    progress: bool = True
    """tqdm bar on stderr."""
    resume: bool = False
    """Continue an interrupted run from its journal (or keep the images of an existing CSV) instead of starting over."""
    report_extra: Mapping = field(default_factory=lambda: MappingProxyType({}))
    """JSON-ready entries added to the report file (e.g. the estimator configuration); they must match on resume."""


@dataclass
class BopRunReport:
    """What a run did.

    estimates : list of PoseEstimate written to the CSV (in the order of the images).
    failures : list of dicts (scene_id, im_id, obj_id, reason).
    timings : list of dicts, per estimated object: stage -> seconds.
    n_images, n_targets : counts of the images and targets of the run.
    n_images_done : images finished (by this run or, on resume, before it).
    n_images_resumed : images taken from an earlier run instead of being estimated again.
    complete : every image was done and the final CSV written.
    """

    estimates: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    timings: list = field(default_factory=list)
    n_images: int = 0
    n_targets: int = 0
    n_images_done: int = 0
    n_images_resumed: int = 0
    complete: bool = False

    def stage_means(self) -> dict:
        """Mean seconds per object for each stage (first-use template building included in 'templates')."""
        if not self.timings:
            return {}
        keys = sorted({k for t in self.timings for k in t})
        return {k: float(np.mean([t.get(k, 0.0) for t in self.timings])) for k in keys}

    def to_dict(self, extra: Mapping = MappingProxyType({})) -> dict:
        """The report file's content (``OUT.report.json``)."""
        return {"complete": self.complete, "n_images": self.n_images, "n_images_done": self.n_images_done,
                "n_images_resumed": self.n_images_resumed, "n_targets": self.n_targets,
                "n_estimates": len(self.estimates), "failures": self.failures,
                "stage_seconds_mean": self.stage_means(), "per_object_timings": self.timings, **dict(extra)}


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT (or a handler raising it): everything finished is in the journal.

    report : the BopRunReport so far (``complete`` False); journal : path of the partial CSV.
    """

    def __init__(self, report: BopRunReport, partial: Path):
        super().__init__(f"interrupted after {report.n_images_done} of {report.n_images} images")
        self.report = report
        self.partial = partial


def _image_outcome(res: ImageResult) -> tuple:
    """(PoseEstimate rows, failure dicts, timing dicts) of one BOP image."""
    scene_id, im_id = res.key
    rows, failures, timings = [], [], []
    for r in res.records:
        if not r.success:
            failures.append(dict(scene_id=scene_id, im_id=im_id, obj_id=r.obj_id, reason=r.reason))
            continue
        score = float(r.result.score) * float(r.detection.score)
        if not (np.isfinite(score) and np.all(np.isfinite(r.result.cam_from_obj))):
            failures.append(dict(scene_id=scene_id, im_id=im_id, obj_id=r.obj_id, reason="non-finite score or pose"))
            continue
        timings.append(dict(r.result.timings))
        rows.append(PoseEstimate.from_pose(scene_id, im_id, r.obj_id, score, r.result.cam_from_obj, res.seconds))
    return rows, failures, timings


def _settings(dataset_dir, options: BopRunOptions) -> dict:
    """What must agree between a run and the run it resumes."""
    return {"dataset": str(Path(dataset_dir).resolve()), "split": options.split, "detections": options.detections,
            "targets_file": options.targets_file, "max_images": options.max_images,
            "report_extra": _journal.jsonable(dict(options.report_extra))}


def _plan(dataset_dir, options: BopRunOptions) -> tuple:
    """(dataset, targets by image, image keys of the run, CNOS detections or None, rejected detections)."""
    ds = read_bop_dataset(dataset_dir, split=options.split)
    by_image = _targets_by_image(ds, options.targets_file)
    keys = sorted(by_image)[: options.max_images]
    cnos, rejected = None, []
    if options.detections not in ("gt", "none"):
        cnos = read_cnos_detections(options.detections, rejected=rejected)
    return ds, by_image, keys, cnos, rejected


@contextlib.contextmanager
def _in_process(estimator_factory: Callable, models_dir) -> Iterator[Callable]:
    """The default scheduler: one estimator in this process, the images in order (:func:`iter_images`)."""
    with estimator_factory(models_dir) as est:
        yield functools.partial(iter_images, estimator=est)


def run_bop_estimation(dataset_dir, out_csv, *, estimator_factory: Callable,
                       options: BopRunOptions = BopRunOptions(), scheduler=None) -> BopRunReport:
    """Estimate every target of a BOP split and write ``out_csv`` (BOP19) with ``OUT.report.json`` beside it.

    While running, each finished image is appended to ``OUT.partial`` (its rows) and ``OUT.partial.jsonl`` (its
    failures and timings), flushed to the operating system; ``out_csv`` and its report (``complete: true``) are
    written (atomically) only when every image is done, so an interrupted run never replaces a complete file.
    An interrupted run's report is ``OUT.partial.report.json`` (``complete: false``); ``options.resume``
    continues from the journal.

    Parameters
    ----------
    dataset_dir : the dataset root (``camera.json``, ``models/``, ``SPLIT/``).
    out_csv : the results CSV; its folder is created.
    estimator_factory : callable(models_dir) -> estimator usable as a context manager (lets the caller configure it).
    options : BopRunOptions.
    scheduler : None (the images in this process, in order) or an object whose ``open(estimator_factory,
        models_dir)`` is a context manager yielding ``map_images(tasks, *, progress, total)``, an iterator of
        :class:`ImageResult` in any order, e.g. :class:`refpose_cv.bop.cluster.DaskScheduler`. The results file
        is the same either way (rows in the run's image order; each image's own time).

    Returns
    -------
    BopRunReport (``complete`` True). A KeyboardInterrupt (SIGINT) becomes :class:`RunInterrupted`, after
    ``OUT.partial.report.json`` was written.
    """
    out_csv = Path(out_csv)
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    ds, by_image, keys, cnos, rejected = _plan(dataset_dir, options)
    report = BopRunReport(n_images=len(keys), n_targets=sum(len(by_image[k]) for k in keys))
    report.failures += [r for r in rejected if (r.get("scene_id"), r.get("im_id")) not in set(keys)]
    journal = _journal.Journal(out_csv, _settings(dataset_dir, options))
    done = journal.start(resume=options.resume, keys=keys)
    report.n_images_resumed = report.n_images_done = len(done)
    todo = [k for k in keys if k not in done]
    tasks = bop_image_tasks(ds, by_image, todo, cnos=cnos, rejected=rejected, search=options.detections == "none")
    try:
        opened = (scheduler.open if scheduler is not None else _in_process)(estimator_factory, ds.models_dir)
        with opened as map_images:
            for res in map_images(tasks, progress=options.progress, total=len(todo)):
                outcome = _image_outcome(res)
                journal.add(res.key, *outcome)
                done[res.key] = outcome
                report.n_images_done += 1
    except KeyboardInterrupt as exc:
        _collect(report, done, keys)
        journal.write_report(report.to_dict(dict(options.report_extra, partial=str(journal.partial))))
        raise RunInterrupted(report, journal.partial) from exc
    finally:
        journal.close()
    _collect(report, done, keys)
    report.complete = True
    write_bop_results(out_csv, report.estimates)
    _journal.write_json(_journal.report_path(out_csv), report.to_dict(options.report_extra))
    journal.remove()
    return report


def _collect(report: BopRunReport, done: Mapping, keys: Sequence) -> None:
    """Fill the report's estimates, failures and timings from the finished images, in the run's image order."""
    for key in keys:
        if key in done:
            rows, failures, timings = done[key]
            report.estimates.extend(rows)
            report.failures.extend(failures)
            report.timings.extend(timings)
