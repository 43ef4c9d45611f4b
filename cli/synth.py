"""``refpose synth``: generate a synthetic BOP-format dataset."""

from __future__ import annotations

import click

from .options import fail_on_input_error, mesh_units_option, output_dir_argument, split_option


def _check_range(ctx, param, value):
    if value is None:
        return None
    lo, hi = value
    if not 0 < lo <= hi:
        raise click.BadParameter(f"expected 0 < MIN <= MAX (mm), got {lo:g} {hi:g}", ctx=ctx, param=param)
    return (float(lo), float(hi))


@click.command("synth")
@output_dir_argument("out_dir")
@click.option("--meshes", "meshes", multiple=True, type=click.Path(exists=True, dir_okay=True),
              help="Mesh file (PLY/OBJ/GLB/STL) or folder of them; repeat the option for several.")
@mesh_units_option(help="Units of the --meshes files.")
@click.option("--diameter-range", nargs=2, type=float, default=None, callback=_check_range, metavar="MIN MAX",
              help="Rescale each mesh to a random diameter in this range, mm (default for --pybullet and "
                   "--procedural: 60 250; --meshes are not rescaled unless given).")
@click.option("--procedural", type=click.IntRange(min=0), default=0, show_default=True,
              help="Number of procedural objects (boxes, cylinders, tori, blobs, ...).")
@click.option("--procedural-shapes", default=None, metavar="SHAPE[,SHAPE...]",
              help="Shapes the --procedural objects cycle through, comma-separated (box, cylinder, cone, torus, "
                   "capsule, lathe, blob, extrusion; default: all).")
@click.option("--procedural-appearance", type=click.Choice(["random", "texture", "uniform", "field"]),
              default="random", show_default=True,
              help="Appearance of the --procedural objects: a texture, one colour, a colour field, or random.")
@click.option("--pybullet", type=click.IntRange(min=0), default=0, show_default=True,
              help="Number of pybullet_data meshes (needs the optional pybullet package).")
@click.option("--pybullet-subset", type=click.Choice(["all", "objects", "random_urdfs"]), default="all",
              show_default=True, help="Which pybullet_data meshes --pybullet draws from (everyday objects first).")
@click.option("--images", type=click.IntRange(min=1), default=25, show_default=True, help="Images per scene folder.")
@click.option("--scenes", type=click.IntRange(min=1), default=1, show_default=True, help="Scene folders.")
@click.option("--objects-per-image", type=click.IntRange(min=1), default=3, show_default=True)
@click.option("--distractors", type=click.IntRange(min=0), default=0, show_default=True,
              help="Unannotated procedural occluders per image.")
@click.option("--width", type=click.IntRange(min=16, max=8192), default=640, show_default=True)
@click.option("--height", type=click.IntRange(min=16, max=8192), default=480, show_default=True)
@click.option("--focal-range", nargs=2, type=float, default=(500.0, 700.0), show_default=True, metavar="MIN MAX",
              help="Focal length range, pixels.")
@click.option("--size-range", nargs=2, type=float, default=(0.15, 0.45), show_default=True, metavar="MIN MAX",
              help="Projected object diameter as a fraction of the image height (small objects: e.g. 0.08 0.2).")
@click.option("--fixed-camera", is_flag=True, help="One K for the whole dataset (default: a K per image).")
@split_option(help="Split folder (test, val, train_pbr, ...).")
@click.option("--seed", type=int, default=0, show_default=True, help="Same seed, identical files.")
@click.option("--overwrite", is_flag=True, help="Replace a dataset already in OUT_DIR.")
@click.option("--sequence", is_flag=True,
              help="Write ONE test scene of --images frames in smooth camera and object motion, with motion blur "
                   "(every object in every frame; one K of the mean focal length; --scenes, --objects-per-image, "
                   "--distractors, --fixed-camera and --split do not apply).")
