"""The template classifier's training recipe and its data step (no torch here).

``refpose train classifier --out DIR`` runs: :func:`prepare_pairs` (``DIR/pairs.npz``, reused when it
exists with the same recipe), :func:`refpose_cv.training.train.train_classifier` (checkpoints in
``DIR``), :func:`refpose_cv.training.export.export_onnx` (``DIR/template_classifier.onnx``).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..atomic import write_npz_atomic
from .data import PairConfig, generate_pairs, object_set

__all__ = ["ClassifierRecipe", "smoke_recipe", "prepare_pairs", "load_pairs"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClassifierRecipe:
    """Everything that determines a trained classifier (written into the model card)."""

    pairs: int = 13000
    """Approximate number of labelled pairs; objects = pairs / (queries_per_object * pairs_per_query)."""
    epochs: int = 6
    """Training epochs."""
    seed: int = 0
    """Seeds the objects, the renders and the training."""
    batch_size: int = 128
    """Pairs per optimiser step."""
    lr: float = 2e-3
    """AdamW learning rate (cosine decay to 5 % of it)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    val_fraction: float = 0.1
    """Objects held out of training for validation (whole objects, never pairs of a training object)."""
    everyday: bool = True
    """Include pybullet_data's everyday meshes (duck, mug, ...)."""
    pair: PairConfig = field(default_factory=PairConfig)
    """How pairs are sampled and labelled."""

    @property
    def n_objects(self) -> int:
        per_object = self.pair.queries_per_object * self.pair.pairs_per_query
        return max(2, math.ceil(self.pairs / per_object))

    def object_counts(self) -> tuple:
        """(procedural, random_urdfs) object counts; the 14 everyday meshes come on top when enabled."""
        rest = self.n_objects - (14 if self.everyday else 0)
        rest = max(rest, 2)
        return rest - rest // 2, rest // 2

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


def smoke_recipe(seed: int = 0) -> ClassifierRecipe:
    """A recipe that runs end to end in seconds (tests): 2 procedural objects, 16 templates, 1 epoch."""
    pair = PairConfig(queries_per_object=2, n_templates=16, n_inplane=12, top_p=16, pairs_top8=2, pairs_top_p=1,
                      pairs_near_gt=1, pairs_random=1)
    return ClassifierRecipe(pairs=2 * 2 * pair.pairs_per_query, epochs=1, seed=seed, batch_size=8, everyday=False,
                            val_fraction=0.5, pair=pair)


def _objects(recipe: ClassifierRecipe) -> list:
    n_proc, n_urdf = recipe.object_counts()
    if not recipe.everyday and recipe.n_objects <= 2:
        n_proc, n_urdf = recipe.n_objects, 0
    return object_set("train", n_procedural=n_proc, n_urdf=n_urdf, everyday=recipe.everyday, seed=recipe.seed)


def prepare_pairs(out_dir, recipe: ClassifierRecipe, *, workers: int = 1, progress=None) -> Path:
    """Generate (or reuse) ``out_dir/pairs.npz`` for ``recipe``; returns its path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "pairs.npz"
    data_key = json.dumps({"pairs": recipe.pairs, "seed": recipe.seed, "everyday": recipe.everyday,
                           "pair": asdict(recipe.pair)}, sort_keys=True)
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if "data_key" in z.files and str(z["data_key"]) == data_key:
                log.info("reusing %s", path)
                return path
        log.warning("%s was made by another recipe; regenerating", path)
    t0 = time.perf_counter()
    objects = _objects(recipe)
    data = generate_pairs(objects, seed=recipe.seed, config=recipe.pair, workers=workers, on_object=progress)
    data["data_key"] = np.array(data_key)
    data["seconds"] = np.array(time.perf_counter() - t0)
    write_npz_atomic(path, data)
    log.info("%d pairs of %d objects (%.1f %% accurate) in %.0f s -> %s", len(data["label"]), len(objects),
             100.0 * data["label"].mean(), data["seconds"], path)
    return path


def load_pairs(path) -> dict:
    """The arrays of a ``pairs.npz`` (loaded into memory)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
