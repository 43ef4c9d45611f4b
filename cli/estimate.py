"""``refpose estimate``: poses for the detections of an image folder (MegaPose or generic layout)."""

from __future__ import annotations

import logging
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
@click.option("--detections", "detections_mode", type=click.Choice(["given", "none"]), default="given",
              show_default=True,
              help="'given': the folder's boxes; 'none': search every mesh of the meshes folder in every image "
                   "(LINE-2D box proposals, the best of a few by render-and-compare; detections.json not needed).")
@estimator_options
@fail_on_input_error
def estimate(folder, out_dir, meshes_dir, no_overlay, detections_mode, selector, hypotheses, refine_iterations,
             n_templates, refiner, cache_dir, mesh_units, preset, settings):
    """Estimate the pose of every detection in FOLDER.

    FOLDER is MegaPose's example layout (image_rgb.png, camera_data.json, inputs/object_data.json,
    meshes/) or the generic one (images/, camera.json, detections.json, meshes/). Writes
    OUT/poses.json and OUT/overlays/IMAGE.png (estimated contours in green). Failures are recorded
    there and the rest goes on; the exit status is 1 only when no pose at all was found.
    """
    from refpose_cv.atomic import write_image_atomic, write_json_atomic
    from refpose_cv.bop.run import iter_images
    from refpose_cv.estimator import PoseEstimator
    from refpose_cv.inputs import find_mesh, read_folder
    from refpose_cv.viz import overlay

    config = make_config(selector, hypotheses, refine_iterations, n_templates, refiner, settings, preset)  # fail before reading
    folder = Path(folder)
    out = Path(out_dir)
    jobs = read_folder(folder, detections=detections_mode == "given")
    mdir = Path(meshes_dir) if meshes_dir else folder / "meshes"
    if detections_mode == "none":
        jobs = [_undetected(job, mdir) for job in jobs]
    labels = sorted({d.label for j in jobs for d in j.detections})
    meshes = {label: find_mesh(mdir, label) for label in labels}
    records, n_ok, n_fail = [], 0, 0
    with PoseEstimator(meshes, config=config, cache_dir=cache_dir, mesh_units=mesh_units) as est:
        for res in iter_images(_tasks(jobs), est, keep_image=not no_overlay, progress=len(jobs) >= 2,
                               total=len(jobs)):
            path = res.key
            rec = {"image": str(path), "K": None if res.K is None else res.K.tolist(), "objects": []}
            if res.error:
                log.error("%s: %s", path, res.error)
                rec["error"] = res.error
                records.append(rec)
                n_fail += 1
                continue
            items, captions = [], []
            for r in res.records:
                d = r.result.to_dict() if r.result is not None else {"obj_id": r.obj_id, "success": False,
                                                                      "reason": r.reason}
                d["label"] = r.obj_id
                d["bbox"] = None if r.detection.bbox is None else r.detection.bbox.tolist()
                rec["objects"].append(d)
                if r.success:
                    n_ok += 1
                    items.append((est.mesh(r.obj_id), r.result.cam_from_obj, None))
                    captions.append(f"{r.obj_id} {r.result.score:.2f}")
                    click.echo(f"{path.name} {r.obj_id}: t = {_fmt(r.result.t)} mm, score {r.result.score:.2f}, "
                               f"{r.result.timings['total'] * 1000:.0f} ms")
                else:
                    n_fail += 1
                    click.echo(f"{path.name} {r.obj_id}: failed ({r.reason})", err=True)
            rec["seconds"] = res.seconds
            if res.image is not None:
                ov = overlay(res.image, est.renderer, items, res.K, labels=captions)
                opath = out / "overlays" / f"{path.stem}.png"
                write_image_atomic(opath, ov)
                rec["overlay"] = str(opath)
            records.append(rec)
            write_json_atomic(out / "poses.json", {"results": records})  # after every image: nothing is lost
    write_json_atomic(out / "poses.json", {"results": records})
    click.echo(f"{n_ok} poses, {n_fail} failures; wrote {out / 'poses.json'}"
               + ("" if no_overlay else f" and overlays in {out / 'overlays'}"))
    if n_ok == 0 and n_fail > 0:
        raise click.exceptions.Exit(1)  # nothing succeeded: let scripts notice


def _tasks(jobs) -> list:
    """The runner's tasks for the images of a folder: one request per detection, box only, keyed by the path."""
    from refpose_cv.bop.detections import Detection2D
    from refpose_cv.bop.run import ImageTask, ObjectRequest, fixed_detections

    # job.load_image raises the job's own error (no K for it, the image not there): the image's failure.
    return [ImageTask(job.image_path, job.K, job.load_image,
                      tuple(ObjectRequest(d.label, fixed_detections([Detection2D(d.label, d.bbox, d.score)]))
                            for d in job.detections))
            for job in jobs]


def _undetected(job, meshes_dir: Path):
    """The job with one box-less detection per mesh of ``meshes_dir`` (``--detections none``)."""
    from dataclasses import replace

    from refpose_cv.errors import DatasetError
    from refpose_cv.inputs import Detection

    exts = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")
    labels = sorted({p.stem for p in meshes_dir.iterdir() if p.suffix.lower() in exts}) if meshes_dir.is_dir() else []
    if not labels:
        raise DatasetError(f"--detections none: no meshes in {meshes_dir} to search for")
    return replace(job, detections=tuple(Detection(label, None) for label in labels))


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.1f}" for x in v) + "]"