@fail_on_input_error
def synth(out_dir, meshes, mesh_units, diameter_range, procedural, procedural_shapes, procedural_appearance, pybullet,
          pybullet_subset, images, scenes, objects_per_image, distractors, width, height, focal_range, size_range,
          fixed_camera, split, seed, overwrite, sequence):
    """Generate a synthetic BOP dataset in OUT_DIR: camera.json, models/, SPLIT/SCENE/{rgb,depth,mask,mask_visib}."""
    import numpy as np
    from tqdm import tqdm

    from refpose_cv.constants import SYNTH_DIAMETER_RANGE_MM
    from refpose_cv.errors import DatasetError, RefPoseError
    from refpose_cv.synth import SynthConfig, generate_dataset, load_mesh_objects, procedural_objects, pybullet_objects

    if not (meshes or procedural or pybullet):
        raise click.UsageError("no objects requested: pass --meshes, --procedural N or --pybullet N")
    lo, hi = focal_range
    if not 0 < lo <= hi:
        raise click.BadParameter(f"expected 0 < MIN <= MAX, got {lo:g} {hi:g}", param_hint="'--focal-range'")
    try:
        config = SynthConfig(width=width, height=height, n_scenes=scenes, images_per_scene=images,
                             objects_per_image=objects_per_image, distractors=distractors, split=split,
                             focal_range=(lo, hi), focal_per_image=not fixed_camera,
                             size_fraction=tuple(size_range))
    except RefPoseError as exc:
        raise click.BadParameter(str(exc)) from exc
    # One stream per source: adding pybullet meshes does not change the procedural ones.
    mesh_rng, pyb_rng, proc_rng, gen_rng = np.random.default_rng(seed).spawn(4)
    objects = []
    if meshes:
        try:
            objects += load_mesh_objects(meshes, units=mesh_units, diameter_range=diameter_range, rng=mesh_rng)
        except RefPoseError as exc:
            raise click.BadParameter(str(exc), param_hint="'--meshes'") from exc
    if pybullet:
        try:
            objects += pybullet_objects(pybullet, pyb_rng, subset=pybullet_subset,
                                        diameter_range=diameter_range or SYNTH_DIAMETER_RANGE_MM)
        except RefPoseError as exc:
            raise click.BadParameter(str(exc), param_hint="'--pybullet'") from exc
    if procedural:
        shapes = {} if procedural_shapes is None else {"shapes": [s.strip() for s in procedural_shapes.split(",")]}
        try:
            objects += procedural_objects(procedural, proc_rng,
                                          diameter_range=diameter_range or SYNTH_DIAMETER_RANGE_MM,
                                          appearance=procedural_appearance, **shapes)
        except RefPoseError as exc:
            raise click.BadParameter(str(exc), param_hint="'--procedural-shapes'") from exc

    if sequence:
        from refpose_cv.synth.sequence import SequenceConfig, generate_sequence

        seq = SequenceConfig(n_images=images, width=width, height=height, focal=0.5 * (lo + hi))
        scenes = 1
    with tqdm(total=scenes * images, unit="img", desc="synth", leave=False) as bar:
        try:
            if sequence:
                summary = generate_sequence(out_dir, objects, seq, gen_rng, overwrite=overwrite,
                                            on_image=lambda done, total: bar.update(1))
            else:
                summary = generate_dataset(out_dir, objects, config, gen_rng, overwrite=overwrite,
                                           on_image=lambda done, total: bar.update(1))
        except DatasetError as exc:
            raise click.BadParameter(f"{exc} (pass --overwrite to replace it)", param_hint="OUT_DIR") from exc
    click.echo(
        f"synth: wrote {summary.n_images} images ({summary.n_instances} instances, {summary.n_targets} targets) "
        f"of {summary.n_objects} objects to {summary.out_dir} in {summary.seconds:.1f} s "
        f"({summary.seconds / max(summary.n_images, 1):.3f} s/image)"
    )
