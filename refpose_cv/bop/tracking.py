"""Tracking one object through a BOP scene in image order, as a BOP19 results list.

Used by ``refpose track --bop`` and ``benchmarks/tracking_bench.py``: the track starts from the first
image's ground-truth box (``bbox_visib`` of the object's most visible instance) and every image gets one
row, whose ``time`` is that image's own tracking time (reading the image excluded).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from ..errors import DatasetError
from ..tracking import TrackFrame
from .dataset import read_bop_dataset
from .detections import gt_detections
from .results import PoseEstimate

__all__ = ["BopTrack", "track_bop_scene"]

log = logging.getLogger(__name__)


@dataclass
class BopTrack:
    """A tracked BOP scene.

    frames : list of TrackFrame, one per image, in image order.
    im_ids : list of int, the image of each frame.
    estimates : list of PoseEstimate (BOP19 rows; frames without any pose have none).
    gt : list of (4, 4) float64 mm or None, the object's ground-truth ``cam_from_obj`` per frame
        (its most visible instance), for benchmarks.
    """

    frames: list = field(default_factory=list)
    im_ids: list = field(default_factory=list)
    estimates: list = field(default_factory=list)
    gt: list = field(default_factory=list)


def _gt_pose(image, obj_id: int) -> Optional[np.ndarray]:
    inst = [g for g in image.gt if g.obj_id == obj_id]
    if not inst:
        return None
    return max(inst, key=lambda g: g.visib_fract if g.visib_fract is not None else 1.0).cam_from_obj


def track_bop_scene(dataset_dir, scene_id: int, obj_id: int, tracker_factory: Callable, *, split: str = "test",
                    max_images: Optional[int] = None, on_frame: Optional[Callable[[TrackFrame], None]] = None) -> BopTrack:
    """Track ``obj_id`` through scene ``scene_id`` of a BOP dataset.

    Parameters
    ----------
    dataset_dir : dataset root (``camera.json``, ``models/``, ``SPLIT/``).
    scene_id, obj_id : int.
    tracker_factory : callable(mesh path) -> PoseTracker (the caller sets the configuration).
    split : split folder.
    max_images : track only the first this many images.
    on_frame : called with each TrackFrame (a progress bar's hook).

    Returns
    -------
    BopTrack
    """
    ds = read_bop_dataset(dataset_dir, split=split)
    if int(scene_id) not in ds.scene_ids:
        raise DatasetError(f"scene: {scene_id} is not a scene of {ds.split_dir} (scenes {list(ds.scene_ids)})")
    scene = ds.load_scene(int(scene_id))
    images = [scene.images[k] for k in sorted(scene.images)][:max_images]
    if not images:
        raise DatasetError(f"scene: scene {scene_id} has no images")
    dets = gt_detections(images[0], int(obj_id), 1)
    if not dets or dets[0].bbox is None:
        raise DatasetError(f"obj_id: object {obj_id} has no visible ground-truth box in the first image "
                           f"({images[0].im_id}) of scene {scene_id}")
    out = BopTrack()
    with tracker_factory(ds.model_path(int(obj_id))) as tracker:
        for n, image in enumerate(images):
            rgb = image.load_rgb()
            frame = (tracker.start(rgb, image.K, bbox=dets[0].bbox) if n == 0 else tracker.step(rgb, image.K))
            out.frames.append(frame)
            out.im_ids.append(image.im_id)
            out.gt.append(_gt_pose(image, int(obj_id)))
            if frame.result.success:
                out.estimates.append(PoseEstimate.from_pose(int(scene_id), image.im_id, int(obj_id),
                                                            frame.result.score, frame.cam_from_obj, frame.seconds))
            if on_frame is not None:
                on_frame(frame)
    return out
