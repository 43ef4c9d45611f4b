"""Configuration of the pose estimator: one frozen dataclass, a docstring per field."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Literal

from .errors import InputError

__all__ = ["EstimatorConfig"]


@dataclass(frozen=True)
class EstimatorConfig:
    """Parameters of :class:`~refpose_cv.PoseEstimator`. Paper symbols in brackets."""

    n_templates: int = 128
    """[N] templates per object (paper ablation: 64 -> 33.9, 128 -> 38.1, 256 -> 38.3 AR)."""
    k: int = 4
    """[k] templates warped and voted per hypothesis (paper: 1 -> 31.5, 2 -> 35.2, 4 -> 38.1, 8 -> 36.2)."""
    n_inplane: int = 36
    """In-plane angles searched per template (10 degree steps by default); DIS flow does not survive large in-plane rotations."""
    hypotheses: int = 4
    """Coarse hypotheses refined and compared by render-and-compare; the best is kept."""
    refine_iterations: int = 5
    """[M] render-and-compare refinement iterations (stops early once converged)."""
    hypothesis_iterations: int = 2
    """Refinement iterations every hypothesis gets before they are compared; the winner gets the rest of M."""
    crop_size: int = 256
    """Side of the query and template crops in pixels (paper: 256)."""
    crop_enlarge: float = 1.4
    """Crop side / detection box side."""
    refine_enlarge: float = 1.25
    """Crop side / projected-silhouette box side during refinement."""
    selector: Literal["classical", "onnx"] = "classical"
    """Template selector: the classical score or the learned ONNX classifier."""
    refiner: Literal["classical", "learned", "hybrid"] = "classical"
    """Refinement: classical (DIS flow + PnP), learned (geometry network + relative-pose network, M steps) or
    hybrid (geometry network + PnP); the learned ones run models_onnx/geometry_net.onnx, relpose_net.onnx."""
    flow_preset: Literal["ultrafast", "fast", "medium"] = "medium"
    """DIS optical-flow preset of the final refinement."""
    hypothesis_flow_preset: Literal["ultrafast", "fast", "medium"] = "fast"
    """DIS preset while warping templates and refining the competing hypotheses (cheaper)."""
    fb_threshold_px: float = 2.0
    """Forward-backward consistency threshold of the flow, crop pixels."""
    pnp_reproj_px: float = 3.0
    """RANSAC inlier threshold of PnP, crop pixels."""
    contour_weight: float = 5.0
    """Silhouette correspondences in refinement, as a multiple of the flow correspondences, when the
    query's mask is known (its boundary is then reliable; 0 disables)."""
    contour_weight_box: float = 1.0
    """The same when only a box is known (the silhouette is then sought among the query's edges)."""
    reference_background: Literal["auto", "query", "mean", "black"] = "auto"
    """What the rendered reference is pasted on before flow (see refine._reference_on_background);
    "auto": the query's mean colour with a mask, the query itself with a box only."""
    max_pnp_points: int = 1500
    """Correspondences sampled for each PnP."""
    hypothesis_separation_deg: float = 25.0
    """Minimum rotation between two hypotheses' seed candidates."""
    neighbour_deg: float = 40.0
    """Candidates within this rotation of a hypothesis' seed may join its k templates."""
    converge_deg: float = 0.1
    """Refinement stops when the rotation update is below this (and the translation update below converge_rel)."""
    converge_rel: float = 0.001
    """Translation update relative to the object's distance below which refinement stops."""
    seed: int = 0
    """Seed of the random sampling inside RANSAC and point subsampling (results are repeatable)."""

    def __post_init__(self):
        positive = ["n_templates", "k", "n_inplane", "hypotheses", "crop_size", "max_pnp_points"]
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name}: expected a positive integer, got {getattr(self, name)!r}")
        if self.refine_iterations < 0 or self.hypothesis_iterations < 0:
            raise InputError("refine_iterations / hypothesis_iterations: expected >= 0")
        if self.crop_enlarge < 1.0 or self.refine_enlarge < 1.0:
            raise InputError("crop_enlarge / refine_enlarge: expected >= 1")
        if self.selector not in ("classical", "onnx"):
            raise InputError(f"selector: expected 'classical' or 'onnx', got {self.selector!r}")
        if self.refiner not in ("classical", "learned", "hybrid"):
            raise InputError(f"refiner: expected 'classical', 'learned' or 'hybrid', got {self.refiner!r}")
        for name in ("flow_preset", "hypothesis_flow_preset"):
            if getattr(self, name) not in ("ultrafast", "fast", "medium"):
                raise InputError(f"{name}: expected ultrafast|fast|medium, got {getattr(self, name)!r}")

    def with_(self, **changes) -> "EstimatorConfig":
        """A copy with some fields changed (unknown names raise)."""
        names = {f.name for f in fields(self)}
        unknown = set(changes) - names
        if unknown:
            raise InputError(f"unknown configuration fields: {sorted(unknown)}")
        return replace(self, **changes)
