"""Sampling and rendering of synthetic scenes: objects at random poses over a background.

One image: a camera ``K``, a directional light, ``objects_per_image`` objects at poses with
rotations uniform on SO(3) and distances that make each object ``size_fraction`` of the
image height, their centres clustered so that they overlap; optional distractor objects
(not annotated) placed in front of them; a photo or procedural background; then sensor
effects (colour/gamma jitter, occasional Gaussian or motion blur, Gaussian noise).

Occlusion is exact: every object is rendered on its own (depth and mask) and the scene is
composited by per-pixel minimum depth, so ``mask_visib`` is the object's mask where its depth
is the scene's depth.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import cv2
import numpy as np

from ..errors import InputError, InputTypeError
from ..geometry import make_pose, project_points
from ..mesh import Mesh
from ..render import Light, Renderer, renderer_or_own
from .backgrounds import load_photos, random_background
from .procedural import procedural_objects
from .sources import SynthObject, prepare_mesh
from .writer import BopWriter

__all__ = [
    "SynthConfig",
    "SynthInstance",
    "SynthImage",
    "SynthSummary",
    "random_rotation",
    "sample_camera",
    "sample_light",
    "apply_sensor_effects",
    "render_image",
    "generate_dataset",
]

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SynthConfig:
    """How a synthetic dataset is sampled and rendered."""

    width: int = 640
    """Image width, pixels."""
    height: int = 480
    """Image height, pixels."""
    n_scenes: int = 1
    """Scene folders ``{split}/{scene:06d}`` to write."""
    images_per_scene: int = 25
    """Images per scene folder."""
    objects_per_image: int = 3
    """Annotated objects per image (drawn without repetition while the object set allows)."""
    distractors: int = 0
    """Unannotated procedural shapes per image, placed mostly in front of the objects."""
    split: str = "test"
    """Split folder name (BOP: ``test``, ``val``, ``train_pbr``, ...)."""
    focal_range: tuple = (500.0, 700.0)
    """Focal length range, pixels; ``fx`` is drawn uniformly, ``fy`` within 0.5 % of it."""
    focal_per_image: bool = True
    """Draw ``K`` for every image (True) or once for the whole dataset (False)."""
    principal_jitter: float = 0.02
    """Principal point offset from the image centre, fraction of the width / height (uniform, +-)."""
    size_fraction: tuple = (0.15, 0.45)
    """Projected object diameter as a fraction of the image height (uniform)."""
    cluster_spread: float = 0.22
    """Standard deviation of object centres around a random image point, fraction of the height
    (smaller: more overlap)."""
    distractor_size_fraction: tuple = (0.08, 0.25)
    """Projected diameter of distractors, fraction of the image height."""
    occluder_prob: float = 0.7
    """Probability that a distractor is placed in front of an annotated object."""
    photo_background_prob: float = 0.6
    """Probability of a photograph (else a procedural texture) as background."""
    ambient_range: tuple = (0.2, 0.6)
    """Ambient light intensity range."""
    diffuse_range: tuple = (0.3, 0.8)
    """Diffuse light intensity range."""
    specular_range: tuple = (0.0, 0.3)
    """Specular light intensity range."""
    noise_sigma: tuple = (0.0, 5.0)
    """Gaussian sensor noise standard deviation range, grey levels (0-255)."""
    blur_prob: float = 0.3
    """Probability of a blur (half Gaussian, half motion)."""
    blur_sigma: tuple = (0.4, 1.3)
    """Gaussian blur sigma range, pixels."""
    motion_blur_length: tuple = (3, 9)
    """Motion blur kernel length range, pixels."""
    gamma_range: tuple = (0.8, 1.25)
    """Gamma applied to the image, range."""
    color_jitter: float = 0.06
    """Per-channel gain / brightness / contrast jitter of the final image (relative)."""
    antialias: bool = True
    """Soften object silhouettes (3x3 mean on boundary pixels) like a real lens would."""
    depth_scale: float = 0.1
    """BOP ``depth_scale``: depth png value times this is depth in mm (0.1: up to 6553.5 mm)."""
    min_visib_fract: float = 0.1
    """Instances at least this visible are listed in ``test_targets_bop19.json``."""

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 16:
                raise InputError(f"{name}: expected an integer of at least 16 pixels, got {v!r}")
        for name in ("n_scenes", "images_per_scene", "objects_per_image"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"{name}: expected a positive integer, got {v!r}")
        if not isinstance(self.distractors, (int, np.integer)) or self.distractors < 0:
            raise InputError(f"distractors: expected a non-negative integer, got {self.distractors!r}")
        if not self.split or any(c in self.split for c in "/\\") or self.split in (".", ".."):
            raise InputError(f"split: expected a folder name such as 'test', got {self.split!r}")
        for name in ("focal_range", "size_fraction", "distractor_size_fraction", "blur_sigma", "gamma_range",
                     "motion_blur_length"):
            lo, hi = _pair(getattr(self, name), name)
            if not 0 < lo <= hi:
                raise InputError(f"{name}: expected 0 < min <= max, got ({lo:g}, {hi:g})")
            if name.endswith("size_fraction") and hi > 1.0:
                raise InputError(f"{name}: objects larger than the image height are not supported, got max {hi:g}")
        for name in ("ambient_range", "diffuse_range", "specular_range", "noise_sigma"):
            lo, hi = _pair(getattr(self, name), name)
            if not 0 <= lo <= hi:
                raise InputError(f"{name}: expected 0 <= min <= max, got ({lo:g}, {hi:g})")
        for name in ("occluder_prob", "photo_background_prob", "blur_prob", "min_visib_fract"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise InputError(f"{name}: expected a probability in [0, 1], got {v!r}")
        if not self.depth_scale > 0:
            raise InputError(f"depth_scale: expected a positive number of mm per unit, got {self.depth_scale!r}")

    @property
    def size(self) -> tuple:
        """(height, width), pixels."""
        return (int(self.height), int(self.width))


def _pair(value, name: str) -> tuple:
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"{name}: expected a (min, max) pair, got {value!r}") from exc
    return lo, hi


@dataclass(frozen=True, eq=False)
class SynthInstance:
    """One annotated object instance of an image."""

    obj_id: int
    """BOP object id (1-based position in the object list)."""
    cam_from_obj: np.ndarray
    """(4, 4) float64, mm."""
    mask: np.ndarray
    """(H, W) bool, the full silhouette inside the image."""
    mask_visib: np.ndarray
    """(H, W) bool, the visible part: ``mask`` where the object is the nearest surface."""
    bbox_obj: tuple
    """(x, y, w, h) int of the whole silhouette, truncated part included (BOP: w = x_max - x_min),
    or (-1, -1, -1, -1) when it is empty."""


@dataclass(frozen=True, eq=False)
class SynthImage:
    """One rendered image with its annotations."""

    rgb: np.ndarray
    """(H, W, 3) uint8 BGR."""
    depth: np.ndarray
    """(H, W) float32 mm, camera z of the nearest surface (objects and distractors), 0 where none."""
    K: np.ndarray
    """(3, 3) float64."""
    instances: tuple
    """:class:`SynthInstance` s, in ``scene_gt.json`` order."""


@dataclass(frozen=True)
class SynthSummary:
    """What :func:`generate_dataset` wrote."""

    out_dir: str
    """Dataset folder."""
    n_objects: int
    """Objects written to ``models/``."""
    n_images: int
    """Images written."""
    n_instances: int
    """Annotated instances over all images."""
    n_targets: int
    """Instances at least ``min_visib_fract`` visible."""
    seconds: float
    """Wall time of the whole run, s."""


# -- sampling ---------------------------------------------------------------------------------------


def random_rotation(rng) -> np.ndarray:
    """A rotation uniform on SO(3) (normalised Gaussian quaternion), (3, 3) float64."""
    rng = np.random.default_rng(rng)
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def sample_camera(config: SynthConfig, rng) -> np.ndarray:
    """A pinhole ``K`` (3, 3) float64: square-ish pixels, principal point near the image centre."""
    rng = np.random.default_rng(rng)
    H, W = config.size
    fx = rng.uniform(*config.focal_range)
    fy = fx * (1.0 + rng.uniform(-0.005, 0.005))
    j = config.principal_jitter
    cx = (W - 1) / 2.0 + rng.uniform(-j, j) * W
    cy = (H - 1) / 2.0 + rng.uniform(-j, j) * H
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def sample_light(config: SynthConfig, rng) -> Light:
    """A directional light coming from the camera's side of the scene, with random intensities."""
    rng = np.random.default_rng(rng)
    d = np.array([rng.normal() * 0.6, rng.normal() * 0.6, 1.0])  # travels away from the camera
    ambient = float(rng.uniform(*config.ambient_range))
    diffuse = float(rng.uniform(*config.diffuse_range))
    specular = float(rng.uniform(*config.specular_range))
    return Light(direction_cam=tuple((d / np.linalg.norm(d)).tolist()), ambient=ambient, diffuse=diffuse,
                 specular=specular)


