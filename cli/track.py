"""``refpose track``: follow one object through a video, a folder of frames, or a BOP scene."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import click

from .options import cache_option, check_output_dir, check_output_file, fail_on_input_error, mesh_units_option

log = logging.getLogger("refpose.track")

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _numbers(text: str, n: int, what: str) -> list:
    try:
        values = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError as exc:
        raise click.BadParameter(f"expected {n} comma-separated numbers, got {text!r}", param_hint=what) from exc
    if len(values) != n:
        raise click.BadParameter(f"expected {n} comma-separated numbers, got {len(values)}", param_hint=what)
    return values


def _read_K(camera, K_text):
    """K (3, 3) from ``--K fx,fy,cx,cy`` or a camera JSON: {"K": 3x3 or 9} (also MegaPose's camera_data.json)
    or BOP's camera.json (fx, fy, cx, cy)."""
    import numpy as np

    from refpose_cv.geometry import validate_K
    from refpose_cv.inputs import read_json

    if (camera is None) == (K_text is None):
        raise click.UsageError("give the camera with exactly one of --camera FILE or --K fx,fy,cx,cy")
    if K_text is not None:
        fx, fy, cx, cy = _numbers(K_text, 4, "--K")
        return validate_K([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], name="--K")
    data = read_json(Path(camera), what="--camera")
    if isinstance(data, dict) and "K" in data:
        return validate_K(data["K"], name=f"--camera {camera} K")
    if isinstance(data, dict) and all(k in data for k in ("fx", "fy", "cx", "cy")):
        return validate_K(np.array([[data["fx"], 0, data["cx"]], [0, data["fy"], data["cy"]], [0, 0, 1]]),
                          name=f"--camera {camera}")
    raise click.BadParameter("expected {\"K\": ...} or BOP's fx, fy, cx, cy", param_hint="--camera")


def _read_init(bbox_text, init_json):
    """(bbox [x, y, w, h] or None, mask (H, W) bool or None) of the first frame."""
    from refpose_cv.inputs import read_image, read_json

    if (bbox_text is None) == (init_json is None):
        raise click.UsageError("give the first frame's object with exactly one of --bbox x,y,w,h or --init FILE")
    if bbox_text is not None:
        return _numbers(bbox_text, 4, "--bbox"), None
    data = read_json(Path(init_json), what="--init")
    if not isinstance(data, dict):
        raise click.BadParameter("expected a JSON object", param_hint="--init")
    if "mask" in data:
        mask = read_image(Path(init_json).parent / data["mask"], name="--init mask")[..., 0] > 127
        return data.get("bbox"), mask
    if "bbox" in data:
        return data["bbox"], None
    if "bbox_modal" in data:  # MegaPose: [xmin, ymin, xmax, ymax]
        x0, y0, x1, y1 = data["bbox_modal"]
        return [x0, y0, x1 - x0, y1 - y0], None
    raise click.BadParameter("expected 'bbox' [x, y, w, h], 'bbox_modal' or 'mask' (a png beside the JSON)",
                             param_hint="--init")


def _frames(source: Path):
    """(names, iterator of (name, BGR image), count or None): a folder's images in name order, or a video."""
    import cv2

    from refpose_cv.errors import DatasetError
    from refpose_cv.inputs import read_image

    if source.is_dir():
        paths = sorted(p for p in source.iterdir() if p.suffix.lower() in _IMAGE_EXT)
        if not paths:
            raise DatasetError(f"SOURCE: no images ({', '.join(_IMAGE_EXT)}) in {source}")
        return ((p.name, read_image(p)) for p in paths), len(paths)
    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
        raise DatasetError(f"SOURCE: cv2.VideoCapture cannot open {source}")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None

    def read():
        i = 0
        try:
            while True:
                ok, image = cap.read()
                if not ok:
                    return
                yield f"{source.stem}_{i:06d}", image
                i += 1
        finally:
            cap.release()

    return read(), count


def _tracker_config(iterations, crop, lost_score, no_redetect):
    from refpose_cv.tracking import TrackerConfig

    changes = dict(refine_iterations=iterations, crop_size=crop, lost_score=lost_score)
    cfg = TrackerConfig().with_(**{k: v for k, v in changes.items() if v is not None})
    return cfg.with_(redetect=False) if no_redetect else cfg


def _csv_text(records: list) -> str:
    head = "frame,name,status,score,R,t,seconds"
    rows = []
    for r in records:
        R = " ".join(f"{v:.8g}" for row in r.get("R", []) for v in row)
        t = " ".join(f"{v:.6f}" for v in r.get("t_mm", []))
        rows.append(f"{r['frame']},{r['name']},{r['status']},{r['score']:.6f},{R},{t},{r['seconds']:.6f}")
    return "\n".join([head] + rows) + "\n"


class _Overlay:
    """The overlay output: an MJPG .avi (readable everywhere OpenCV is, also headless) or png frames."""

    def __init__(self, mode: str, out: Path, fps: float):
        self.mode, self.out, self.fps, self._writer = mode, out, fps, None

    def add(self, name, image, renderer, mesh, frame, K):
        import cv2

        from refpose_cv.atomic import write_image_atomic
        from refpose_cv.viz import draw_pose_contour

        if self.mode == "none":
            return
        color = {"lost": (0, 0, 255), "redetected": (0, 200, 255)}.get(frame.status, (0, 255, 0))
        ov = image if frame.cam_from_obj is None else draw_pose_contour(image, renderer, mesh, frame.cam_from_obj, K,
                                                                         color=color)
        cv2.putText(ov, f"{frame.index} {frame.status} {frame.result.score:.2f}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX,
                    0.55, color, 1, cv2.LINE_AA)
        if self.mode == "frames":
            write_image_atomic(self.out / "overlays" / f"{Path(name).stem}.png", ov)
            return
        if self._writer is None:
            self.out.mkdir(parents=True, exist_ok=True)
            self._writer = cv2.VideoWriter(str(self.out / "overlay.avi"), cv2.VideoWriter_fourcc(*"MJPG"), self.fps,
                                           (ov.shape[1], ov.shape[0]))
        self._writer.write(ov)

    def close(self):
        if self._writer is not None:
            self._writer.release()


@dataclass(frozen=True)
class _SourceJob:
    """What ``refpose track SOURCE`` was asked: where, which object, how it starts and what to write."""

    source: Path
    mesh: str
    out: Path
    K: object
    bbox: object
    mask: object
    mesh_units: str = "mm"
    overlay: str = "video"
    fps: float = 10.0
    max_frames: Optional[int] = None


def _track_source(job: _SourceJob, tracker_config, cache_dir):
    """Track through a folder or video; returns the per-frame records."""
    from tqdm import tqdm

    from refpose_cv.atomic import write_json_atomic, write_text_atomic
    from refpose_cv.tracking import PoseTracker

    out, K, max_frames = job.out, job.K, job.max_frames
    frames, count = _frames(job.source)
    if max_frames is not None:
        count = min(count, max_frames) if count else max_frames
    records, ov = [], _Overlay(job.overlay, out, job.fps)
    with PoseTracker(job.mesh, config=tracker_config, cache_dir=cache_dir, mesh_units=job.mesh_units) as tracker, \
            tqdm(total=count, desc="track", unit="frame") as bar:
        for i, (name, image) in enumerate(frames):
            if max_frames is not None and i >= max_frames:
                break
            frame = tracker.start(image, K, bbox=job.bbox, mask=job.mask) if i == 0 else tracker.step(image, K)
            records.append(dict(name=name, **frame.to_dict()))
            ov.add(name, image, tracker.estimator.renderer, tracker.mesh, frame, K)
            bar.update(1)
            bar.set_postfix_str(frame.status)
        ov.close()
    if not records:
        raise click.ClickException(f"no frames could be read from {job.source}")
    write_json_atomic(out / "poses.json", {"source": str(job.source), "K": K.tolist(), "frames": records,
                                           "config": tracker_config.__dict__})
    write_text_atomic(out / "poses.csv", _csv_text(records))
    return records


def _track_bop(dataset, scene, obj_id, out_csv, tracker_config, cache_dir, max_frames):
    """Track a BOP scene and write the BOP19 CSV; returns the per-frame records."""
    from tqdm import tqdm

    from refpose_cv.bop.results import write_bop_results
    from refpose_cv.bop.tracking import track_bop_scene
    from refpose_cv.tracking import PoseTracker

    def factory(path):
        return PoseTracker(path, config=tracker_config, cache_dir=cache_dir)

    with tqdm(desc="track", unit="frame") as bar:
        result = track_bop_scene(dataset, scene, obj_id, factory, max_images=max_frames,
                                 on_frame=lambda f: (bar.update(1), bar.set_postfix_str(f.status)))
    write_bop_results(out_csv, result.estimates)
    return [dict(name=str(im), **f.to_dict()) for im, f in zip(result.im_ids, result.frames)]


@click.command("track")
@click.argument("source", required=False, type=click.Path(exists=True, path_type=Path))
@click.option("--mesh", type=click.Path(exists=True, dir_okay=False), help="The object's mesh (PLY/OBJ/GLB).")
@click.option("--out", "out", type=click.Path(), required=True,
              help="Output folder (poses.json, poses.csv, overlay.avi); with --bop the BOP19 results CSV.")
@click.option("--camera", type=click.Path(exists=True, dir_okay=False),
              help="Camera JSON: {\"K\": 3x3} or BOP's camera.json (fx, fy, cx, cy).")
@click.option("--K", "K_text", metavar="FX,FY,CX,CY", help="The camera matrix's four numbers (instead of --camera).")
@click.option("--bbox", "bbox_text", metavar="X,Y,W,H", help="The object's box in the first frame, pixels.")
@click.option("--init", "init_json", type=click.Path(exists=True, dir_okay=False),
              help="JSON with the first frame's 'bbox' [x, y, w, h], 'bbox_modal' or 'mask' (png beside it).")
@click.option("--bop", "bop_dataset", type=click.Path(exists=True, file_okay=False),
              help="Track through a BOP dataset's scene instead (with --scene and --obj-id), from the first GT box.")
@click.option("--scene", type=int, default=None, help="BOP scene id (with --bop).")
@click.option("--obj-id", type=int, default=None, help="BOP object id (with --bop).")
@cache_option()
@click.option("--iterations", type=click.IntRange(1, 20), default=None, help="Refinement iterations per frame.")
@click.option("--crop", type=click.IntRange(32, 512), default=None, help="Refinement crop side, pixels.")
@click.option("--lost-score", type=click.FloatRange(0, 1), default=None,
              help="Render-and-compare score below which the track is lost (and re-detected).")
@click.option("--no-redetect", is_flag=True, help="Never re-detect: report lost frames and go on.")
@click.option("--overlay", type=click.Choice(["video", "frames", "none"]), default="video", show_default=True,
              help="Overlay output: OUT/overlay.avi (MJPG), OUT/overlays/*.png, or none.")
@click.option("--fps", type=click.FloatRange(min=0.1), default=10.0, show_default=True, help="Frame rate of the overlay video.")
@click.option("--max-frames", type=click.IntRange(min=1), default=None, help="Stop after this many frames.")
@mesh_units_option(help="Units of the --mesh file.")
@fail_on_input_error
def track(source, mesh, out, camera, K_text, bbox_text, init_json, bop_dataset, scene, obj_id, cache_dir, iterations,
          crop, lost_score, no_redetect, overlay, fps, max_frames, mesh_units):
    """Track one object through SOURCE (a video file, or a folder of frames read in name order).

    The first frame gets a full estimate from --bbox or --init; every later frame is refined from a
    constant-velocity prediction, and re-detected when its render-and-compare score drops below
    --lost-score. Each frame's status is tracked, redetected or lost (init for the first).

    With --bop DATASET --scene S --obj-id O, object O is tracked through scene S in image order from the
    first image's GT box, and --out is a BOP19 CSV (one row per frame, each with its own time) for
    `refpose bop eval`.
    """
    cfg = _tracker_config(iterations, crop, lost_score, no_redetect)
    t0 = time.perf_counter()
    if bop_dataset is not None:
        if scene is None or obj_id is None or source is not None:
            raise click.UsageError("--bop needs --scene and --obj-id, and no SOURCE")
        check_output_file(out)
        records = _track_bop(bop_dataset, scene, obj_id, out, cfg, cache_dir, max_frames)
    else:
        if source is None or mesh is None:
            raise click.UsageError("give SOURCE (a video or a folder of frames) and --mesh, or --bop DATASET")
        check_output_dir(out)
        K = _read_K(camera, K_text)
        bbox, mask = _read_init(bbox_text, init_json)
        job = _SourceJob(Path(source), mesh, Path(out), K, bbox, mask, mesh_units, overlay, fps, max_frames)
        records = _track_source(job, cfg, cache_dir)
    _summary(records, out, time.perf_counter() - t0)


def _summary(records: list, out, wall: float) -> None:
    counts = {s: sum(r["status"] == s for r in records) for s in ("init", "tracked", "redetected", "lost")}
    later = [r["seconds"] for r in records[1:]]
    fps = len(later) / sum(later) if later and sum(later) > 0 else float("nan")
    click.echo(f"{len(records)} frames: " + ", ".join(f"{v} {k}" for k, v in counts.items() if v)
               + f"; {fps:.1f} frames/s after the first ({wall:.1f} s in all) -> {out}")
