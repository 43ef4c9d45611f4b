"""Running the estimator over a BOP dataset's targets and writing a BOP19 results CSV."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ..errors import RefPoseError
from .dataset import read_bop_dataset, targets_from_gt
from .detections import Detection2D, gt_detections, read_cnos_detections
from .results import PoseEstimate, write_bop_results

__all__ = ["BopRunReport", "run_bop_estimation"]

log = logging.getLogger(__name__)


@dataclass
class BopRunReport:
    """What a run did.

    estimates : list of PoseEstimate written to the CSV.
    failures : list of dicts (scene_id, im_id, obj_id, reason).
    timings : list of dicts, per estimated object: stage -> seconds.
    n_images, n_targets : counts.
    """

    estimates: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    timings: list = field(default_factory=list)
    n_images: int = 0
    n_targets: int = 0

    def stage_means(self) -> dict:
        """Mean seconds per object for each stage (first-use template building included in 'templates')."""
        if not self.timings:
            return {}
        keys = sorted({k for t in self.timings for k in t})
        return {k: float(np.mean([t.get(k, 0.0) for t in self.timings])) for k in keys}


def run_bop_estimation(
    dataset_dir,
    out_csv,
    *,
    estimator_factory: Callable,
    split: str = "test",
    detections: str = "gt",
    targets_file: Optional[str] = None,
    max_images: Optional[int] = None,
    progress: bool = True,
    flush_every: int = 10,
) -> BopRunReport:
    """Estimate every target of a BOP split and write ``out_csv`` (BOP19, atomically).

    Parameters
    ----------
    dataset_dir : the dataset root (``camera.json``, ``models/``, ``SPLIT/``).
    estimator_factory : callable(models_dir) -> PoseEstimator (lets the caller set configuration).
    detections : ``"gt"`` (boxes and masks of the targets' GT instances), ``"none"`` (no detection: each target's
        object is searched in the whole image, one instance per target; see :mod:`refpose_cv.detect`) or a
        CNOS JSON path.
    targets_file : ``test_targets_bop19.json`` by default; when absent, targets come from the GT.
    max_images : stop after this many images (quick runs).
    flush_every : rewrite the CSV every this many images, so an interrupted run keeps its results.
    """
    from tqdm import tqdm

    ds = read_bop_dataset(dataset_dir, split=split)
    tpath = Path(targets_file) if targets_file else ds.targets_path
    targets = ds.load_targets(tpath) if tpath.is_file() else targets_from_gt(ds)
    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    keys = sorted(by_image)
    if max_images is not None:
        keys = keys[:max_images]
    cnos = None if detections in ("gt", "none") else read_cnos_detections(detections)
    report = BopRunReport(n_images=len(keys), n_targets=sum(len(by_image[k]) for k in keys))
    scenes: dict = {}
    out_csv = Path(out_csv)
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    with estimator_factory(ds.models_dir) as est:
        for n, (scene_id, im_id) in enumerate(tqdm(keys, desc="images", unit="img", disable=not progress)):
            if scene_id not in scenes:
                scenes.clear()  # one scene's records at a time
                scenes[scene_id] = ds.load_scene(scene_id)
            image = scenes[scene_id].images.get(im_id)
            t0 = time.perf_counter()
            rows = []
            try:
                if image is None:
                    raise RefPoseError(f"image {im_id} is not in scene {scene_id}")
                rgb = image.load_rgb()
            except RefPoseError as exc:
                for t in by_image[(scene_id, im_id)]:
                    report.failures.append(dict(scene_id=scene_id, im_id=im_id, obj_id=t.obj_id, reason=str(exc)))
                log.error("scene %d image %d: %s", scene_id, im_id, exc)
                continue
            for t in by_image[(scene_id, im_id)]:
                if detections == "none":
                    dets = [Detection2D(t.obj_id, None)]  # no box, no mask: the estimator searches the image
                elif cnos is None:
                    dets = gt_detections(image, t.obj_id, t.inst_count)
                else:
                    dets = [d for d in cnos.get((scene_id, im_id), []) if d.obj_id == t.obj_id][: t.inst_count]
                if not dets:
                    report.failures.append(dict(scene_id=scene_id, im_id=im_id, obj_id=t.obj_id, reason="no detection"))
                for det in dets:
                    try:
                        res = est.estimate(rgb, image.K, bbox=det.bbox, mask=det.get_mask(), obj_id=t.obj_id)
                    except RefPoseError as exc:
                        res = None
                        reason = str(exc)
                    if res is None or not res.success:
                        reason = reason if res is None else res.reason
                        report.failures.append(dict(scene_id=scene_id, im_id=im_id, obj_id=t.obj_id, reason=reason))
                        log.warning("scene %d image %d obj %d: %s", scene_id, im_id, t.obj_id, reason)
                        continue
                    report.timings.append(dict(res.timings))
                    rows.append((t.obj_id, res.score * det.score, res.cam_from_obj))
            seconds = time.perf_counter() - t0
            report.estimates.extend(PoseEstimate.from_pose(scene_id, im_id, o, s, T, seconds) for o, s, T in rows)
            if flush_every and (n + 1) % flush_every == 0:
                write_bop_results(out_csv, report.estimates)
    write_bop_results(out_csv, report.estimates)
    return report
