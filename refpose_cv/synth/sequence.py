"""Synthetic image sequences: one BOP scene whose frames follow smooth camera and object motion.

The world frame is the scene's: its origin is the centre of the objects' arrangement, z up. At frame
``i`` (time in frames):

* the camera orbits the origin (azimuth advancing ``orbit_deg_per_frame`` plus a sinusoid of
  ``wobble_deg``), at an elevation and distance that swing sinusoidally, always looking at the origin;
* every object spins slowly about its own random axis (``spin_deg_per_frame``) and sways along a
  random direction (``sway_fraction`` of its diameter, sinusoidal);
* the background is a photograph or texture panned with the camera's yaw and pitch (a plane at
  infinity);
* motion blur is the real thing: each frame averages ``blur_samples`` renders spread over the exposure
  (``exposure`` of the frame interval), so the blur follows each object's own image motion.

The ground truth (poses, masks, depth) is that of the frame's centre time. ``cam_from_obj =
cam_from_world @ world_from_obj``; all in mm.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import cv2
import numpy as np

from ..errors import InputError, InputTypeError
from ..geometry import look_at_cam_from_obj, make_pose
from ..render import Renderer, renderer_or_own
from .backgrounds import load_photos, random_background
from .scene import SynthImage, SynthInstance, SynthSummary, _as_objects, _bbox_obj, _composite, sample_light
from .writer import BopWriter

__all__ = ["SequenceConfig", "SequenceTrajectory", "sample_trajectory", "render_sequence_frame", "generate_sequence"]

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SequenceConfig:
    """How a synthetic sequence is laid out, moved and rendered."""

    n_images: int = 300
    """Frames of the scene."""
    width: int = 640
    """Image width, pixels."""
    height: int = 480
    """Image height, pixels."""
    focal: float = 600.0
    """Focal length, pixels (one K for the whole sequence, principal point at the image centre)."""
    size_fraction: float = 0.3
    """Projected diameter of the largest object at the mean camera distance, fraction of the image height."""
    orbit_deg_per_frame: float = 0.4
    """Steady azimuth advance of the camera about the world z axis, degrees per frame."""
    wobble_deg: float = 10.0
    """Amplitude of the sinusoidal part of the azimuth and of the elevation swing, degrees."""
    period_frames: float = 120.0
    """Period of the sinusoidal motions, frames."""
    elevation_deg: float = 30.0
    """Mean camera elevation above the world xy plane, degrees."""
    distance_swing: float = 0.12
    """Relative swing of the camera distance (sinusoidal)."""
    spin_deg_per_frame: float = 0.5
    """Rotation of each object about its own axis, degrees per frame."""
    sway_fraction: float = 0.15
    """Amplitude of each object's translation sway, fraction of its diameter."""
    exposure: float = 0.5
    """Exposure time as a fraction of the frame interval (0: no motion blur)."""
    blur_samples: int = 5
    """Renders averaged over the exposure for motion blur (1: none)."""
    noise_sigma: float = 2.0
    """Gaussian sensor noise, grey levels."""
    photo_background_prob: float = 0.6
    """Probability of a photograph (else a procedural texture) as the background."""
    depth_scale: float = 0.1
    """BOP depth_scale, mm per depth png unit."""

    def __post_init__(self):
        for name in ("n_images", "width", "height", "blur_samples"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"{name}: expected a positive integer, got {v!r}")
        if self.width < 16 or self.height < 16:
            raise InputError(f"width/height: expected at least 16 pixels, got {self.width}x{self.height}")
        if not self.focal > 0 or not 0 < self.size_fraction <= 1.0 or not self.period_frames > 0:
            raise InputError("focal, size_fraction (0..1] and period_frames: expected positive values")
        if not 0.0 <= self.exposure <= 1.0 or not 0.0 <= self.photo_background_prob <= 1.0:
            raise InputError("exposure / photo_background_prob: expected values in [0, 1]")
        if not 0.0 <= self.distance_swing < 0.5 or self.noise_sigma < 0 or self.sway_fraction < 0:
            raise InputError("distance_swing (0..0.5), noise_sigma and sway_fraction: expected >= 0")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera of every frame."""
        return np.array([[self.focal, 0.0, (self.width - 1) / 2.0], [0.0, self.focal, (self.height - 1) / 2.0],
                         [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class SequenceTrajectory:
    """The random constants of a sequence's motion (everything else is a smooth function of time).

    distance : float, mm, mean camera distance to the world origin.
    azimuth0, phase : float, radians.
    centers : (n, 3) float64 mm, each object's mean position in the world.
    rotations0 : (n, 3, 3) float64, each object's ``world_from_obj`` rotation at time 0.
    spin_axes, sway_dirs : (n, 3) float64 unit vectors.
    diameters : (n,) float64 mm.
    """

    distance: float
    azimuth0: float
    phase: float
    centers: np.ndarray
    rotations0: np.ndarray
    spin_axes: np.ndarray
    sway_dirs: np.ndarray
    diameters: np.ndarray


def _unit(rng, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def sample_trajectory(diameters: Sequence[float], config: SequenceConfig, rng) -> SequenceTrajectory:
    """Random constants of the motion of objects with these ``diameters`` (mm): positions on a ring around
    the world origin (one object: at it), random initial rotations, spin axes and sway directions."""
    from .scene import random_rotation

    rng = np.random.default_rng(rng)
    d = np.asarray(diameters, dtype=np.float64)
    n = len(d)
    radius = 0.0 if n == 1 else 0.75 * float(d.max()) / np.sin(np.pi / n) if n > 2 else 0.75 * float(d.max())
    angles = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n) / n
    centers = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(n)], 1)
    # The largest object spans size_fraction of the height, unless the whole arrangement would then not fit.
    span = float(d.max()) + 2.0 * radius
    distance = config.focal * max(float(d.max()) / (config.size_fraction * config.height),
                                  span / (0.8 * min(config.height, config.width)))
    return SequenceTrajectory(distance=float(distance), azimuth0=float(rng.uniform(0, 2 * np.pi)),
                              phase=float(rng.uniform(0, 2 * np.pi)), centers=centers,
                              rotations0=np.stack([random_rotation(rng) for _ in range(n)]),
                              spin_axes=_unit(rng, n), sway_dirs=_unit(rng, n), diameters=d)


def _camera_angles(t: float, tr: SequenceTrajectory, config: SequenceConfig) -> tuple:
    """(azimuth, elevation) radians and distance mm of the camera at time ``t`` (frames)."""
    w = 2.0 * np.pi * t / config.period_frames
    az = tr.azimuth0 + np.radians(config.orbit_deg_per_frame * t + config.wobble_deg * np.sin(w))
    el = np.radians(config.elevation_deg + config.wobble_deg * np.sin(0.7 * w + tr.phase))
    dist = tr.distance * (1.0 + config.distance_swing * np.sin(0.5 * w + 2.0 * tr.phase))
    return az, el, dist


def cam_from_world(t: float, tr: SequenceTrajectory, config: SequenceConfig) -> np.ndarray:
    """(4, 4) float64 mm: the camera at time ``t`` (frames), looking at the world origin, z up."""
    az, el, dist = _camera_angles(t, tr, config)
    pos = dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    R = look_at_cam_from_obj(pos)
    return make_pose(R, -R @ pos)


def world_from_obj(t: float, k: int, tr: SequenceTrajectory, config: SequenceConfig) -> np.ndarray:
    """(4, 4) float64 mm: object ``k`` at time ``t`` (frames)."""
    spin, _ = cv2.Rodrigues(tr.spin_axes[k] * np.radians(config.spin_deg_per_frame * t))
    w = 2.0 * np.pi * t / config.period_frames
    sway = config.sway_fraction * tr.diameters[k] * np.sin(1.3 * w + k) * tr.sway_dirs[k]
    return make_pose(spin @ tr.rotations0[k], tr.centers[k] + sway)


def _panned(background: np.ndarray, t: float, tr: SequenceTrajectory, config: SequenceConfig) -> np.ndarray:
    """The (H, W, 3) window of the padded ``background`` the camera sees at ``t`` (a plane at infinity)."""
    H, W = config.height, config.width
    pad_y, pad_x = (background.shape[0] - H) // 2, (background.shape[1] - W) // 2
    az, el, _ = _camera_angles(t, tr, config)
    az0, el0, _ = _camera_angles(0.0, tr, config)
    dx = np.clip(config.focal * (az - az0) * np.cos(el), -pad_x, pad_x)
    dy = np.clip(config.focal * (el - el0), -pad_y, pad_y)
    A = np.array([[1.0, 0.0, pad_x + dx], [0.0, 1.0, pad_y - dy]])
    return cv2.warpAffine(background, A, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


def _composite_at(renderer, meshes, t, tr, config, background, light, *, color=True) -> tuple:
    """Render and composite all objects at time ``t``: (rgb, depth, label, layers, poses)."""
    cam = cam_from_world(t, tr, config)
    poses = [cam @ world_from_obj(t, k, tr, config) for k in range(len(meshes))]
    layers = [renderer.render(m, T, config.K, (config.height, config.width), light=light) for m, T in zip(meshes, poses)]
    rgb, depth, label = _composite(layers, _panned(background, t, tr, config), True)
    return rgb, depth, label, layers, poses


def render_sequence_frame(renderer: Renderer, meshes: Sequence, i: int, tr: SequenceTrajectory,
                          config: SequenceConfig, background: np.ndarray, light, rng) -> SynthImage:
    """Frame ``i``: the exposure-averaged image (motion blur) with the ground truth of its centre time.

    ``background`` is (H + 2 pad, W + 2 pad, 3) uint8 BGR, panned with the camera; ``meshes[k]`` has
    ``obj_id`` k + 1.
    """
    rgb, depth, label, layers, poses = _composite_at(renderer, meshes, float(i), tr, config, background, light)
    n = int(config.blur_samples)
    if n > 1 and config.exposure > 0:
        acc = np.zeros(rgb.shape, np.float32)
        for s in (np.arange(n) / (n - 1) - 0.5) * config.exposure:
            acc += _composite_at(renderer, meshes, i + float(s), tr, config, background, light)[0]
        rgb = acc / n
    if config.noise_sigma > 0:
        rgb = rgb + rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(config.noise_sigma)
    rgb = np.clip(np.asarray(rgb, np.float32) + 0.5, 0, 255).astype(np.uint8)
    size = (config.height, config.width)
    instances = tuple(
        SynthInstance(obj_id=k + 1, cam_from_obj=T, mask=layers[k].mask, mask_visib=label == k,
                      bbox_obj=_bbox_obj(renderer, meshes[k], T, config.K, size, layers[k].mask))
        for k, T in enumerate(poses))
    return SynthImage(rgb=rgb, depth=depth, K=config.K, instances=instances)


def generate_sequence(out_dir, objects, config: SequenceConfig = SequenceConfig(), rng=None, *,
                      renderer: Optional[Renderer] = None, overwrite: bool = False,
                      on_image: Optional[Callable[[int, int], None]] = None) -> SynthSummary:
    """Write one BOP scene (``test/000000``) of ``config.n_images`` frames of every object in smooth motion.

    Parameters
    ----------
    out_dir : dataset folder (created); the BOP layout of :class:`~refpose_cv.synth.writer.BopWriter`.
    objects : sequence of SynthObject or Mesh; ``objects[k]`` is ``obj_id`` k + 1, all in every frame.
    config : SequenceConfig.
    rng : numpy.random.Generator or seed (the same seed gives identical files).
    renderer : reused if given, else one is made and closed.
    overwrite : replace a dataset already in ``out_dir``.
    on_image : callable(done, total) after each frame.

    Returns
    -------
    SynthSummary
    """
    t0 = time.perf_counter()
    objects = _as_objects(objects)
    if not isinstance(config, SequenceConfig):
        raise InputTypeError(f"config: expected a SequenceConfig, got {type(config).__name__}")
    traj_rng, scene_rng, noise_rng = np.random.default_rng(rng).spawn(3)
    meshes = [o.mesh for o in objects]
    tr = sample_trajectory([m.diameter for m in meshes], config, traj_rng)
    writer = BopWriter(out_dir, split="test", depth_scale=config.depth_scale, overwrite=overwrite)
    writer.write_models(objects)
    writer.write_camera(config.K, (config.height, config.width))
    photos = load_photos() if config.photo_background_prob > 0 else []
    pad = int(np.ceil(config.focal * np.radians(2.0 * config.wobble_deg + 5.0)))
    background = random_background((config.height + 2 * pad, config.width + 2 * pad), scene_rng, photos=photos,
                                   photo_prob=config.photo_background_prob)
    from .scene import SynthConfig

    light = sample_light(SynthConfig(), scene_rng)
    n_instances = 0
    with renderer_or_own(renderer) as r:
        for i in range(config.n_images):
            image = render_sequence_frame(r, meshes, i, tr, config, background, light, noise_rng)
            writer.add_image(0, i, image)
            n_instances += len(image.instances)
            if on_image is not None:
                on_image(i + 1, config.n_images)
        writer.finish_scene(0)
        n_targets = writer.finish()
    seconds = time.perf_counter() - t0
    _log.info("synth sequence: %d frames of %d objects in %s (%.1f s)", config.n_images, len(objects), writer.root,
              seconds)
    return SynthSummary(out_dir=str(writer.root), n_objects=len(objects), n_images=config.n_images,
                        n_instances=n_instances, n_targets=n_targets, seconds=seconds)
