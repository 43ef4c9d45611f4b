"""Synthetic BOP-format datasets: procedural or file meshes at random poses over photo/procedural backgrounds.

Typical use::

    import numpy as np
    from refpose_cv.synth import SynthConfig, generate_dataset, load_mesh_objects, procedural_objects

    rng = np.random.default_rng(0)
    objects = load_mesh_objects(["mug.ply"], units="mm", rng=rng) + procedural_objects(4, rng)
    generate_dataset("out/synth", objects, SynthConfig(images_per_scene=10), rng)

Modules: :mod:`.sources` (objects from mesh files and pybullet_data), :mod:`.procedural`
(procedural shapes), :mod:`.backgrounds` (photos and textures), :mod:`.scene` (sampling and
rendering), :mod:`.sequence` (one scene in smooth motion, for tracking), :mod:`.writer` (the BOP layout).
"""

from .backgrounds import load_photos, procedural_texture, random_background
from .procedural import SHAPES, procedural_object, procedural_objects
from .scene import (
    SynthConfig,
    SynthImage,
    SynthInstance,
    SynthSummary,
    apply_sensor_effects,
    generate_dataset,
    random_rotation,
    render_image,
    sample_camera,
    sample_light,
)
from .sequence import SequenceConfig, generate_sequence
from .sources import (
    ContinuousSymmetry,
    SynthObject,
    load_mesh_objects,
    prepare_mesh,
    pybullet_mesh_paths,
    pybullet_objects,
)
from .writer import BopWriter, write_ply

__all__ = [
    "SHAPES",
    "BopWriter",
    "ContinuousSymmetry",
    "SequenceConfig",
    "SynthConfig",
    "SynthImage",
    "SynthInstance",
    "SynthObject",
    "SynthSummary",
    "apply_sensor_effects",
    "generate_dataset",
    "generate_sequence",
    "load_mesh_objects",
    "load_photos",
    "prepare_mesh",
    "procedural_object",
    "procedural_objects",
    "procedural_texture",
    "pybullet_mesh_paths",
    "pybullet_objects",
    "random_background",
    "random_rotation",
    "render_image",
    "sample_camera",
    "sample_light",
    "write_ply",
]