def _pose_at_pixel(R: np.ndarray, uv: np.ndarray, z: float, K: np.ndarray) -> np.ndarray:
    """``cam_from_obj`` with rotation ``R`` whose origin projects to pixel ``uv`` (2,) at depth ``z`` mm."""
    ray = np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    return make_pose(R, ray * (z / ray[2]))


def _sample_object_poses(meshes: Sequence[Mesh], K: np.ndarray, config: SynthConfig, rng) -> list:
    """Poses of the annotated objects: uniform rotations, centres clustered around one image point."""
    H, W = config.size
    center = np.array([rng.uniform(0.3, 0.7) * W, rng.uniform(0.3, 0.7) * H])
    poses = []
    for mesh in meshes:
        frac = rng.uniform(*config.size_fraction)
        z = K[1, 1] * mesh.diameter / (frac * H)
        # Keep the centre far enough inside that most of the object is in the image.
        margin = np.minimum(0.3 * frac * H, [0.45 * W, 0.45 * H])
        uv = center + rng.normal(size=2) * config.cluster_spread * H
        uv = np.clip(uv, margin, [W - 1 - margin[0], H - 1 - margin[1]])
        poses.append(_pose_at_pixel(random_rotation(rng), uv, z, K))
    return poses


def _sample_distractor_pose(mesh: Mesh, targets: Sequence[tuple], K: np.ndarray, config: SynthConfig,
                            rng) -> np.ndarray:
    """A distractor pose, in front of one of ``targets`` ((pose, diameter) pairs) when possible."""
    H, W = config.size
    frac = rng.uniform(*config.distractor_size_fraction)
    z = K[1, 1] * mesh.diameter / (frac * H)
    behind = [(T, d) for T, d in targets if T[2, 3] - 0.5 * d > z + 0.5 * mesh.diameter]
    if behind and rng.random() < config.occluder_prob:
        T, d = behind[int(rng.integers(len(behind)))]
        c = project_points(np.zeros((1, 3)), T, K)[0]
        spread = 0.3 * K[1, 1] * d / T[2, 3]  # a fraction of the target's projected size
        uv = c + rng.normal(size=2) * spread
    else:
        uv = np.array([rng.uniform(0, W - 1), rng.uniform(0, H - 1)])
    return _pose_at_pixel(random_rotation(rng), uv, z, K)


