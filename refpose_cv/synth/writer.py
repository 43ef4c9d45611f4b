"""Writing datasets in the BOP layout (``docs/bop_datasets_format.md`` of the BOP toolkit).

::

    DATASET/
      camera.json                        cx, cy, fx, fy, width, height, depth_scale
      models/models_info.json            per obj_id: diameter, min_x/y/z, size_x/y/z[, symmetries_*]
      models/obj_{obj_id:06d}.ply        mm; vertex colours, or texture_u/v + "comment TextureFile"
      models/obj_{obj_id:06d}.png        the texture, for textured models
      {split}/{scene_id:06d}/
        scene_camera.json                per im_id: cam_K (row-major 9), depth_scale
        scene_gt.json                    per im_id: [{cam_R_m2c (row-major 9), cam_t_m2c (mm), obj_id}]
        scene_gt_info.json               per im_id: [{bbox_obj, bbox_visib, px_count_*, visib_fract}]
        rgb/{im_id:06d}.png              uint8 BGR (as cv2 writes it)
        depth/{im_id:06d}.png            uint16; depth mm = value * depth_scale; 0 = no surface
        mask/{im_id:06d}_{gt_id:06d}.png        full silhouette, 0 / 255
        mask_visib/{im_id:06d}_{gt_id:06d}.png  visible part, 0 / 255
      test_targets_bop19.json            [{scene_id, im_id, obj_id, inst_count}] (test splits only)

Boxes are ``[x, y, w, h]`` ints with ``w = x_max - x_min`` (the BOP toolkit's ``calc_2d_bbox``);
``[-1, -1, -1, -1]`` when the silhouette is empty. JSON files are written atomically.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from ..atomic import write_json_atomic
from ..errors import DatasetError, InputError
from ..mesh import Mesh
from .sources import SynthObject

__all__ = [
    "BopWriter",
    "write_ply",
    "models_info_entry",
    "symmetry_fields",
    "depth_to_png",
    "gt_info_entry",
]

_log = logging.getLogger(__name__)


def write_ply(path, mesh: Mesh, *, texture_file: Optional[str] = None) -> None:
    """Write a mesh as a binary little-endian PLY, BOP style.

    Parameters
    ----------
    path : str or os.PathLike
    mesh : Mesh
        Vertices in mm; normals are written; vertex colours as uchar RGB, or, when textured,
        per-vertex ``texture_u`` / ``texture_v`` (OpenGL convention, v up).
    texture_file : str, optional
        File name of the texture (beside the PLY) for the ``comment TextureFile`` header line;
        required when ``mesh`` is textured. The image itself is not written here.
    """
    textured = mesh.is_textured
    if textured and not texture_file:
        raise InputError("texture_file: a textured mesh needs the name of its texture image")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if textured:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    elif mesh.vertex_colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(mesh.vertices), dtype=fields)
    for k, name in enumerate("xyz"):
        vert[name] = mesh.vertices[:, k]
        vert["n" + name] = mesh.normals[:, k]
    if textured:
        vert["texture_u"], vert["texture_v"] = mesh.uv[:, 0], mesh.uv[:, 1]
    elif mesh.vertex_colors is not None:
        rgb = np.round(np.clip(mesh.vertex_colors, 0, 1) * 255).astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    faces = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = mesh.faces
    types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment created by refpose-cv synth (units: mm)"]
    if textured:
        header.append(f"comment TextureFile {texture_file}")
    header.append(f"element vertex {len(vert)}")
    header += [f"property {types[t]} {n}" for n, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vert.tobytes())
        f.write(faces.tobytes())


def models_info_entry(obj: SynthObject) -> dict:
    """The ``models_info.json`` record of one object (mm): diameter, 3D box, symmetries when declared."""
    m = obj.mesh
    lo, hi = m.bbox_min, m.bbox_max
    info = {"diameter": float(m.diameter)}
    for k, a in enumerate("xyz"):
        info[f"min_{a}"] = float(lo[k])
    for k, a in enumerate("xyz"):
        info[f"size_{a}"] = float(hi[k] - lo[k])
    info.update(symmetry_fields(obj.symmetries_discrete, obj.symmetries_continuous))
    return info


def symmetry_fields(discrete, continuous) -> dict:
    """The ``symmetries_discrete`` / ``symmetries_continuous`` entries of a ``models_info.json`` record, each only
    when non-empty: ``discrete`` a sequence of (4, 4) ``obj_from_obj_sym`` (t in mm), written row-major as 16
    numbers; ``continuous`` a sequence of :class:`~refpose_cv.bop.symmetry.ContinuousSymmetry`."""
    out: dict = {}
    if len(discrete):
        out["symmetries_discrete"] = [np.asarray(T, dtype=np.float64).reshape(16).tolist() for T in discrete]
    if len(continuous):
        out["symmetries_continuous"] = [{"axis": [float(x) for x in s.axis], "offset": [float(x) for x in s.offset]}
                                        for s in continuous]
    return out


def depth_to_png(depth_mm: np.ndarray, depth_scale: float) -> np.ndarray:
    """Quantise a depth map for a BOP depth png.

    Parameters
    ----------
    depth_mm : ndarray (H, W), float, mm; 0 where there is no surface.
    depth_scale : float
        mm per png unit.

    Returns
    -------
    ndarray (H, W), uint16: ``round(depth / depth_scale)``; values past 65535 become 0 (no measurement).
    """
    q = np.round(np.asarray(depth_mm, dtype=np.float64) / depth_scale)
    q[(q > 65535) | ~np.isfinite(q) | (q < 0)] = 0
    return q.astype(np.uint16)


def gt_info_entry(mask: np.ndarray, mask_visib: np.ndarray, bbox_obj, depth_png: np.ndarray) -> dict:
    """One ``scene_gt_info.json`` record.

    Parameters
    ----------
    mask, mask_visib : ndarray (H, W), bool; full and visible silhouette inside the image.
    bbox_obj : (x, y, w, h) ints, the whole silhouette (truncated part included).
    depth_png : ndarray (H, W), uint16; a pixel has a valid depth measurement where it is non-zero.
    """
    px_all = int(mask.sum())
    px_visib = int(mask_visib.sum())
    ys, xs = np.nonzero(mask_visib)
    bbox_visib = [-1, -1, -1, -1]
    if len(xs):
        bbox_visib = [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]
    return {
        "bbox_obj": [int(v) for v in bbox_obj],
        "bbox_visib": bbox_visib,
        "px_count_all": px_all,
        "px_count_valid": int(np.count_nonzero(depth_png[mask])),
        "px_count_visib": px_visib,
        "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
    }


class BopWriter:
    """Writes one BOP dataset folder, image by image (see the module docstring for the layout).

    Parameters
    ----------
    out_dir : str or os.PathLike
        Dataset folder; created if missing.
    split : str
        Split folder name (``test``, ``val``, ``train_pbr``...).
    depth_scale : float
        mm per unit of the depth pngs.
    overwrite : bool
        When ``out_dir`` already holds a dataset (``camera.json``, ``models/`` or the split folder),
        remove those and write anew; otherwise raise :class:`~refpose_cv.errors.DatasetError`.
    png_compression : int
        OpenCV PNG compression level 0-9 (1: fast, files a little larger).
    """

    def __init__(self, out_dir, *, split: str = "test", depth_scale: float = 0.1, overwrite: bool = False,
                 png_compression: int = 1):
        self.root = Path(out_dir)
        self.split = split
        self.depth_scale = float(depth_scale)
        if not self.depth_scale > 0:
            raise InputError(f"depth_scale: expected a positive number, got {depth_scale!r}")
        self._png = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        owned = [self.root / name for name in ("camera.json", "models", split, "test_targets_bop19.json")]
        existing = [p for p in owned if p.exists()]
        if existing and not overwrite:
            raise DatasetError(
                f"out_dir: {self.root} already holds a dataset ({existing[0].name}); choose another folder or overwrite"
            )
        for p in existing:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        self.root.mkdir(parents=True, exist_ok=True)
        self._scenes: dict = {}
        self._unwritten: set = set()  # scenes with images whose JSON files are not written yet
        self._targets: list = []

    # -- dataset-level files ---------------------------------------------------------------------------
    def write_models(self, objects: Sequence[SynthObject]) -> None:
        """``models/obj_{id:06d}.ply`` (+ ``.png`` texture) and ``models/models_info.json``; ids start at 1."""
        folder = self.root / "models"
        folder.mkdir(parents=True, exist_ok=True)
        info = {}
        for k, obj in enumerate(objects):
            obj_id = k + 1
            stem = f"obj_{obj_id:06d}"
            texture_file = None
            if obj.mesh.is_textured:
                texture_file = f"{stem}.png"
                cv2.imwrite(str(folder / texture_file), np.ascontiguousarray(obj.mesh.texture[..., ::-1]), self._png)
            write_ply(folder / f"{stem}.ply", obj.mesh, texture_file=texture_file)
            info[str(obj_id)] = models_info_entry(obj)
        write_json_atomic(folder / "models_info.json", info)

    def write_camera(self, K: np.ndarray, size: tuple) -> None:
        """``camera.json``: the nominal camera (``size`` = (height, width))."""
        K = np.asarray(K, dtype=np.float64)
        write_json_atomic(self.root / "camera.json", {
            "cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": self.depth_scale, "fx": float(K[0, 0]),
            "fy": float(K[1, 1]), "height": int(size[0]), "width": int(size[1]),
        })

    # -- images ----------------------------------------------------------------------------------------
    def _scene_dir(self, scene_id: int) -> Path:
        d = self.root / self.split / f"{scene_id:06d}"
        if scene_id not in self._scenes:
            for sub in ("rgb", "depth", "mask", "mask_visib"):
                (d / sub).mkdir(parents=True, exist_ok=True)
            self._scenes[scene_id] = {"scene_camera": {}, "scene_gt": {}, "scene_gt_info": {}}
        return d

    def _imwrite(self, path: Path, img: np.ndarray) -> None:
        if not cv2.imwrite(str(path), img, self._png):
            raise DatasetError(f"out_dir: could not write {path}")

    def add_image(self, scene_id: int, im_id: int, image) -> None:
        """Write the pngs of one :class:`~refpose_cv.synth.scene.SynthImage` and record its annotations."""
        d = self._scene_dir(scene_id)
        depth_png = depth_to_png(image.depth, self.depth_scale)
        if np.any((depth_png == 0) & (image.depth > 0)):
            _log.warning("scene %d image %d: depth beyond %.0f mm cannot be stored with depth_scale %g; written as 0",
                         scene_id, im_id, 65535 * self.depth_scale, self.depth_scale)
        self._imwrite(d / "rgb" / f"{im_id:06d}.png", image.rgb)
        self._imwrite(d / "depth" / f"{im_id:06d}.png", depth_png)
        gts, infos = [], []
        for gt_id, inst in enumerate(image.instances):
            self._imwrite(d / "mask" / f"{im_id:06d}_{gt_id:06d}.png", inst.mask.astype(np.uint8) * 255)
            self._imwrite(d / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", inst.mask_visib.astype(np.uint8) * 255)
            T = np.asarray(inst.cam_from_obj, dtype=np.float64)
            gts.append({"cam_R_m2c": T[:3, :3].reshape(9).tolist(), "cam_t_m2c": T[:3, 3].tolist(),
                        "obj_id": int(inst.obj_id)})
            infos.append(gt_info_entry(inst.mask, inst.mask_visib, inst.bbox_obj, depth_png))
        rec = self._scenes[scene_id]
        key = str(int(im_id))
        rec["scene_camera"][key] = {"cam_K": np.asarray(image.K, dtype=np.float64).reshape(9).tolist(),
                                    "depth_scale": self.depth_scale}
        rec["scene_gt"][key] = gts
        rec["scene_gt_info"][key] = infos
        self._unwritten.add(scene_id)
        # Visibilities are kept so that finish() can apply the target threshold.
        visib = [(int(inst.obj_id), info["visib_fract"]) for inst, info in zip(image.instances, infos)]
        self._targets.append((int(scene_id), int(im_id), visib))

    def finish_scene(self, scene_id: int) -> None:
        """Write the three JSON files of a scene (call again after adding more images to rewrite them)."""
        d = self._scene_dir(scene_id)
        for name, content in self._scenes[scene_id].items():
            write_json_atomic(d / f"{name}.json", content)
        self._unwritten.discard(scene_id)

    def finish(self, *, min_visib_fract: float = 0.1) -> int:
        """Write the JSON files of scenes not finished yet and, for test splits, ``test_targets_bop19.json``.

        Returns
        -------
        int
            Number of target instances (visible fraction at least ``min_visib_fract``).
        """
        for scene_id in sorted(self._unwritten):
            self.finish_scene(scene_id)
        targets = []
        for scene_id, im_id, insts in sorted(self._targets):
            counts: dict = {}
            for obj_id, visib in insts:
                if visib >= min_visib_fract:
                    counts[obj_id] = counts.get(obj_id, 0) + 1
            targets += [{"im_id": im_id, "inst_count": c, "obj_id": o, "scene_id": scene_id}
                        for o, c in sorted(counts.items())]
        if self.split == "test" or self.split.startswith("test_"):
            write_json_atomic(self.root / "test_targets_bop19.json", targets)
        return int(sum(t["inst_count"] for t in targets))
