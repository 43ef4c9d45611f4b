"""``refpose bop symmetries``: find the models' symmetries (shape and appearance) and optionally declare them."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .options import fail_on_input_error, mesh_units_option


def _models_dir(path: Path) -> Path:
    """The folder holding ``models_info.json``: ``PATH/models`` or PATH itself."""
    for folder in (path / "models", path):
        if (folder / "models_info.json").is_file():
            return folder
    raise click.BadParameter(f"no models_info.json in {path} or {path / 'models'}", param_hint="DATASET_DIR")


def _count(entry: dict) -> str:
    return f"{len(entry.get('symmetries_discrete', []))} + {len(entry.get('symmetries_continuous', []))}"


@click.command("symmetries")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--write", is_flag=True,
              help="Declare the symmetries found in models_info.json (atomically), for the objects that declare none.")
@click.option("--replace", is_flag=True, help="With --write: replace declared symmetries too.")
@mesh_units_option()
@fail_on_input_error
def symmetries(dataset_dir: Path, write: bool, replace: bool, mesh_units: str) -> None:
    """Find the symmetries of DATASET_DIR's models (a BOP dataset folder or its models/ folder): the rotations
    that map each mesh's shape and colours onto itself (refpose_cv.mesh_symmetry). BOP's metrics count a pose up
    to the declared symmetries, so a plain bowl written without them makes every equivalent pose an error.

    Prints, per object, the declared and the found counts (discrete + continuous)."""
    from tqdm import tqdm

    from refpose_cv.atomic import write_json_atomic
    from refpose_cv.errors import DatasetError
    from refpose_cv.mesh import load_mesh
    from refpose_cv.mesh_symmetry import detect_symmetries
    from refpose_cv.synth.writer import symmetry_fields

    if replace and not write:
        raise click.UsageError("--replace needs --write")
    folder = _models_dir(dataset_dir)
    info_path = folder / "models_info.json"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"models_info.json: {info_path} is not readable JSON: {exc}") from exc
    changed = []
    click.echo(f"{'obj_id':>6}  {'declared':>9}  {'found':>9}")
    for key in tqdm(sorted(info, key=int), desc="symmetries", unit="model", leave=False):
        mesh = load_mesh(folder / f"obj_{int(key):06d}.ply", units=mesh_units, argname="DATASET_DIR")
        found = symmetry_fields(*detect_symmetries(mesh, rng=0))
        declared = {k: v for k, v in info[key].items() if k.startswith("symmetries_")}
        click.echo(f"{int(key):>6}  {_count(declared):>9}  {_count(found):>9}")
        if write and (replace or not declared) and found != declared:
            info[key] = {k: v for k, v in info[key].items() if not k.startswith("symmetries_")} | found
            changed.append(int(key))
    if write:
        if changed:
            write_json_atomic(info_path, info)
        click.echo(f"{info_path}: symmetries declared for {len(changed)} object(s) {changed}", err=True)