# -- rendering and compositing -----------------------------------------------------------------------


def _touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _bbox_of(mask: np.ndarray, dx: int = 0, dy: int = 0) -> tuple:
    """BOP box (x, y, w, h) of a mask, w = x_max - x_min (as the BOP toolkit's calc_2d_bbox); -1s when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return (-1, -1, -1, -1)
    x0, y0 = int(xs.min()) + dx, int(ys.min()) + dy
    return (x0, y0, int(xs.max()) + dx - x0, int(ys.max()) + dy - y0)


def _bbox_obj(renderer: Renderer, mesh: Mesh, pose: np.ndarray, K: np.ndarray, size: tuple, mask: np.ndarray) -> tuple:
    """Box of the whole silhouette; a silhouette cut by the image border is re-rendered on a larger canvas."""
    if not _touches_border(mask):
        return _bbox_of(mask)
    H, W = size
    pad = max(H, W) // 2
    K_ext = K.copy()
    K_ext[0, 2] += pad
    K_ext[1, 2] += pad
    big = renderer.render(mesh, pose, K_ext, (H + 2 * pad, W + 2 * pad), color=False).mask
    if not _touches_border(big):
        return _bbox_of(big, -pad, -pad)
    # Still cut (the object reaches far out of view): the projected vertices bound the silhouette.
    uv = project_points(mesh.vertices, pose, K)
    x0, y0 = np.floor(uv.min(axis=0)).astype(int)
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int)
    return (int(x0), int(y0), int(x1 - x0), int(y1 - y0))


def _composite(layers: Sequence, background: np.ndarray, antialias: bool) -> tuple:
    """Per-pixel nearest layer: (rgb (H, W, 3) uint8, depth (H, W) float32 mm, label (H, W) int, -1 = background)."""
    depth = np.full(background.shape[:2], np.inf, np.float32)
    label = np.full(background.shape[:2], -1, np.int32)
    rgb = background.copy()
    for i, L in enumerate(layers):
        # Strictly nearer wins, so that ties go to the earlier layer (each pixel has one owner).
        nearer = L.mask & (L.depth < depth)
        depth[nearer] = L.depth[nearer]
        label[nearer] = i
        rgb[nearer] = L.rgb[nearer]
    depth[label < 0] = 0.0
    if antialias:
        # Rasterised silhouettes are hard-edged; blend boundary pixels with their neighbours.
        edge = np.zeros(label.shape, bool)
        dx = label[:, 1:] != label[:, :-1]
        dy = label[1:] != label[:-1]
        edge[:, 1:] |= dx
        edge[:, :-1] |= dx
        edge[1:] |= dy
        edge[:-1] |= dy
        rgb[edge] = cv2.blur(rgb, (3, 3))[edge]
    return rgb, depth, label


def apply_sensor_effects(rgb: np.ndarray, config: SynthConfig, rng) -> np.ndarray:
    """Colour and gamma jitter, occasional Gaussian or motion blur, then Gaussian noise.

    Parameters
    ----------
    rgb : ndarray (H, W, 3), uint8 BGR.
    config : SynthConfig
        ``color_jitter``, ``gamma_range``, ``blur_prob``, ``blur_sigma``, ``motion_blur_length``, ``noise_sigma``.
    rng : numpy.random.Generator or seed.

    Returns
    -------
    ndarray (H, W, 3), uint8 BGR.
    """
    rng = np.random.default_rng(rng)
    s = config.color_jitter
    gain = 1.0 + rng.uniform(-s, s, size=3)
    offset = rng.uniform(-s, s) * 0.5
    gamma = rng.uniform(*config.gamma_range)
    # Gain, offset and gamma act on each channel alone: one lookup table does all three.
    levels = np.arange(256.0)[:, None] / 255.0
    lut = np.clip(levels * gain + offset, 0.0, 1.0) ** gamma * 255.0 + 0.5
    img = cv2.LUT(np.ascontiguousarray(rgb), lut.astype(np.uint8).reshape(256, 1, 3))
    if rng.random() < config.blur_prob:
        if rng.random() < 0.5:
            img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(*config.blur_sigma)))
        else:
            img = cv2.filter2D(img, -1, _motion_kernel(rng, config.motion_blur_length), borderType=cv2.BORDER_REFLECT)
    sigma = rng.uniform(*config.noise_sigma)
    if sigma > 0:
        x = rng.standard_normal(img.shape, dtype=np.float32)
        x *= np.float32(sigma)
        x += img
        x += np.float32(0.5)
        img = np.clip(x, 0.0, 255.0).astype(np.uint8)
    return img


def _motion_kernel(rng, length_range: tuple) -> np.ndarray:
    """A normalised line kernel of random length (odd, pixels) and direction, float32."""
    n = int(rng.integers(int(length_range[0]), int(length_range[1]) + 1)) | 1
    k = np.zeros((n, n), np.float32)
    a = rng.uniform(0, np.pi)
    c = (n - 1) / 2.0
    d = np.array([np.cos(a), np.sin(a)]) * c
    cv2.line(k, (int(round(c - d[0])), int(round(c - d[1]))), (int(round(c + d[0])), int(round(c + d[1]))), 1.0, 1,
             cv2.LINE_AA)
    return k / max(float(k.sum()), 1e-6)


def render_image(
    renderer: Renderer,
    objects: Sequence[SynthObject],
    config: SynthConfig,
    rng,
    *,
    K: Optional[np.ndarray] = None,
    distractors: Sequence[SynthObject] = (),
    photos: Sequence[np.ndarray] = (),
) -> SynthImage:
    """Sample and render one image.

    Parameters
    ----------
    renderer : Renderer
        Reused for every image of a run.
    objects : sequence of SynthObject
        The object set; ``obj_id`` of ``objects[i]`` is ``i + 1``.
    config : SynthConfig
    rng : numpy.random.Generator or seed.
    K : ndarray (3, 3), optional
        Camera; drawn with :func:`sample_camera` by default.
    distractors : sequence of SynthObject
        Pool the ``config.distractors`` unannotated occluders are drawn from.
    photos : sequence of ndarray (h, w, 3), uint8 BGR
        Background photographs (procedural backgrounds only when empty).

    Returns
    -------
    SynthImage
    """
    rng = np.random.default_rng(rng)
    if not objects:
        raise InputError("objects: expected at least one SynthObject, got none")
    H, W = config.size
    K = sample_camera(config, rng) if K is None else np.asarray(K, dtype=np.float64)
    light = sample_light(config, rng)
    n = config.objects_per_image
    ids = rng.choice(len(objects), size=n, replace=n > len(objects))
    poses = _sample_object_poses([objects[i].mesh for i in ids], K, config, rng)
    items = [(objects[i].mesh, T) for i, T in zip(ids, poses)]
    if distractors and config.distractors:
        targets = [(T, objects[i].mesh.diameter) for i, T in zip(ids, poses)]
        for _ in range(config.distractors):
            mesh = distractors[int(rng.integers(len(distractors)))].mesh
            items.append((mesh, _sample_distractor_pose(mesh, targets, K, config, rng)))
    background = random_background((H, W), rng, photos=photos, photo_prob=config.photo_background_prob)

    layers = [renderer.render(mesh, T, K, (H, W), light=light) for mesh, T in items]
    rgb, depth, label = _composite(layers, background, config.antialias)
    rgb = apply_sensor_effects(rgb, config, rng)
    instances = []
    for k, (i, T) in enumerate(zip(ids, poses)):
        mask = layers[k].mask
        bbox = _bbox_obj(renderer, objects[i].mesh, T, K, (H, W), mask)
        instances.append(SynthInstance(obj_id=int(i) + 1, cam_from_obj=T, mask=mask, mask_visib=label == k,
                                       bbox_obj=bbox))
    return SynthImage(rgb=rgb, depth=depth, K=K, instances=tuple(instances))


# -- the whole dataset -------------------------------------------------------------------------------


def _as_objects(objects) -> list:
    """Accept SynthObject s or bare Mesh es (wrapped, no symmetries, colours quantised as a PLY stores them)."""
    if isinstance(objects, (SynthObject, Mesh)):
        objects = [objects]
    out = []
    for k, o in enumerate(objects):
        if isinstance(o, Mesh):
            o = SynthObject(mesh=prepare_mesh(o, recenter=False), source=o.name)
        if not isinstance(o, SynthObject):
            raise InputTypeError(f"objects[{k}]: expected a SynthObject or Mesh, got {type(o).__name__}")
        out.append(o)
    if not out:
        raise InputError("objects: expected at least one object (mesh files, pybullet meshes or procedural shapes)")
    return out


def generate_dataset(
    out_dir,
    objects,
    config: SynthConfig = SynthConfig(),
    rng=None,
    *,
    renderer: Optional[Renderer] = None,
    distractor_objects: Optional[Sequence[SynthObject]] = None,
    overwrite: bool = False,
    on_image: Optional[Callable[[int, int], None]] = None,
) -> SynthSummary:
    """Generate a BOP-format dataset in ``out_dir``.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Dataset folder (created); see :class:`~refpose_cv.synth.writer.BopWriter` for the layout.
    objects : sequence of SynthObject or Mesh
        The object set; ``objects[i]`` becomes ``obj_{i+1:06d}``. Meshes should be in mm with
        their origin at the bounding-box centre (:func:`~refpose_cv.synth.sources.prepare_mesh`).
    config : SynthConfig
    rng : numpy.random.Generator or int seed
        The only source of randomness: the same seed gives identical files.
    renderer : Renderer, optional
        Reused if given (and left open); otherwise one is created for the run and closed.
    distractor_objects : sequence of SynthObject, optional
        Pool of occluders; by default ``min(12, max(4, 2 * config.distractors))`` procedural shapes
        are made when ``config.distractors > 0``.
    overwrite : bool
        Replace an existing dataset in ``out_dir`` (else :class:`~refpose_cv.errors.DatasetError`).
    on_image : callable(done, total), optional
        Called after each image (a progress bar's hook).

    Returns
    -------
    SynthSummary
    """
    t0 = time.perf_counter()
    objects = _as_objects(objects)
    if not isinstance(config, SynthConfig):
        raise InputTypeError(f"config: expected a SynthConfig, got {type(config).__name__}")
    # Independent streams, so that e.g. adding distractors does not change the cameras.
    cam_rng, pool_rng, image_rng = np.random.default_rng(rng).spawn(3)
    writer = BopWriter(out_dir, split=config.split, depth_scale=config.depth_scale, overwrite=overwrite)
    photos = load_photos() if config.photo_background_prob > 0 else []
    if distractor_objects is None:
        distractor_objects = _distractor_pool(config, pool_rng, photos)
    writer.write_models(objects)
    K0 = sample_camera(config, cam_rng)
    writer.write_camera(K0, config.size)
    run = _Run(objects, config, K0, list(distractor_objects), photos)
    image_rngs = image_rng.spawn(config.n_scenes * config.images_per_scene)
    with renderer_or_own(renderer) as r:
        done, n_instances = _write_images(writer, r, run, cam_rng, image_rngs, on_image)
        n_targets = writer.finish(min_visib_fract=config.min_visib_fract)
    seconds = time.perf_counter() - t0
    _log.info("synth: %d images, %d instances of %d objects in %s (%.1f s, %.3f s/image)", done, n_instances,
              len(objects), writer.root, seconds, seconds / max(done, 1))
    return SynthSummary(out_dir=str(writer.root), n_objects=len(objects), n_images=done, n_instances=n_instances,
                        n_targets=n_targets, seconds=seconds)


@dataclass(frozen=True)
class _Run:
    """What every image of one :func:`generate_dataset` run shares."""

    objects: list
    config: SynthConfig
    K0: np.ndarray
    distractors: list
    photos: list


def _distractor_pool(config: SynthConfig, rng, photos) -> list:
    """The default occluders: ``min(12, max(4, 2 * config.distractors))`` procedural shapes (none without distractors)."""
    if config.distractors <= 0:
        return []
    n_pool = min(12, max(4, 2 * config.distractors))
    return procedural_objects(n_pool, rng, diameter_range=(40.0, 200.0), texture_size=256, photos=photos)


def _write_images(writer: BopWriter, renderer: Renderer, run: _Run, cam_rng, image_rngs, on_image) -> tuple:
    """Render and write every image, scene by scene, each from its own stream; returns (images, instances)."""
    config = run.config
    n_instances = done = 0
    for scene_id in range(config.n_scenes):
        for im_id in range(config.images_per_scene):
            K = sample_camera(config, cam_rng) if config.focal_per_image else run.K0
            image = render_image(renderer, run.objects, config, image_rngs[done], K=K,
                                 distractors=run.distractors, photos=run.photos)
            writer.add_image(scene_id, im_id, image)
            n_instances += len(image.instances)
            done += 1
            if on_image is not None:
                on_image(done, len(image_rngs))
        writer.finish_scene(scene_id)
    return done, n_instances
