"""Rebuild the demo sample shipped in ``refpose_cv/data/demo`` (a BOP-format mini set).

Three procedural, textured objects made by refpose-cv itself (no third-party mesh, no
licence question), four 640x480 images with three objects each, seed 2024.

    python benchmarks/make_demo_data.py
"""

from pathlib import Path

import numpy as np

from refpose_cv.synth import SynthConfig, generate_dataset
from refpose_cv.synth.procedural import procedural_object

OUT = Path(__file__).resolve().parents[1] / "refpose_cv" / "data" / "demo"


def main() -> None:
    rng = np.random.default_rng(2024)
    objects = [procedural_object(rng, shape=s, appearance="texture", texture_size=256, diameter_range=(120.0, 200.0))
               for s in ("extrusion", "lathe", "box")]
    cfg = SynthConfig(images_per_scene=4, objects_per_image=3, focal_per_image=False, size_fraction=(0.3, 0.45),
                      blur_prob=0.0, noise_sigma=(1.0, 2.0))
    summary = generate_dataset(OUT, objects, cfg, rng=7, overwrite=True)
    print(summary)


if __name__ == "__main__":
    main()
