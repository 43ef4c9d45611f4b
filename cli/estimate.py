"""``refpose estimate``: poses for the detections of an image folder (MegaPose or generic layout)."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import click

from .options import estimator_options, fail_on_input_error, make_config, output_dir_option

log = logging.getLogger("refpose.estimate")


@click.command("estimate")
@click.argument("folder", type=click.Path(exists=True, file_okay=False))
@output_dir_option(default="refpose_out", show_default=True, help="Output folder: poses.json and overlays/.")
@click.option("--meshes", "meshes_dir", type=click.Path(exists=True, file_okay=False), default=None,
              help="Mesh folder (default: FOLDER/meshes).")
@click.option("--no-overlay", is_flag=True, help="Do not write overlay pictures.")
@estimator_options
@fail_on_input_error
def estimate(folder, out_dir, meshes_dir, no_overlay, selector, hypotheses, refine_iterations, n_templates, refiner,
             cache_dir, mesh_units):
    """Estimate the pose of every detection in FOLDER.

    FOLDER is MegaPose's example layout (image_rgb.png, camera_data.json, inputs/object_data.json,
    meshes/) or the generic one (images/, camera.json, detections.json, meshes/). Writes
    OUT/poses.json and OUT/overlays/IMAGE.png (estimated contours in green). Failures are recorded
    there and the rest goes on; the exit status is 1 only when no pose at all was found.
    """
    from tqdm import tqdm

    from refpose_cv.atomic import write_image_atomic, write_json_atomic
    from refpose_cv.errors import RefPoseError
    from refpose_cv.estimator import PoseEstimator
    from refpose_cv.inputs import find_mesh, read_folder
    from refpose_cv.viz import overlay

    folder = Path(folder)
    out = Path(out_dir)
    jobs = read_folder(folder)
    mdir = Path(meshes_dir) if meshes_dir else folder / "meshes"
    labels = sorted({d.label for j in jobs for d in j.detections})
    meshes = {label: find_mesh(mdir, label) for label in labels}
    config = make_config(selector, hypotheses, refine_iterations, n_templates, refiner)
    records, n_ok, n_fail = [], 0, 0
    with PoseEstimator(meshes, config=config, cache_dir=cache_dir, mesh_units=mesh_units) as est:
        for job in tqdm(jobs, desc="images", unit="img", disable=len(jobs) < 2):
            rec = {"image": str(job.image_path), "K": None if job.K is None else job.K.tolist(), "objects": []}
            try:
                image = job.load_image()  # raises the job's own error (no K, image not there)
            except RefPoseError as exc:
                log.error("%s: %s", job.image_path, exc)
                rec["error"] = str(exc)
                records.append(rec)
                n_fail += 1
                continue
            t0 = time.perf_counter()
            items, captions = [], []
            for det in job.detections:
                try:
                    res = est.estimate(image, job.K, bbox=det.bbox, obj_id=det.label)
                    d = res.to_dict()
                except RefPoseError as exc:
                    log.error("%s / %s: %s", job.image_path.name, det.label, exc)
                    d = {"obj_id": det.label, "success": False, "reason": str(exc)}
                    res = None
                d["label"] = det.label
                d["bbox"] = det.bbox.tolist()
                rec["objects"].append(d)
                if res is not None and res.success:
                    n_ok += 1
                    items.append((est.mesh(det.label), res.cam_from_obj, None))
                    captions.append(f"{det.label} {res.score:.2f}")
                    click.echo(f"{job.image_path.name} {det.label}: t = {_fmt(res.t)} mm, score {res.score:.2f}, "
                               f"{res.timings['total'] * 1000:.0f} ms")
                else:
                    n_fail += 1
                    click.echo(f"{job.image_path.name} {det.label}: failed ({d.get('reason')})", err=True)
            rec["seconds"] = time.perf_counter() - t0
            if not no_overlay:
                ov = overlay(image, est.renderer, items, job.K, labels=captions)
                path = out / "overlays" / f"{job.image_path.stem}.png"
                write_image_atomic(path, ov)
                rec["overlay"] = str(path)
            records.append(rec)
            write_json_atomic(out / "poses.json", {"results": records})  # after every image: nothing is lost
    write_json_atomic(out / "poses.json", {"results": records})
    click.echo(f"{n_ok} poses, {n_fail} failures; wrote {out / 'poses.json'}"
               + ("" if no_overlay else f" and overlays in {out / 'overlays'}"))
    if n_ok == 0 and n_fail > 0:
        raise click.exceptions.Exit(1)  # nothing succeeded: let scripts notice


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.1f}" for x in v) + "]"
