"""Make the seventh session's two synthetic decision sets, h7-photo and h8-clutter, from a fresh clone.

Both sets hold only objects that no network of this project trained on (benchmarks/RESULTS.md, "Two decision
sets of objects no network trained on, and the defaults of the seventh session"):

- h7-photo: the textured, non-symmetric meshes of ``../shared/data/real/ycbv-mini/models`` (a PLY whose texture
  file is there and whose ``models_info.json`` entry declares no symmetry), HOPE's BBQ sauce of
  ``../shared/data/examples/barbecue-sauce`` and 3 textured procedural shapes; 40 images, 4 objects + 3 occluders
  each, 0.10-0.35 of the image height.
- h8-clutter: 12 random_urdfs of the held-out ids >= 500 (drawn with ``numpy.random.default_rng(80)``), random
  vertex colours, and 4 procedural shapes; 30 images, 6 objects + 4 occluders each, 0.08-0.25 of the height.

Usage::

    python benchmarks/decision_sets.py OUT [--shared ../shared] [--only h7|h8]

writes OUT/h7-meshes, OUT/h7-photo, OUT/h8-meshes, OUT/h8-clutter (the meshes copied, then ``refpose synth``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

H7_SYNTH = ["--procedural", "3", "--procedural-appearance", "texture", "--images", "40", "--objects-per-image", "4",
            "--distractors", "3", "--size-range", "0.1", "0.35", "--seed", "70"]
H8_SYNTH = ["--mesh-units", "m", "--diameter-range", "60", "250", "--procedural", "4", "--images", "30",
            "--objects-per-image", "6", "--distractors", "4", "--size-range", "0.08", "0.25", "--seed", "80"]
H8_URDFS, H8_SEED, URDF_SPLIT = 12, 80, 500


def _texture_of(ply: Path):
    """The texture file a PLY names (``refpose_cv.mesh``'s reference reader), or None."""
    from refpose_cv.mesh import _referenced_files

    textures = [Path(ref) for kind, ref in _referenced_files(str(ply)) if kind == "texture"]
    return textures[0] if textures else None


def h7_meshes(shared: Path, out: Path) -> list:
    """Copy the textured, non-symmetric ycbv-mini models (as ``ycb_NN.ply``) and the BBQ sauce mesh into ``out``."""
    models = shared / "data/real/ycbv-mini/models"
    info = json.loads((models / "models_info.json").read_text())
    out.mkdir(parents=True, exist_ok=True)
    copied = []
    for ply in sorted(models.glob("obj_*.ply")):
        obj_id = int(ply.stem.split("_")[1])
        entry = info.get(str(obj_id), {})
        texture = _texture_of(ply)
        if "symmetries_discrete" in entry or "symmetries_continuous" in entry or texture is None or not texture.is_file():
            continue
        shutil.copy(ply, out / f"ycb_{obj_id:02d}.ply")
        shutil.copy(texture, out / texture.name)
        copied.append(obj_id)
    bbq = shared / "data/examples/barbecue-sauce/meshes"
    for f in ("hope-obj_000002.ply", "hope_000002.png"):
        shutil.copy(bbq / f, out / f)
    return copied


def h8_meshes(out: Path) -> list:
    """Copy 12 held-out random_urdfs (ids >= 500) into ``out`` as ``urdf_NNN.obj``."""
    from refpose_cv.synth import pybullet_mesh_paths

    pool = sorted(pybullet_mesh_paths("random_urdfs"))[URDF_SPLIT:]
    out.mkdir(parents=True, exist_ok=True)
    picked = [pool[i] for i in np.random.default_rng(H8_SEED).choice(len(pool), H8_URDFS, replace=False)]
    for p in picked:
        shutil.copy(p, out / f"urdf_{Path(p).name}")
    return sorted(Path(p).stem for p in picked)


def _synth(meshes: Path, dataset: Path, args: list) -> None:
    cmd = [sys.executable, "-m", "cli", "synth", str(dataset), "--meshes", str(meshes), *args, "--overwrite"]
    subprocess.run(cmd, check=True, cwd=Path(__file__).resolve().parents[1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[2] / "shared")
    ap.add_argument("--only", choices=("h7", "h8"))
    a = ap.parse_args(argv)
    if a.only in (None, "h7"):
        ids = h7_meshes(a.shared, a.out / "h7-meshes")
        print(f"h7 meshes: ycbv-mini objects {ids} + BBQ sauce")
        _synth(a.out / "h7-meshes", a.out / "h7-photo", H7_SYNTH)
    if a.only in (None, "h8"):
        print(f"h8 meshes: random_urdfs {h8_meshes(a.out / 'h8-meshes')}")
        _synth(a.out / "h8-meshes", a.out / "h8-clutter", H8_SYNTH)
    return 0


if __name__ == "__main__":
    sys.exit(main())
