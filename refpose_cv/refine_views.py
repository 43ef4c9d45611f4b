"""What the learned refiner's networks see, and its pose update (numpy; shared by training and runtime).

A refinement step crops the query around the reference's projection (the box of the object's bounding-box
corners projected at the current pose, enlarged like the classical refiner's crop), renders the reference
I_r, G_r there and hands both to the networks at ``size`` x ``size`` (default 64: CPU budget).

Image channels: ``local_normalize(gray)``, B, G, R, scaled to [-0.5, 0.5]. Geometry channels: G^pos
(:mod:`refpose_cv.posenc`, 30 channels) or the raw normalised coordinates (3, the ``no_pe`` ablation),
then a mask channel.

Pose update (DeepIM / MegaPose style, in the crop's camera ``K_c``): with the network output
(r6, vx, vy, vz), ``R_new = R(r6) @ R``; the projected object origin moves by (vx, vy) * size crop
pixels, and the depth becomes ``z * exp(vz)``. ``R(r6)`` is the Gram-Schmidt map of Zhou et al. (2019).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .crop import Crop, crop_image, make_crop
from .mesh import Mesh
from .photometric import local_normalize, to_gray
from .posenc import N_FREQ, geometry_posenc, normalize_coords
from .refine import projected_bbox
from .render import Renderer
from .templates import TEMPLATE_LIGHT

__all__ = ["NET_SIZE", "NET_ENLARGE", "View", "reference_crops", "image_channels", "geometry_channels",
           "render_reference", "query_image", "rotation_from_6d", "apply_delta", "delta_from_poses", "bbox_grid"]

#: Network crop side in pixels (paper: 256; 64 here so that training and inference fit the CPU budget).
NET_SIZE = 64
#: Crop side / projected box side (as the classical refiner's ``refine_enlarge``).
NET_ENLARGE = 1.25


@dataclass(frozen=True, eq=False)
class View:
    """A rendered reference in the network crop.

    rgb : (S, S, 3) uint8 BGR; geometry : (S, S, 3) float32 mm; mask : (S, S) bool.
    """

    rgb: np.ndarray
    geometry: np.ndarray
    mask: np.ndarray


def reference_crops(mesh: Mesh, cam_from_obj: np.ndarray, K: np.ndarray, *, size: int = NET_SIZE,
                    enlarge: float = NET_ENLARGE) -> tuple:
    """(crop at ``size``, the same crop at 2 x ``size``) around the object's projection at a pose."""
    box = projected_bbox(mesh, cam_from_obj, K)
    return make_crop(box, K, size=size, enlarge=enlarge), make_crop(box, K, size=2 * size, enlarge=enlarge)


def query_image(image_bgr: np.ndarray, crop2: Crop) -> np.ndarray:
    """(S, S, 3) uint8: the query cropped at twice the network size and area-downsampled (no aliasing)."""
    big = crop_image(image_bgr, crop2)
    s = crop2.size // 2
    return cv2.resize(big, (s, s), interpolation=cv2.INTER_AREA)


def render_reference(renderer: Renderer, mesh: Mesh, cam_from_obj: np.ndarray, crop: Crop) -> View:
    """Render I_r, G_r, mask at a pose in the network crop (template light, black background)."""
    out = renderer.render(mesh, cam_from_obj, crop.K, (crop.size, crop.size), light=TEMPLATE_LIGHT)
    return View(out.rgb, out.geometry.astype(np.float32), out.mask.astype(bool))


def image_channels(rgb: np.ndarray) -> np.ndarray:
    """(4, S, S) float32 in [-0.5, 0.5]: local_normalize(gray), B, G, R of an (S, S, 3) uint8 BGR crop."""
    x = np.dstack([local_normalize(to_gray(rgb)), rgb]).astype(np.float32) / 255.0 - 0.5
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def geometry_channels(geometry: np.ndarray, mask: np.ndarray, mesh_or_box, *, pe: bool = True,
                      n_freq: int = N_FREQ) -> np.ndarray:
    """(C + 1, S, S) float32: G^pos (C = 6 N_freq) or normalised coordinates (C = 3, ``pe=False``), then the mask.

    ``mesh_or_box`` is a Mesh or a (bbox_min, bbox_max) pair, mm.
    """
    lo, hi = (mesh_or_box.bbox_min, mesh_or_box.bbox_max) if isinstance(mesh_or_box, Mesh) else mesh_or_box
    m = np.asarray(mask, bool)
    if pe:
        g = geometry_posenc(geometry, m, lo, hi, n_freq)
    else:
        g = np.where(m[..., None], normalize_coords(geometry, lo, hi), np.float32(0.0))
    return np.ascontiguousarray(np.dstack([g, m.astype(np.float32)]).transpose(2, 0, 1)).astype(np.float32)


def rotation_from_6d(r6: np.ndarray) -> np.ndarray:
    """(3, 3) rotation from a 6D vector (two columns, Gram-Schmidt; Zhou et al. 2019)."""
    a, b = np.asarray(r6, np.float64)[:3], np.asarray(r6, np.float64)[3:6]
    x = a / max(np.linalg.norm(a), 1e-9)
    b = b - x * (x @ b)
    y = b / max(np.linalg.norm(b), 1e-9)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def apply_delta(cam_from_obj: np.ndarray, delta: np.ndarray, K_crop: np.ndarray, size: int) -> np.ndarray:
    """The pose after one network step ``delta`` (9,) = (r6, vx, vy, vz) in the crop camera ``K_crop``."""
    R, t = cam_from_obj[:3, :3], cam_from_obj[:3, 3]
    uvw = K_crop @ t
    u, v = uvw[:2] / uvw[2]
    z = t[2] * np.exp(float(np.clip(delta[8], -1.0, 1.0)))
    u1, v1 = u + float(delta[6]) * size, v + float(delta[7]) * size
    ray = np.linalg.solve(K_crop, np.array([u1, v1, 1.0]))
    out = np.eye(4)
    out[:3, :3] = rotation_from_6d(delta[:6]) @ R
    out[:3, 3] = ray * z
    return out


def delta_from_poses(ref_from: np.ndarray, target: np.ndarray, K_crop: np.ndarray, size: int) -> np.ndarray:
    """The (9,) step that :func:`apply_delta` needs to take ``ref_from`` to ``target`` (training targets, tests)."""
    R_d = target[:3, :3] @ ref_from[:3, :3].T
    p0, p1 = K_crop @ ref_from[:3, 3], K_crop @ target[:3, 3]
    uv0, uv1 = p0[:2] / p0[2], p1[:2] / p1[2]
    return np.concatenate([R_d[:, 0], R_d[:, 1], (uv1 - uv0) / size, [np.log(target[2, 3] / ref_from[2, 3])]])


def bbox_grid(bbox_min, bbox_max, n: int = 4) -> np.ndarray:
    """(n^3, 3) float32 mm: a regular grid over the object's bounding box (the DProST grid losses' points)."""
    lo, hi = np.asarray(bbox_min, np.float64), np.asarray(bbox_max, np.float64)
    s = np.linspace(0.0, 1.0, n)
    g = np.stack(np.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)
    return (lo + g * (hi - lo)).astype(np.float32)
