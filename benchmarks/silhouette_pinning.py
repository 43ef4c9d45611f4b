"""Refinement of a rendered object from perturbed poses with each silhouette term (issue 9, branch occl8).

A textured box (``tests/helpers.textured_box``) over a photograph at random poses, its GT mask known, optionally
with the right ``--occluded`` share of its projected width hidden by a striped bar (cut from its visible mask),
refined ``--iterations`` times from 2-6 degrees and up to 24 mm off. Prints each pose's final rotation error
(degrees) and translation error (mm) per variant, then the medians and means: the default contour term,
``contour_weight`` 0 and 1, ``silhouette_slide="mask"``, and that plus ``silhouette_occlusion="mask"``.

    PYTHONPATH=. python benchmarks/silhouette_pinning.py --poses 10 --occluded 0.4
"""

from __future__ import annotations

import sys
from pathlib import Path

import click
import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

VARIANTS = {
    "default": {}, "cw0": {"contour_weight": 0.0}, "cw1": {"contour_weight": 1.0},
    "slide": {"silhouette_slide": "mask"},
    "slide+occl": {"silhouette_slide": "mask", "silhouette_occlusion": "mask"},
}


def _query(renderer, mesh, seed: int, occluded: float):
    """(image, K, true pose, visible mask, start pose) of one perturbed case."""
    from helpers import synthetic_query
    from refpose_cv.geometry import make_pose

    rng = np.random.default_rng(seed)
    img, K, T, mask = synthetic_query(renderer, mesh, rng)
    start = make_pose(T[:3, :3] @ cv2.Rodrigues(np.radians(rng.uniform(-5, 5, 3)))[0],
                      T[:3, 3] + rng.uniform(-8, 8, 3) * [1, 1, 3])
    if occluded > 0:
        ys, xs = np.nonzero(mask)
        cut = int(xs.max() - occluded * (xs.max() - xs.min()))
        bar = np.zeros_like(mask)
        bar[ys.min() - 10:ys.max() + 10, cut:xs.max() + 20] = True
        img = img.copy()
        img[bar] = (np.indices(mask.shape)[0][bar, None] // 6 % 2 * 120 + 60).astype(np.uint8)
        mask = mask & ~bar
    return img, K, T, mask, start


@click.command()
@click.option("--poses", default=10, show_default=True, help="Perturbed cases (seeds 0..poses-1).")
@click.option("--occluded", default=0.0, show_default=True, help="Share of the projected width hidden.")
@click.option("--iterations", default=5, show_default=True, help="Refinement iterations.")
def main(poses: int, occluded: float, iterations: int) -> None:
    from helpers import textured_box
    from refpose_cv import EstimatorConfig
    from refpose_cv.crop import ImageQuery
    from refpose_cv.flow import FlowEstimator
    from refpose_cv.geometry import rotation_angle_deg
    from refpose_cv.refine import RefineState, refine_classical
    from refpose_cv.render import Renderer

    renderer, mesh, flow = Renderer(), textured_box(), FlowEstimator(preset="medium")
    errors = np.zeros((poses, len(VARIANTS), 2))
    for seed in range(poses):
        img, K, T, mask, start = _query(renderer, mesh, seed, occluded)
        for j, changes in enumerate(VARIANTS.values()):
            params = EstimatorConfig(**changes).refine_params(with_mask=True)
            s = refine_classical(ImageQuery(img, K, mask), RefineState(start), mesh, renderer, flow, params,
                                 iterations=iterations, rng=np.random.default_rng(0))
            errors[seed, j] = (rotation_angle_deg(s.cam_from_obj[:3, :3], T[:3, :3]),
                               np.linalg.norm(s.cam_from_obj[:3, 3] - T[:3, 3]))
        click.echo(f"{seed}: " + " | ".join(f"{n} {e[0]:.1f} deg {e[1]:.1f} mm" for n, e in zip(VARIANTS, errors[seed])))
    for name, f in (("median", np.median), ("mean", np.mean)):
        click.echo(f"{name}: " + " | ".join(f"{n} {f(errors[:, j, 0]):.2f} deg {f(errors[:, j, 1]):.1f} mm"
                                            for j, n in enumerate(VARIANTS)))
    renderer.close()


if __name__ == "__main__":
    main()
