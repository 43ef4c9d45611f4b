"""Configuration of the pose estimator: one frozen dataclass, a docstring per field."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Literal

import numpy as np

from .constants import MAX_CROP_SIZE
from .errors import InputError, InputTypeError
from .flow import FLOW_METHODS

if TYPE_CHECKING:  # the return annotation of flip_params only (flips pulls in cv2 and the renderer)
    from .flips import FlipParams

__all__ = ["EstimatorConfig", "check_model_file", "model_file", "TemplateParams", "CoarseParams", "RefineParams", "KeypointParams",
           "SELECTOR_NAMES"]

SELECTOR_NAMES = ("classical", "onnx", "encoder", "combined", "encoder_head")
"""The template selectors :func:`refpose_cv.selection.make_selector` builds."""

_LOWER_BOUNDS = {
    "n_templates": 1, "k": 1, "n_inplane": 1, "hypotheses": 1, "crop_size": 16, "max_pnp_points": 6,
    "refine_iterations": 0, "hypothesis_iterations": 0, "crop_enlarge": 1.0, "refine_enlarge": 1.0,
    "contour_weight": 0.0, "contour_weight_box": 0.0, "hypothesis_separation_deg": 0.0, "neighbour_deg": 0.0,
    "reference_fill_px": 1,
    "converge_deg": 0.0, "converge_rel": 0.0, "seed": 0, "candidate_limit": 1, "flip_hypotheses": 1,
    "encoder_input_size": 16, "encoder_classical_weight": 0.0, "encoder_angle_stride": 1,
    "head_top_k": 1, "head_prior_weight": 0.0, "flip_feature_weight": 0.0,
    "keypoint_hypotheses": 0, "keypoint_min_inliers": 6, "refine_pnp_points": 0, "mask_iterate_refine": 0,
    "refine_ransac_iterations": 1, "workers": 1, "blas_threads": 0, "hypothesis_seeds": 0,
    "hypothesis_prune_margin": 0.0, "flip_refine_top": 0, "flip_refine_iterations": 1, "hypothesis_keep": 0,
    "hypothesis_k_rest": 0, "flip_size": 16, "flip_encoder_weight": 0.0, "flip_spin": 0,
    "flip_spin_top": 0, "flip_spin_size": 0,
}
"""Smallest accepted value per numeric field (a crop under 16 px or PnP on under 6 points cannot work)."""

LIGHT_FIT_BEHIND = ("linear", "lit_share", "search")
"""How the light fit judges a light behind the object (:attr:`LightFitParams.behind`)."""
# Fields that take one of a few names, and the names (checked by EstimatorConfig.__post_init__).
_FLOW_PRESETS = ("ultrafast", "fast", "medium")
_BACKGROUNDS = ("auto", "query", "mean", "black", "query_filled")
_CHOICES = {
    "selector": SELECTOR_NAMES, "encoder_output": ("feat8", "feat16", "both"), "encoder_model_scope": ("all", "selection"),
    "refiner": ("classical", "learned", "hybrid"), "mask_iterate": ("none", "grabcut", "silhouette"),
    "final_verifier": ("none", "head", "learned"), "box_mask": ("none", "grabcut", "learned", "learned_grabcut"),
    "flow_preset": _FLOW_PRESETS, "hypothesis_flow_preset": _FLOW_PRESETS,
    "flow_method_warp": FLOW_METHODS, "flow_method_refine": FLOW_METHODS,
    "hypothesis_rng": ("shared", "own"), "hypothesis_keep_score": ("agreement", "verifier"),
    "refine_pnp": ("iterative", "sqpnp"),
    "refine_pnp_weighted_kernel": ("epnp", "gauss_newton"),
    "reference_background": _BACKGROUNDS, "reference_background_box": _BACKGROUNDS,
    "keypoint_descriptor": ("sift", "orb", "teblid"),
    "flip_feature_descriptor": ("sift", "orb", "teblid"), "silhouette_occlusion": ("off", "mask", "all"),
    "silhouette_slide": ("off", "mask", "all"), "silhouette_subpixel": ("off", "mask", "all"),
    "silhouette_normal": ("off", "mask"),
    "depth_polish_edges": ("outline", "all"),
    "refine_light": ("template", "query", "mask"), "refine_light_scope": ("hypothesis", "query"),
    "light_fit_behind": LIGHT_FIT_BEHIND,
}
# Fields that must be True or False.
_FLAGS = ("box_depth_bound", "depth_polish", "flow_refine_last_only", "warp_fb_check", "final_encoder_black",
          "mask_iterate_rank_only", "resolution_select", "resolution_render", "flip_recheck_refine",
          "refine_pnp_weighted", "box_mask_snap", "box_mask_snap_trust", "hypothesis_fb_check", "flip_spin_check",
          "flip_spin_noise")


def check_model_file(name: str, value, example: str) -> None:
    """``value`` (of field ``name``) names a model file: a non-empty file name or path; a bare name must be a
    shipped file of ``models_onnx/`` (``example``: a shipped name, for the message)."""
    from pathlib import Path

    if not isinstance(value, str) or not value:
        raise InputTypeError(f"{name}: expected a shipped file name (e.g. {example!r}) or a path, got {value!r}")
    if Path(value).name == value:
        from models_onnx import model_path

        if not model_path(value).is_file():
            raise InputError(f"{name}: no shipped file {value!r} in {model_path(value).parent} (expected e.g. "
                             f"{example!r}, or a path)")


def model_file(value: str):
    """The file a model field names: a shipped file of ``models_onnx/`` for a bare name, else the path (a Path)."""
    from pathlib import Path

    if Path(value).name == value:
        from models_onnx import model_path

        return model_path(value)
    return Path(value)


def _check_int(name: str, value) -> None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name}: expected an integer, got {value!r} ({type(value).__name__})")


def _check_float(name: str, value) -> None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{name}: expected a number, got {value!r} ({type(value).__name__})")
    try:
        finite = math.isfinite(float(value))
    except OverflowError:  # an integer beyond float range
        finite = False
    if not finite:
        raise InputError(f"{name}: expected a finite number, got {value!r:.40}")


@dataclass(frozen=True)
class EstimatorConfig:
    """Parameters of :class:`~refpose_cv.PoseEstimator`. Paper symbols in brackets."""

    n_templates: int = 192
    """[N] templates per object (paper ablation: 64 -> 33.9, 128 -> 38.1, 256 -> 38.3 AR). 192 since the twelfth
    session (``benchmarks/RESULTS.md``, "Template density 192"; 128 before)."""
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
    template_distance: float = 3.0
    """Camera distance of the template renders, in object diameters (the templates are cropped and rescaled
    to ``crop_size``, so it changes only their perspective)."""
    refine_enlarge: float = 1.25
    """Crop side / projected-silhouette box side during refinement."""
    selector: Literal["classical", "onnx", "encoder", "combined", "encoder_head"] = "encoder_head"
    """Template selector: the classical score, the learned ONNX classifier, the frozen-encoder feature similarity
    (``encoder``, :mod:`refpose_cv.selection.encoder_selector`), that plus the classical score (``combined``), or
    the encoder's best pairs re-ranked by a learned head (``encoder_head``, with ``head_model``).
    Default "encoder_head" with ``head_model="selection_head_v2.onnx"`` since the fifth session (with the learned
    verifier on), AR vs "encoder": h6-syn masks 0.457 -> 0.456, boxes 0.415 -> 0.457; ycbv-mini masks 0.592 ->
    0.583, boxes 0.338 -> 0.333; bench20 0.546 -> 0.604 (benchmarks/RESULTS.md, "Selection head v2 ...").
    "encoder" was the default of 2026-12-13 (vs classical: synthetic masks 0.382 -> 0.425, boxes 0.346 -> 0.415;
    ycbv-mini masks 0.433 -> 0.583, boxes 0.396 -> 0.338)."""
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
    reference_background: Literal["auto", "query", "mean", "black", "query_filled"] = "auto"
    """What the rendered reference is pasted on before flow (see refine._reference_on_background);
    "auto": the query's mean colour with a mask (given or estimated from the box by ``box_mask``), the query
    itself with a box only and no estimated mask; "query_filled": the query with the object's region (its mask
    united with the render's silhouette, dilated) filled by the mean colour."""
    reference_background_box: Literal["auto", "query", "mean", "black", "query_filled"] = "auto"
    """The same for a query without a given mask only (box only, with or without the mask of ``box_mask``);
    "auto": as ``reference_background``. Off ("auto") by default (issue 9, eleventh session, branch bg11)."""
    reference_fill_px: int = 9
    """Side (crop px) of the square kernel dilating the object's region (the query's mask united with the
    render's silhouette) that "query_filled" fills with the ring's mean colour: the estimated masks lie up to
    ~2 px inside the object's boundary on real photographs (benchmarks/RESULTS.md, "Depth of box-only
    estimates"), and the filled region must hold the query's whole object edge."""
    # -- box_mask "learned" / "learned_grabcut": a learned mask from the box (issue 9 item 2, sixth session;
    #    refpose_cv.boxseg, models_onnx/box_segmenter.onnx). Never used when a mask is given.
    box_mask: Literal["none", "grabcut", "learned", "learned_grabcut"] = "learned_grabcut"
    """With a box and no mask: "grabcut" estimates the object's mask inside the box
    (:func:`refpose_cv.objmask.box_object_mask`) and selection, warping, refinement and the score use it;
    "learned" estimates it with the trained box segmenter (:func:`refpose_cv.boxseg.learned_box_mask`),
    "learned_grabcut" seeds GrabCut with the segmenter's probability; "none" uses the box alone. Box-only AR,
    grabcut -> learned_grabcut (benchmarks/RESULTS.md, "A learned mask from the box"): h6-syn 0.442 -> 0.436
    (mean of 2 seeds), ycbv-mini 0.360 -> 0.408 (2 seeds), bench20 0.541 -> 0.580; "learned" alone does not
    pass. Box-only AR with "grabcut" (box_mask_contour_weight 0.5) vs "none": synthetic 0.346 vs 0.275,
    ycbv-mini 0.396 vs 0.329 (benchmarks/RESULTS.md, "Real photographs"). "learned_grabcut" is the default since
    the seventh session, with ``encoder_output="both"`` (benchmarks/RESULTS.md, "Defaults of the seventh
    session")."""
    box_segmenter_model: str = "box_segmenter.onnx"
    """``box_mask="learned"`` / ``"learned_grabcut"``: the box segmenter's ONNX file, a bare file name for a
    shipped one (``"box_segmenter.onnx"``, the first, the default; ``"box_segmenter_v2.onnx"``, trained on the
    first's data plus clutter in the object's own look, larger occluders and loose boxes, tenth session, branch
    seg10: mask IoU up on every measured set), else a path (benchmarks/RESULTS.md, "Box segmenter v2, tenth
    session")."""
    appearance_weight: float = 0.0
    """Weight of the gradient correlation between the query and each hypothesis' render
    (:func:`refpose_cv.appearance.pose_appearance`) added to its agreement when the hypotheses are compared
    (0: agreement alone)."""
    selector_mask_edges: bool = False
    """Classical selector: with a (given or estimated) mask, ignore the query's edges outside it."""
    # -- flip-aware final score (issue 9, item 3: refpose_cv.flips) --
    flip_measure: Literal["none", "chroma", "lncc", "census", "mi", "gradient"] = "chroma"
    """After the hypotheses' first iterations: the ``flip_hypotheses`` best and their 180-degree flips about the
    object's principal axes that keep their outline (IoU >= ``flip_min_iou``) are rated agreement + appearance
    by this measure (:data:`refpose_cv.flips.MEASURES`, :func:`refpose_cv.flips.choose_flip`); the best replaces
    the winner when rated more than ``flip_margin`` above it. "none": no flip check."""
    flip_margin: float = 0.05
    """How much a candidate's rating must beat the winner's to replace it."""
    flip_min_iou: float = 0.85
    """Silhouette IoU with the winner's render a flip needs to be compared (it keeps the outline)."""
    flip_hypotheses: int = 2
    """How many of the best hypotheses are compared with their flips."""
    flip_recheck: bool = True
    """With ``flip_measure``: compare the finally refined pose with its flips once more (it is aligned better
    than the hypotheses were); a flip that wins is refined M iterations."""
    box_mask_contour_weight: float = 0.5
    """``contour_weight`` when the mask is the estimate of ``box_mask`` (less trusted than a given mask;
    2.0 measured worse on ycbv-mini, 0.308 vs 0.396, and about the same on the synthetic set)."""
    # -- box-only final choice: the mask iterated from the first hypotheses, encoder evidence (issue 9 item 2/3;
    #    refpose_cv.box_evidence). Box-only queries only; a given mask is never replaced.
    mask_iterate: Literal["none", "grabcut", "silhouette"] = "none"
    """With a box and no mask, after the hypotheses' first iterations: estimate the object's mask again from the
    best hypothesis' rendered silhouette ("grabcut": GrabCut re-seeded by it; "silhouette": the silhouette cut by
    the first estimate), then compare the hypotheses on it and finish the winner with it. "none": keep the mask
    of ``box_mask``."""
    mask_iterate_refine: int = 0
    """With ``mask_iterate``: iterations every hypothesis gets on the iterated mask before they are compared
    (counted in its M; 0: their agreement is only measured again on it)."""
    mask_iterate_rank_only: bool = False
    """With ``mask_iterate``: the iterated mask (and ``mask_iterate_refine``'s iterations) only rank the hypotheses;
    the winner is finished from its state before them, on the first mask."""
    final_encoder_weight: float = 1.0
    """With a box and no mask: weight of the frozen encoder's feature similarity between the query and each
    hypothesis' render (inside its silhouette; the encoder selector's session) added to the hypotheses'
    agreement when they are compared. 0: agreement alone. Default 1.0 (third session) on the decision data,
    box only, AR 0 -> 1.0: h6-syn 0.415 -> 0.413, ycbv-mini 0.338 -> 0.371 (with masks unchanged), for about
    0.05 s of CPU per object (benchmarks/RESULTS.md, "Box only: a mask iterated ...")."""
    final_encoder_black: bool = False
    """With ``final_encoder_weight``: the query is blacked out away from the (estimated) mask before encoding."""
    # -- appearance-aware selection from a frozen ImageNet encoder (issue 9, item 3; selector "encoder"/"combined")
    encoder_output: Literal["feat8", "feat16", "both"] = "both"
    """Encoder feature map compared by the encoder selector: stride 16 (96 channels), stride 8 (32 channels) or
    the mean of both similarities (the graph computes both in one run). With ``selector="encoder_head"``:
    "feat16" or "both", the order whose top ``head_top_k`` pairs the head re-ranks (the head reads the stride-16
    features either way; "both", sixth session, branch wide: benchmarks/RESULTS.md, "Selection past the top
    32"); the default since the seventh session, with ``box_mask="learned_grabcut"``: "Defaults of the seventh
    session")."""
    encoder_input_size: int = 128
    """Side, in pixels, crops are resized to before encoding (a multiple of 16)."""
    encoder_model: str = "appearance_encoder.onnx"
    """The frozen encoder's ONNX file (:class:`~refpose_cv.encoder.AppearanceEncoder`): a shipped file of
    ``models_onnx/`` for a bare name, else a path. Every user of the selection encoder reads it: the encoder
    selectors (and the head and verifier on their features), ``final_encoder_weight`` and ``flip_encoder_weight``;
    the template cache's key holds the file's digest. Not the box segmenter, trained on the default file's
    features (it opens that one itself). Default the ImageNet MobileNetV2 trunk; "appearance_encoder_lite0.onnx"
    is EfficientNet-Lite0's (40/112 channels), "appearance_encoder_xfeat.onnx" XFeat's. The selection head and the
    verifier were trained on the default file's features. Lite0 ranks better (training-free hit@4 +0.03-0.07 over
    MobileNetV2's on every decision set) but no Lite0 configuration passes the rule: with the head h8-clutter boxes
    AR -0.019; with ``selector="encoder"`` h8-clutter boxes +0.010, h7-photo masks -0.011 (sixteenth session,
    branch enc16: benchmarks/RESULTS.md, "A second frozen encoder")."""
    encoder_model_scope: Literal["all", "selection"] = "all"
    """Which users read ``encoder_model``. "all": every user above (the verifier and the final and flip encoder
    terms share the selector's session). "selection": the selectors and the head only; the verifier and
    ``final_encoder_weight`` / ``flip_encoder_weight`` open the shipped default encoder of their own (the
    features the verifier was trained on; one more session, their crops encoded by it)."""
    encoder_outside_weight: float = 0.5
    """Weight of the query's feature cells outside its (given or estimated) mask, in [0, 1] (1: mask ignored)."""
    encoder_black_background: bool = False
    """With a (given or estimated) query mask, black out the query outside it before encoding (templates are
    rendered on black)."""
    encoder_angle_stride: int = 1
    """Encode the query at every n-th in-plane angle only (the others take the nearest encoded angle's score)."""
    encoder_classical_weight: float = 1.0
    """``combined`` selector: weight of the standardised classical score added to the standardised encoder score."""
    # -- learned selection head re-ranking the encoder selector's best pairs (issue 9, item 3a; "encoder_head")
    head_top_k: int = 32
    """``encoder_head`` selector: training-free top-K pairs the head re-ranks (up to all A x N, scored in chunks;
    64-4,608 measured in the sixth session: hit@4 flat, AR lower at 128 on h6-syn; benchmarks/RESULTS.md,
    "Selection past the top 32")."""
    head_prior_weight: float = 0.0
    """``encoder_head`` selector: weight of the standardised training-free score added to the head's logit."""
    # -- selection head v2 (issue 9, fifth session, branch head): which head file the selector loads
    head_model: str = "selection_head_v2.onnx"
    """``encoder_head`` selector: the head's ONNX file; empty for the shipped first head
    ``models_onnx/selection_head.onnx``, a bare file name for another shipped one (default
    ``"selection_head_v2.onnx"``, fifth session), else a path."""
    # -- a training-free colour-layout term in selection (issue 9, sixteenth session, branch chroma16)
    selector_colour_weight: float = 0.0
    """``encoder_head`` selector: weight of the colour-layout term (:mod:`refpose_cv.selection.colour_layout`: the
    correlation, in [-1, 1], of the query's and each template's mean log-chroma per grid cell, each side's mean
    removed, the query rotated by the pair's angle) added to the standardised head scores of the top
    ``head_top_k`` pairs, so a view whose outline matches the truth's but whose printed colours sit on the other
    side ranks lower. 0: off (the template cells are neither computed nor cached). At 0.5 (sixteenth session):
    hit@4 +0.03 on h7-photo, -0.006 on h8-clutter, AR within seed noise on every decision set but a mean of about 0
    (h7/h8 -0.006): not the default (benchmarks/RESULTS.md, "A colour-layout term in selection")."""
    selector_colour_grid: int = 8
    """With ``selector_colour_weight``: cells per side of the colour-layout grid over the crop (in the template
    cache key)."""
    max_pnp_points: int = 1500
    """Correspondences sampled for each PnP."""
    hypothesis_separation_deg: float = 25.0
    """Minimum rotation between two hypotheses' seed candidates."""
    neighbour_deg: float = 40.0
    """Candidates within this rotation of a hypothesis' seed may join its k templates."""
    candidate_limit: int = 400
    """Best (in-plane angle, template) pairs of the selector's score table from which hypotheses are grouped."""
    converge_deg: float = 0.1
    """Refinement stops when the rotation update is below this (and the translation update below converge_rel)."""
    converge_rel: float = 0.001
    """Translation update relative to the object's distance below which refinement stops."""
    seed: int = 0
    """Seed of the random sampling inside RANSAC and point subsampling (results are repeatable)."""
    # -- Flow method per stage and refinement speed (issue 9 item 4 and speed target; helper H4) --
    flow_method_warp: Literal["dis", "dis_var", "deepflow", "deepflow_half"] = "dis"
    """Optical flow of the template warping (coarse stage; :data:`refpose_cv.flow.FLOW_METHODS`): DIS at
    ``hypothesis_flow_preset``, DIS with more variational iterations, DeepFlow, or DeepFlow at half resolution."""
    flow_method_refine: Literal["dis", "dis_var", "deepflow", "deepflow_half"] = "dis"
    """Optical flow of the winning hypothesis' refinement iterations (the competing hypotheses keep DIS at
    ``hypothesis_flow_preset``); the DIS methods use ``flow_preset``."""
    flow_refine_last_only: bool = False
    """Use ``flow_method_refine`` only in the last refinement iteration (the earlier ones: DIS at ``flow_preset``)."""
    refine_pnp: Literal["iterative", "sqpnp"] = "iterative"
    """How RANSAC solves its samples in refinement (:attr:`refpose_cv.pnp.RansacParams.solver`)."""
    refine_pnp_points: int = 0
    """RANSAC of refinement on at most this many of its correspondences, inliers then counted on all
    (:attr:`refpose_cv.pnp.RansacParams.max_points`; 0: all)."""
    warp_fb_check: bool = True
    """Check the warping flows forward-backward (False: half the flows, every flow vector kept)."""

    # -- keypoint hypotheses (issue 9 item 3; refpose_cv.keypoints) --
    keypoint_hypotheses: int = 2
    """Poses from keypoints matched to the templates' (their G gives 2D-3D points, then PnP) added to the
    template hypotheses before render-and-compare picks one; 0 disables (and extracts nothing)."""
    keypoint_descriptor: Literal["sift", "orb", "teblid"] = "sift"
    """Local feature of the keypoint hypotheses: SIFT, ORB, or ORB keypoints with TEBLID descriptors."""
    keypoint_ratio: float = 0.8
    """Ratio test of the keypoint matches (nearest / nearest of another object point), in (0, 1]."""
    keypoint_min_inliers: int = 12
    """A keypoint pose needs this many matches within ``keypoint_reproj_px`` of it."""
    keypoint_reproj_px: float = 4.0
    """RANSAC inlier threshold of the keypoint PnP, crop pixels."""

    # -- speed of the default (issue 9's speed target; helper H2) --
    hypothesis_refine_size: int = 0
    """Side, pixels, of the refinement crops while the competing hypotheses get their first
    ``hypothesis_iterations`` (renders, flows and correspondences cost about its square); the winner is finished
    at ``crop_size``. The PnP inlier threshold is scaled with it. 0: ``crop_size``."""
    refine_ransac_iterations: int = 150
    """RANSAC iterations at most of each refinement PnP (:attr:`refpose_cv.pnp.RansacParams.iterations`; its
    consensus, thousands of flow and repeated silhouette correspondences, is recounted at every iteration)."""

    # -- resolution matching for small objects (issue 9, fourth session; refpose_cv.resolution) --
    resolution_select: bool = False
    """Score a query crop upsampled by s > 1 against template features made from templates degraded the same way,
    at the nearest of :data:`~refpose_cv.resolution.RESOLUTION_LEVELS` (each level cached like the bank)."""
    resolution_render: bool = False
    """Degrade the renders that warping and refinement compare with an upsampled crop (flow and agreement) to
    the crop's resolution (:func:`~refpose_cv.resolution.degrade_to`); geometry and silhouettes stay exact."""

    # -- a verifier for the final choice among the hypotheses (issue 9 item 3; refpose_cv.verifier; helper V) --
    final_verifier: Literal["none", "head", "learned"] = "learned"
    """After the hypotheses' first iterations, score each one's render against the query
    (:class:`refpose_cv.verifier.HeadVerifier`) and add ``final_verifier_weight`` times the logit to the scores
    they are compared by: "head", the selection head as it is (no training of its own); "learned", the verifier
    network trained on renders at hypotheses near, flipped from and far from the truth
    (``models_onnx/verifier.onnx``, ``refpose train verifier``). "none": not computed."""
    final_verifier_weight: float = 0.1
    """With ``final_verifier``: weight of the verifier's logit added to the hypotheses' agreement (+ encoder term)."""
    final_verifier_flips: bool = True
    """With ``final_verifier``: the flip check and recheck (``flip_measure``) also rate each silhouette-keeping flip
    candidate by the verifier (the weighted logit of its own render minus its hypothesis')."""
    # -- local-feature flip evidence (issue 9's flip target; seventh session, branch flip7; refpose_cv.flip_features)
    flip_feature_weight: float = 0.0
    """With ``flip_measure``: the flip check and recheck add this weight times each rated candidate's (the
    hypothesis' too) local-feature agreement with the query (:class:`refpose_cv.flip_features.QueryFeatures`:
    query keypoints matched to the candidate's render at the place its pose puts them, beyond 4 taken for chance:
    m / (m + 10)). 0: off."""
    flip_feature_descriptor: Literal["sift", "orb", "teblid"] = "sift"
    """With ``flip_feature_weight``: the local feature of the query and the renders."""
    flip_recheck_refine: bool = False
    """With ``flip_recheck``: refine the final pose's best outline-keeping flip M iterations whether or not it is
    rated above the pose, and keep it when, both aligned, it is rated more than ``flip_margin`` above
    (agreement + appearance + verifier + features) and, with ``flip_feature_weight``, has more agreeing feature
    matches than the pose. Off: a flip replaces the pose only if rated above it as is."""
    # -- verifier v2 (issue 9 item 3; sixth session, branch verify2): which verifier file "learned" loads
    verifier_model: str = "verifier_v2.onnx"
    """``final_verifier="learned"`` (and ``hypothesis_seeds``): the verifier's ONNX file, a bare file name for a
    shipped one (``"verifier.onnx"``, the first; ``"verifier_v2.onnx"``, trained with the pipeline's own
    hypotheses as hard negatives; ``"verifier_v3.onnx"``, with three times as many of them, twelfth session,
    off), else a path. Default ``"verifier_v2.onnx"`` since the sixth session (decision
    runs, AR v1 -> v2: h6-syn masks 0.456 -> 0.470, boxes 0.457 -> 0.466, ycbv-mini masks 0.583 -> 0.583, boxes
    0.333 -> 0.396, bench20 0.604 -> 0.603; benchmarks/RESULTS.md, "Verifier v2 ...")."""

    # -- more hypothesis seeds ranked by the verifier before the warping (issue 9; fifth session, helper M) --
    hypothesis_seeds: int = 0
    """Seed candidates formed before the warping (each at least ``hypothesis_separation_deg`` from the others,
    with its top-k group); each seed's pose (``hypothesis_seed_pose``) is rendered in the query crop and scored
    by the verifier (``final_verifier``'s network; the learned one when that is "none"), and only the
    ``hypotheses`` best groups are warped and refined. 0: off (the first ``hypotheses`` seeds, as before);
    otherwise at least ``hypotheses``."""
    hypothesis_seed_pose: Literal["candidate", "warp"] = "candidate"
    """With ``hypothesis_seeds``: the pose each seed is scored at. "candidate": the seed candidate's rough pose
    (its rotation, the template's distance; no warping); "warp": the P0 of its group's full warping and PnP (every
    seed's group is warped; the kept ones keep their P0)."""
    hypothesis_seed_keep: int = 0
    """With ``hypothesis_seeds``: the first this many seeds in the selector's order are kept whatever their
    verifier score; the rest of the ``hypotheses`` are the remaining seeds with the highest score."""
    hypothesis_seed_prior_weight: float = 0.0
    """With ``hypothesis_seeds``: weight of the selector's score of each seed, standardised over the seeds,
    added to its verifier logit when they are ranked."""

    # -- speed, fourth session (helper S): threads over the hypotheses --
    workers: int = 2
    """Default 2 since the fifteenth session (1 before: the same poses; idle bench 0.738 -> 0.644 s/object).
    Threads of the coarse stage (every hypothesis' template warps and medoid vote, then their PnPs) and, with
    ``hypothesis_rng="own"``, of the hypotheses' first refinement iterations (classical refiner). 1: the serial
    path. The coarse stage's result does not depend on it: its random draws are made in the serial order first,
    and each PnP seeds OpenCV's RANSAC in its own thread (:mod:`refpose_cv.parallel`)."""
    blas_threads: int = 1
    """Threads of numpy's BLAS (OpenBLAS) while the estimator estimates, refines or prepares an object; the count
    before is restored after each call (:mod:`refpose_cv.blas`). 0: leave numpy's own count (one per core). The
    pipeline's matrix products are small, so one thread does them for less CPU and less time than two, and the
    second core stays free for the encoder's and the keypoint collector's threads; the poses are the same bit for
    bit. With numpy's default two threads the bench's estimate took 25 % more CPU (benchmarks/RESULTS.md, "Speed,
    fifteenth session"). Where no OpenBLAS is found (another BLAS or system) it has no effect."""
    hypothesis_rng: Literal["shared", "own"] = "shared"
    """Random stream of the hypotheses' first refinement iterations: ``"shared"``, one stream drawn hypothesis
    after hypothesis (they cannot run in parallel: each one's draws depend on how many the one before made), or
    ``"own"``, each hypothesis its own stream seeded from the shared one in order, so that ``workers`` threads
    refine them at once with the results of the serial path (the results differ from "shared" as a change of
    ``seed`` would)."""

    # -- speed, seventh session (branch speed7): hypotheses that cannot win stop after their first iteration --
    hypothesis_prune_margin: float = 0.0
    """With several hypotheses and ``hypothesis_iterations`` >= 2: after every hypothesis' first iteration its
    agreement is measured (on the render the next iteration makes anyway), and those more than this below the best
    one's stop there and leave the comparison (no further iteration, verifier score or flip family; the trace
    keeps them, ``pruned`` marks them). The survivors then get the rest of their iterations, one after the other
    from the shared stream, so the results differ as a change of ``seed`` would even where nothing is pruned.
    0: off (every hypothesis gets all its iterations, in the order before)."""

    # -- speed, ninth session (branch speed9): only the best few hypotheses after their first iteration go on --
    hypothesis_keep: int = 0
    """With several hypotheses and ``hypothesis_iterations`` >= 2: after every hypothesis' first iteration only the
    this many with the highest agreement (ties: the earlier start) go on to the rest of their iterations, the
    verifier and the flip check; the others are pruned as by ``hypothesis_prune_margin`` (both may be set: a start
    must pass both). 0: off. keep=2 saves ~6 % CPU per object on the bench (masks); ranked by agreement it loses
    h8-clutter masks 0.675 -> 0.632 (benchmarks/RESULTS.md "Speed, ninth session")."""
    hypothesis_keep_score: Literal["agreement", "verifier"] = "agreement"
    """What ``hypothesis_keep`` / ``hypothesis_prune_margin`` rank after the first iteration: the agreement, or the
    agreement plus ``final_verifier_weight`` times the verifier's logit (as the final choice; with a verifier).
    With keep=2, "verifier" is within the seed noise on h7/h8 boxes and masks but its mean is -0.004 (off)."""

    # -- speed, eighth session (branch speed8): refinement's PnP on unique, weighted correspondences --
    refine_pnp_weighted: bool = False
    """Refinement's PnPs on the unique correspondences, each silhouette point weighted by the copy count it had
    (:func:`refpose_cv.pnp_weighted.solve_pnp_weighted`: weighted RANSAC, samples solved as
    ``refine_pnp_weighted_kernel`` says, then a weighted LM), instead of ``cv2.solvePnPRansac`` on ~5,000 points,
    80 % of them copies (:attr:`RefineParams.pnp_weighted`). The LM's minimum is the same; RANSAC's samples are
    others, so poses differ as another RANSAC draw would (OpenCV's PnP RANSAC draws from a fixed seed). With masks
    -9 % CPU per object (EPnP kernel), AR-neutral on the decision sets (RESULTS.md "Speed, eighth session"); with
    boxes no saving. False: the copies."""
    refine_pnp_weighted_kernel: Literal["epnp", "gauss_newton"] = "epnp"
    """With ``refine_pnp_weighted``: how its RANSAC solves a sample (:data:`refpose_cv.pnp_weighted.KERNELS`):
    EPnP from scratch, as OpenCV, or Gauss-Newton steps from the current pose (faster, less AR on h7-photo masks)."""

    # -- depth of box-only estimates (issue 9, seventh session, branch depth; refpose_cv.box_depth) --
    box_depth_bound: bool = False
    """With a box and no given mask: every hypothesis' P0 whose projection is narrower or lower than the detection
    box (the visible part lies inside the projection, so such a pose is too far away whatever the occlusion) is
    moved along its viewing ray until its projection covers the box (:func:`refpose_cv.box_depth.bound_depth_by_box`).
    A pose that covers the box is left alone: an occluded object is never pulled to its visible part's size."""
    box_depth_tolerance: float = 0.05
    """With ``box_depth_bound``: the share by which a projection may fall short of the box before it is moved, and
    is left short after (detection boxes may be a little larger than the object); in [0, 0.5)."""
    # -- depth polish of box-only estimates from image edges (issue 9, eleventh session, branch depth11) --
    depth_polish: bool = True
    """With a box and no given mask: after refinement, the final pose is moved along the ray through the object's
    centre towards the depth (within ``depth_polish_range``) where its rendered outline and interior edges lie on
    the query image's own Canny edges (an oriented, truncated chamfer cost), by ``depth_polish_weight`` of the
    way (:func:`refpose_cv.depth_polish.polish_depth`; one render, the estimated mask not used). The default since
    the eleventh session (box-only AR h7-b 0.718 -> 0.730, h8-b 0.608 -> 0.617, h6-syn 0.4636 -> 0.4643, ycbv-mini
    unchanged; benchmarks/RESULTS.md, "Depth polish of box-only estimates"); False gives the tenth session's poses."""
    depth_polish_range: float = 0.05
    """With ``depth_polish``: the largest relative depth change searched, in (0, 0.5)."""
    depth_polish_margin: float = 0.0
    """With ``depth_polish``: how far the best depth's cost (the outline's mean capped edge distance over the cap,
    in [0, 1]) must lie below the unmoved pose's for the move to be made, >= 0."""
    depth_polish_weight: float = 0.5
    """With ``depth_polish``: the share of the best depth's change that is applied, in (0, 1] (0.5: the mean of the
    refined depth and the edges', which err about equally on the synthetic sets)."""
    depth_polish_truncate_px: float = 2.0
    """With ``depth_polish``: the cap of one outline point's edge distance, pixels of a 256 px crop, > 0."""
    depth_polish_edges: Literal["outline", "all"] = "all"
    """With ``depth_polish``: the render's edges matched to the query's: "outline" (the silhouette only) or "all"
    (also the render's own interior Canny edges: texture, creases)."""
    # -- occlusion-aware silhouette term (issue 9, eighth session, branch occl8; refpose_cv.contour.boundary_trust)
    silhouette_occlusion: Literal["off", "mask", "all"] = "off"
    """Silhouette matches on a visible mask weighted by whether they are the object's own boundary: a match that
    pulls the rendered contour inward by more than ``silhouette_inward_tol_px`` (an occluder's edge or a pose
    error) weighs ``silhouette_inward_weight``, one on the image border's cut 0, the silhouette's total weight
    unchanged (:func:`refpose_cv.contour.boundary_trust`). "mask": with a given mask; "all": also with the
    estimated mask of ``box_mask`` / ``mask_iterate``; "off": every match weighs the same. Loses on 10-image
    screens, alone (h8-m 0.227 -> 0.214 with weight 0) and with ``silhouette_slide`` (0.265 -> 0.248)."""
    silhouette_inward_weight: float = 0.25
    """With ``silhouette_occlusion``: weight of an inward (ambiguous) match, in [0, 1]."""
    silhouette_inward_tol_px: float = 2.0
    """With ``silhouette_occlusion``: inward offsets up to this many crop pixels count as the object's own."""
    # -- flips refined before they are compared (issue 9's flip target; ninth session, branch flip9) --
    flip_refine_top: int = 1
    """With ``flip_recheck``: the recheck refines the final pose's this many best outline-keeping flips (rated by
    appearance + verifier, :func:`refpose_cv.flips.top_flips`) ``flip_refine_iterations`` iterations each before
    it compares them with the pose (agreement + appearance + verifier, all of them on one crop): a flip tens of
    degrees off rates poorly only because it is misaligned. The best refined flip replaces the pose when rated more
    than ``flip_margin`` above it, and gets the rest of its M iterations. 0: off (the flips are compared as they
    are, and a winner is refined M iterations). Default 1 (with ``flip_refine_min_iou=0.95``) since the seventeenth
    session (benchmarks/RESULTS.md, "Defaults of the seventeenth session")."""
    flip_refine_iterations: int = 2
    """With ``flip_refine_top``: the iterations (hypothesis size, the hypotheses' flow) each refined flip gets
    before the comparison; at most ``refine_iterations``."""
    flip_refine_min_iou: float = 0.95
    """With ``flip_refine_top``: only flips whose silhouette's IoU with the final pose's is at least this (and at
    least ``flip_min_iou``) are refined and compared; 0: ``flip_min_iou`` alone. A flip onto a symmetry of the
    shape keeps the outline exactly, so refining it only aligns its print with the query before the comparison
    (unrefined, a flip a few degrees off loses to the refined pose on any fine print: seventeenth session,
    branch flip17); a flip whose outline merely resembles the pose's is another start that the refiner may carry
    anywhere (the ninth session's new flips). With ``flip_refine_top=1``, 0.95: AR within the noise on every
    decision set, mean +0.0017 (h7-m +0.007, h8-m -0.009, ycb-m5 +0.014), the subset's flips down on five sets and
    up on bench20, +0.7-1.0 % CPU with masks, +2.6 % box-only (benchmarks/RESULTS.md, "Flips on textured objects
    with a symmetric shape")."""
    # -- the encoder's dense features tell a flip from the truth (issue 9's flip target; tenth session, flip10) --
    flip_encoder_weight: float = 3.0
    """Default 3 since the tenth session (0 before). With ``flip_measure``: the flip check and every recheck add this weight times each rated candidate's
    frozen-encoder similarity to the query minus its hypothesis' (stride-8 feature cells, cosine, each cell
    counted by the share of it the candidate's silhouette and the query mask cover:
    :func:`refpose_cv.box_evidence.encoder_similarity`, the selector's encoder session). At the truth, h8-clutter
    masks: it rates the truth above a flipped final pose in 13 of 21 flipped targets (chroma 7) and keeps every one
    of 60 correct finals above its flips (chroma 58; benchmarks/RESULTS.md, "Flips, tenth session"). AR 0 -> 3:
    h7-b 0.709 -> 0.718, h8-b 0.585 -> 0.608, h7-m 0.750 -> 0.758, h8-m 0.675 -> 0.688, h6-syn masks 0.537 -> 0.543,
    boxes 0.464 -> 0.464, bench20 0.622 -> 0.623, ycbv-mini unchanged; +0.05 CPU s per object. 0: off."""
    silhouette_slide: Literal["off", "mask", "all"] = "mask"
    """Default "mask" since the eighth session. Silhouette matches on a mask moved along the contour by the flow's motion there, so that they fix the
    contour along its normal only and do not hold the pose still along it
    (:func:`refpose_cv.contour.tangential_motion`). "mask": with a given mask; "all": also with an estimated
    mask and on the query's edges with a box only; "off": matches fixed along the contour too. AR "off" ->
    "mask" (benchmarks/RESULTS.md, "Occlusion-aware silhouette term"): h7-m 0.714 -> 0.750, h8-m 0.569 -> 0.675,
    h6-syn masks 0.489 -> 0.537, bench20 0.599 -> 0.622, ycbv-mini masks 0.479 -> 0.471; "all" on boxes: h7-b
    0.709 -> 0.718, h8-b 0.585 -> 0.594, h6-syn 0.464 -> 0.438."""
    silhouette_subpixel: Literal["off", "mask", "all"] = "mask"
    """Where refinement matches the rendered silhouette to a query mask, put both boundaries where the masks,
    blurred alike, cross 1/2 along each normal, at sub-pixel precision (:func:`refpose_cv.contour.subpixel_mask_matches`),
    instead of at the nearest pixel of the mask's inner boundary (``m ^ erode(m)``). The pixel search finds a given
    mask's boundary a mean 0.15 crop px inside the render's at the true pose, and refinement started there ends
    ~0.3 % of the distance too far (h7-photo GT masks, +0.015 diameters; benchmarks/RESULTS.md, "The depth bias
    with given masks"). "mask" (the default since the thirteenth session, with ``silhouette_normal="mask"``: together
    they passed the decision runs, mean +0.056, benchmarks/RESULTS.md, "Defaults of the thirteenth session"; alone it
    passed the twelfth session's, h7-m +0.017, h8-m +0.002, bench20 +0.051, h6-syn masks −0.010, but a refinement
    test of the suite failed with it): with a given mask; "all": also with an estimated one
    (``box_mask``; fails h6-syn boxes); "off": the pixel search. Box only (no mask), the query's Canny edges are
    matched as before."""
    silhouette_normal: Literal["off", "mask"] = "mask"
    """With a given mask, finish each refinement PnP (RANSAC and LM on point pairs, as before) by a
    Levenberg-Marquardt in which each silhouette match counts along its contour normal only
    (:func:`refpose_cv.pnp_weighted.refine_point_line_lm`), the flow correspondences as point pairs (their inliers, weight 1, the silhouette's as in the PnP). A silhouette
    match measures nothing along the contour; as a point pair moved there by the flow (``silhouette_slide``) it adds
    the flow's bias along the contour at the silhouette's weight (five times the flow's), and refinement started at
    the true pose drifts from it (benchmarks/RESULTS.md, "Refinement drift from the true pose", thirteenth
    session). "mask": the default since the thirteenth session (with ``silhouette_subpixel="mask"``; h7-m +0.059,
    h8-m +0.104, h6-syn masks +0.058, bench20 +0.029, box-only poses unchanged; "Defaults of the thirteenth
    session"). "off": the PnP's pose as it is."""
    refine_flow_sigma: float = 6.0
    """Gaussian scale (crop pixels) of the local contrast normalisation (:func:`refpose_cv.photometric.local_normalize`)
    of the two images refinement's flow is computed on, the query crop and the reference render (its agreement
    score and query edges keep 6). The reference is shaded under ``templates.TEMPLATE_LIGHT``, the query under its
    own light: the normalisation removes a gain and offset constant over its window, not the shading that varies
    within it (across a face, along rounded edges), and DIS follows those shading features; at the true pose the
    flow correspondences of the suite's synthetic box are then off by a mean 0.5-2 crop px, and refinement started
    there drifts away. A smaller window halves that bias (benchmarks/RESULTS.md, "Refinement drift from the true pose",
    thirteenth session). 6: as before (the default)."""
    # -- box-mask boundary snapping (issue 9, ninth session, branch box9; refpose_cv.boxsnap). Box-only queries:
    #    a given mask is never changed.
    box_mask_snap: bool = False
    """With a box and no mask: move each boundary point of the estimated mask of ``box_mask`` along its normal to
    the strongest confident colour edge within ``box_mask_snap_radius``
    (:func:`refpose_cv.boxsnap.snap_mask_to_edges`), before selection, refinement and the final score use it.
    Mask IoU +0.002 to +0.004 (h7-photo, h8-clutter, h6-syn, ycbv-mini); box-only AR h7-b 0.709 -> 0.700, h8-b
    0.585 -> 0.602, h6-syn 0.458 -> 0.451 (two draws), ycbv-mini 0.396 -> 0.454: no better than a random draw
    (benchmarks/RESULTS.md, "Box-mask boundary, ninth session")."""
    box_mask_snap_radius: float = 4.0
    """With ``box_mask_snap``: the search radius along the normal, in pixels of the box mask's 128-pixel crop
    (at least 3 image pixels)."""
    box_mask_snap_trust: bool = False
    """With ``box_mask_snap``: the silhouette term ignores the snapped mask's boundary where no confident image
    edge supports it (:func:`refpose_cv.boxsnap.untrusted_boundary`); the mask itself is used as it is. Loses on
    10-image screens (h8-b 0.245 -> 0.233, h7-b 0.186 -> 0.183 against the snap alone)."""

    # -- speed, tenth session (issue 9's speed target; branch speed10): fewer flows, warps and pixels; all off
    hypothesis_fb_check: bool = True
    """The competing hypotheses' first ``hypothesis_iterations`` (and ``flip_refine_top``'s flips): False computes
    one DIS direction (query -> reference) per iteration and keeps every flow pixel, instead of the two directions
    and the forward-backward check (``fb_threshold_px``); RANSAC is left to reject the inconsistent ones. The
    winner's finishing iterations keep the check. Not faster: refinement +7 % CPU on the bench (more outliers
    reach PnP, whose RANSAC then runs longer; benchmarks/RESULTS.md, "Speed, tenth session")."""
    hypothesis_k_rest: int = 0
    """With > 0: every hypothesis but the first (the selector's best) warps only the first ``hypothesis_k_rest``
    of its ``k`` candidates in the coarse stage (its P0 is the medoid of fewer maps); 0: all ``k``. 2: CPU -7 %
    on the bench; AR h8-m +0.001, h7-b -0.003, h7-m +0.001, h8-b +0.009, bench20 +0.051, but h6-syn masks
    0.537 -> 0.474 (seed 1: 0.498 -> 0.477): fails the rule (benchmarks/RESULTS.md, "Speed, tenth session")."""
    flip_spin: int = 12
    """Default 12, with ``flip_spin_top=2`` and ``flip_spin_size=64``, since the sixteenth session (box-only queries:
    AR h8-b -0.001, h7-b +0.010, h6-syn +0.039, bench20 +0.025, ycbv-mini equal, at +7 % CPU; masked queries get
    the same from ``mask_preset``; benchmarks/RESULTS.md, "Defaults of the sixteenth session"). With >= 2: the flip check's and every recheck's family of a mesh that is nearly a body of revolution (a
    capsule, a can, a ring: :func:`refpose_cv.flips.revolution_axis`) also holds the turns about its axis by
    k 360/flip_spin degrees and those composed with a half turn across it (:attr:`refpose_cv.flips.FlipParams.spin`):
    a textured capsule's flips are half turns at any phase, which its principal-axis flips miss. 0: off (the
    family as before). A per-query field (``mask_preset`` may set it). 12 with the recheck on masked queries
    (preset ``fast_masks_spin``): AR h8-m +0.019, bench20 +0.055, h7-m +0.007, h6-syn +0.014, ycbv-mini equal, at
    +0.28 CPU s/object on the bench (benchmarks/RESULTS.md, "Flips on symmetric shapes")."""
    flip_spin_check: bool = True
    """With ``flip_spin``: the hypotheses' flip check uses the spin family too; False: only the rechecks (on the
    final pose's one family: cheaper). A per-query field (``mask_preset`` may set it)."""
    flip_spin_top: int = 2
    """With ``flip_spin``: of each family's spin members that keep the outline, only the ``flip_spin_top`` rated
    best by appearance alone (the colour ratios, cheap) go on to the verifier and encoder terms and can win
    (:attr:`refpose_cv.flips.FlipParams.spin_top`); 0: all of them (as before). A per-query field (``mask_preset``
    may set it); preset ``fast_masks_spin_cheap`` (sixteenth session, branch spin16): ``fast_masks_spin``'s poses on
    the bench's first 30 targets at +2.5 % CPU instead of +21 %; AR h8-m -0.0002, h7-m +0.004, bench20 +0.037,
    h6-syn +0.014, ycbv-mini equal against the default (benchmarks/RESULTS.md, "The spin family made cheap")."""
    flip_spin_size: int = 64
    """With ``flip_spin`` and ``flip_spin_top``: the spin members are first rated (outline, colour ratios) on a crop
    of this side, pixels, and only the ``flip_spin_top`` best are rendered on the flip crop (``flip_size``) with the
    rest of the family (:attr:`refpose_cv.flips.FlipParams.spin_size`); 0: all on the flip crop. A per-query field
    (``mask_preset`` may set it); preset ``fast_masks_spin_cheap64``: 64 gives the default's CPU (-0.9 %) with AR
    h8-m -0.0002, h7-m +0.004, bench20 +0.036, h6-syn +0.016, ycbv-mini equal; on box-only queries (with
    ``flip_spin=12``, ``flip_spin_top=2``) h8-b -0.001, h7-b +0.010, h6-syn +0.039, bench20 +0.025, ycbv-mini equal
    at +7 % CPU (benchmarks/RESULTS.md, "The spin family made cheap")."""
    flip_spin_noise: bool = False
    """With ``flip_spin``: each spin member's appearance is lowered by the spread (standard deviation) of the
    appearance over its family's outline-keeping spin members (:attr:`refpose_cv.flips.FlipParams.spin_noise`): the
    members that can win are the best of about 22 draws by appearance, so one picked by noise stands about that
    spread above a typical member and must win by that much more. False: no penalty. A per-query field
    (``mask_preset`` may set it). Seventeenth session (branch flip17): mends the demo's torus (AR 0.820 -> 0.872)
    but loses the rings' spin fixes (b20-b -0.025, syn-m -0.007; mean -0.005 over seven sets): fails the rule
    (benchmarks/RESULTS.md, "Flips on textured objects with a symmetric shape")."""
    flip_size: int = 128
    """Side, pixels, of the crop the flip check and recheck render each pose and flip on and compare appearance
    (:attr:`refpose_cv.flips.FlipParams.size`); smaller is cheaper (renders, colour blurs). 96 or 64: CPU -3 %
    on the bench, not run on the decision sets."""

    # -- the reference's light (fourteenth session, branch light14; refpose_cv.light_fit)
    refine_light: Literal["template", "query", "mask"] = "query"
    """The light classical refinement shades its reference under. "template": ``templates.TEMPLATE_LIGHT`` (as
    before). "query": the query's own light, fitted at each refinement's first view (the albedo and normals
    rendered at its pose, the query crop's gray by trimmed least squares to the renderer's Lambert + ambient
    model, :func:`refpose_cv.light_fit.fit_light_at`; one extra render per refinement) and kept for its later
    iterations; the template light where the fit is ill-posed. The flow follows the shading that the local
    contrast normalisation leaves, and under a light unlike the query's its correspondences are off by 0.5-2 crop
    px at the true pose (benchmarks/RESULTS.md, "Refinement drift from the true pose"). "mask": "query" with a
    given mask only (box only and with an estimated mask, the template light). The default since the fourteenth
    session ("Defaults of the fourteenth session" in benchmarks/RESULTS.md)."""
    refine_light_scope: Literal["hypothesis", "query"] = "hypothesis"
    """With ``refine_light`` "query" or "mask": where the light is fitted. "hypothesis": at each refinement's first
    view (every hypothesis and flip its own, at its own pose). "query": once per query, at the first start's pose
    (the selector's best hypothesis), and shared by every refinement of that query, so that the hypotheses'
    agreement scores compare renders under one light."""
    light_fit_behind: Literal["linear", "lit_share", "search"] = "linear"
    """With ``refine_light`` "query" or "mask": how the fit tells a light from behind the object (then the
    template light) (:attr:`LightFitParams.behind`). "linear": the first, linear fit (no shadows) has its light
    less than ``_MIN_FRONT`` towards the camera; a light from the side then reads as "behind" (the shadowed half
    pulls the linear fit's direction away from the camera), which rejects most fits on real photographs.
    "lit_share": the shadowed pixels carry the ambient term from the first round (the template light's shadows),
    and a light is behind when it leaves less than ``LightFitParams.min_lit`` of the fit's pixels lit. "search":
    "linear" where it holds; where it ends behind, "lit_share", and where that ends behind too, its rounds again
    from the shadows of the best of 16 lights all round (on ycbv-mini at the GT pose the fit then holds on 10 of
    12 targets, against 3 ("linear") and 5 ("lit_share")). Neither is a default: "lit_share" fails the rule
    (h7-m -0.010); "search" is within the noise on all nine decision sets but its mean is -0.0002 (h7-b -0.013,
    the largest move), and it costs +7 ms per fit on real photographs. Fifteenth session, branch lit15;
    benchmarks/RESULTS.md, "The light fit on real photographs"."""

    # -- speed only where a mask is given (issue 9's speed target; fourteenth session, branch mfast14)
    mask_preset: str = "fast_masks_spin_cheap64"
    """A preset of :data:`refpose_cv.presets.PRESETS` whose fields apply only to queries that come with a mask:
    such a query is estimated (and refined) as with ``mask_config()``, the configuration with those fields set,
    and a box-only query as with this one, bit for bit. The preset may set only the per-query speed fields of
    :data:`refpose_cv.presets.MASK_PRESET_FIELDS`. "": off. Default "fast_masks_spin_cheap64" since the sixteenth
    session (the hypotheses' first iterations at 160 px, refinement's weighted PnP, the spin family of
    ``flip_spin=12`` in the flip check and recheck, its members ranked on a 64 px crop and the best two rated in
    full; benchmarks/RESULTS.md, "Defaults of the sixteenth session"); "fast_masks_spin6r" (the spin family of 6 in
    the recheck only) from the fifteenth, "fast_masks" (no flip recheck) from the fourteenth."""

    def __post_init__(self):
        """Check every field: type (integers are integers, not bools or 8.7), finiteness, range, choices."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "int":
                _check_int(f.name, value)
            elif f.type == "float":
                _check_float(f.name, value)
        for name, low in _LOWER_BOUNDS.items():
            if getattr(self, name) < low:
                raise InputError(f"{name}: expected >= {low:g}, got {getattr(self, name)!r}")
        for name, choices in _CHOICES.items():
            if getattr(self, name) not in choices:
                raise InputError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {getattr(self, name)!r}")
        for name in _FLAGS:
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise InputError(f"{name}: expected True or False, got {getattr(self, name)!r}")
        if not isinstance(self.head_model, str):
            raise InputTypeError(f"head_model: expected a file name or path ('' for the shipped head), "
                                 f"got {self.head_model!r}")
        self.colour_layout_params()  # ColourLayoutParams checks the weight and the grid
        if self.selector_colour_weight and self.selector != "encoder_head":
            raise InputError(f"selector_colour_weight: the colour-layout term re-ranks the encoder_head selector's "
                             f"pairs; expected selector='encoder_head', got {self.selector!r}")
        self._check_model_file("verifier_model", "verifier_v2.onnx")
        self._check_model_file("encoder_model", "appearance_encoder.onnx")
        self._check_model_file("box_segmenter_model", "box_segmenter_v2.onnx")
        self._check_ranges()
        self._check_seeds()
        self.mask_config()  # mask_preset: a known preset of per-query fields, valid on this configuration
        if not 0.0 <= self.flip_refine_min_iou <= 1.0:
            raise InputError(f"flip_refine_min_iou: expected a value in [0, 1], got {self.flip_refine_min_iou!r}")
        if self.flip_measure != "none":
            self.flip_params()  # FlipParams checks the measure, margin and IoU
        elif not (0.0 <= self.flip_min_iou <= 1.0 and self.flip_margin >= 0):
            raise InputError(f"flip_min_iou, flip_margin: expected [0, 1] and >= 0, got {self.flip_min_iou!r}, "
                             f"{self.flip_margin!r}")

    def _check_model_file(self, name: str, example: str) -> None:
        """Field ``name`` names a model file (:func:`check_model_file`)."""
        check_model_file(name, getattr(self, name), example)

    def _model_file(self, name: str):
        """The file of model field ``name`` (:func:`model_file`)."""
        return model_file(getattr(self, name))

    def verifier_path(self):
        """The ``verifier_model`` file: a shipped file for a bare name, else the path (a Path)."""
        return self._model_file("verifier_model")

    def encoder_path(self):
        """The ``encoder_model`` file: a shipped file for a bare name, else the path (a Path)."""
        return self._model_file("encoder_model")

    def evidence_encoder_path(self):
        """The encoder file of the verifier and the final and flip encoder terms: ``encoder_path()`` with
        ``encoder_model_scope="all"``, else the shipped default encoder (a Path)."""
        if self.encoder_model_scope == "all":
            return self.encoder_path()
        from .encoder import default_encoder_path

        return default_encoder_path()

    def box_segmenter_path(self):
        """The ``box_segmenter_model`` file: a shipped file for a bare name, else the path (a Path)."""
        return self._model_file("box_segmenter_model")

    def box_snap_params(self):
        """The :class:`~refpose_cv.boxsnap.SnapParams` of ``box_mask_snap``, or None when it is off."""
        from .boxsnap import SnapParams

        return SnapParams(radius=self.box_mask_snap_radius) if self.box_mask_snap else None

    def _check_ranges(self) -> None:
        """Fields with a range of their own: sizes, weights and ratios."""
        if self.box_mask_snap_radius <= 0:
            raise InputError(f"box_mask_snap_radius: expected a positive radius in crop pixels, "
                             f"got {self.box_mask_snap_radius!r}")
        for name in ("fb_threshold_px", "pnp_reproj_px", "keypoint_reproj_px"):
            if getattr(self, name) <= 0:
                raise InputError(f"{name}: expected a positive number of pixels, got {getattr(self, name)!r}")
        if self.hypothesis_refine_size and not 16 <= self.hypothesis_refine_size <= self.crop_size:
            raise InputError(f"hypothesis_refine_size: expected 0 or a side in [16, crop_size={self.crop_size}] "
                             f"pixels, got {self.hypothesis_refine_size!r}")
        if self.crop_size > MAX_CROP_SIZE:
            raise InputError(f"crop_size: {self.crop_size} px is above the off-screen render limit of {MAX_CROP_SIZE} px")
        if not self.template_distance > 0.5:
            raise InputError(f"template_distance: expected more than 0.5 diameters, got {self.template_distance!r}")
        if self.encoder_input_size % 16:
            raise InputError(f"encoder_input_size: expected a multiple of 16 pixels, got {self.encoder_input_size!r}")
        if not 0.0 <= self.encoder_outside_weight <= 1.0:
            raise InputError(f"encoder_outside_weight: expected a weight in [0, 1], got {self.encoder_outside_weight!r}")
        for name in ("final_encoder_weight", "final_verifier_weight"):
            if getattr(self, name) < 0:
                raise InputError(f"{name}: expected a weight >= 0, got {getattr(self, name)!r}")
        if not 0.0 < self.keypoint_ratio <= 1.0:
            raise InputError(f"keypoint_ratio: expected a ratio in (0, 1], got {self.keypoint_ratio!r}")
        if not 0.0 <= self.box_depth_tolerance < 0.5:
            raise InputError(f"box_depth_tolerance: expected a share in [0, 0.5), got {self.box_depth_tolerance!r}")
        self.depth_polish_params()  # its own checks (DepthPolishParams)
        if not self.refine_flow_sigma > 0:
            raise InputError(f"refine_flow_sigma: expected > 0 crop pixels, got {self.refine_flow_sigma!r}")
        if not 0.0 <= self.silhouette_inward_weight <= 1.0 or not self.silhouette_inward_tol_px >= 0:
            raise InputError(f"silhouette_inward_weight, silhouette_inward_tol_px: expected a weight in [0, 1] and "
                             f">= 0 pixels, got {self.silhouette_inward_weight!r}, {self.silhouette_inward_tol_px!r}")

    def _check_seeds(self) -> None:
        """The fields of ``hypothesis_seeds`` (more seeds ranked by the verifier)."""
        if self.hypothesis_seeds and self.hypothesis_seeds < self.hypotheses:
            raise InputError(f"hypothesis_seeds: expected 0 (off) or at least hypotheses={self.hypotheses} seeds, "
                             f"got {self.hypothesis_seeds!r}")
        if self.hypothesis_seed_pose not in ("candidate", "warp"):
            raise InputError(f"hypothesis_seed_pose: expected 'candidate' or 'warp', got {self.hypothesis_seed_pose!r}")
        if not 0 <= self.hypothesis_seed_keep <= self.hypotheses:
            raise InputError(f"hypothesis_seed_keep: expected 0 to hypotheses={self.hypotheses}, "
                             f"got {self.hypothesis_seed_keep!r}")
        if self.hypothesis_seed_prior_weight < 0:
            raise InputError(f"hypothesis_seed_prior_weight: expected a weight >= 0, "
                             f"got {self.hypothesis_seed_prior_weight!r}")

    def with_(self, **changes) -> "EstimatorConfig":
        """A copy with some fields changed (unknown names raise)."""
        names = {f.name for f in fields(self)}
        unknown = set(changes) - names
        if unknown:
            raise InputError(f"unknown configuration fields: {sorted(unknown)}")
        return replace(self, **changes)

    def mask_config(self) -> "EstimatorConfig":
        """The configuration of a query with a given mask: this one with the fields of ``mask_preset`` set (and
        ``mask_preset`` off); this one itself when ``mask_preset`` is ""."""
        if self.mask_preset == "":
            return self
        from .presets import mask_preset_config

        return mask_preset_config(self.mask_preset, self)

    def template_params(self) -> "TemplateParams":
        """The parameters of the template bank (the one place they are derived)."""
        return TemplateParams(n_templates=self.n_templates, size=self.crop_size, enlarge=self.crop_enlarge,
                              distance_diameters=self.template_distance)

    def coarse_params(self) -> "CoarseParams":
        """The parameters of selection grouping and of the coarse stage (the one place they are derived)."""
        return CoarseParams(n_inplane=self.n_inplane, candidate_limit=self.candidate_limit,
                            hypotheses=self.hypotheses, k=self.k, separation_deg=self.hypothesis_separation_deg,
                            neighbour_deg=self.neighbour_deg, reproj_px=self.pnp_reproj_px,
                            max_points=self.max_pnp_points, fb_check=self.warp_fb_check,
                            match_resolution=self.resolution_render)

    def flip_params(self, check: bool = False) -> "FlipParams":
        """The parameters of the flip rechecks (:func:`refpose_cv.flips.choose_flip`), or with ``check`` of the
        hypotheses' flip check (no spin family unless ``flip_spin_check``); ``flip_measure`` not "none"."""
        from .flips import FlipParams

        spin = self.flip_spin if self.flip_spin_check or not check else 0
        return FlipParams(measure=self.flip_measure, margin=self.flip_margin, min_iou=self.flip_min_iou,
                          hypotheses=self.flip_hypotheses, size=self.flip_size, spin=spin,
                          spin_top=self.flip_spin_top, spin_size=self.flip_spin_size, spin_noise=self.flip_spin_noise)

    def colour_layout_params(self):
        """The :class:`~refpose_cv.selection.colour_layout.ColourLayoutParams` of ``selector_colour_weight``."""
        from .selection.colour_layout import ColourLayoutParams

        return ColourLayoutParams(weight=self.selector_colour_weight, grid=self.selector_colour_grid)

    def depth_polish_params(self):
        """The :class:`~refpose_cv.depth_polish.DepthPolishParams` of ``depth_polish``."""
        from .depth_polish import DepthPolishParams

        return DepthPolishParams(max_change=self.depth_polish_range, margin=self.depth_polish_margin,
                                 truncate_px=self.depth_polish_truncate_px, edges=self.depth_polish_edges,
                                 weight=self.depth_polish_weight)

    def keypoint_params(self) -> "KeypointParams":
        """The parameters of the keypoint hypotheses (the one place they are derived)."""
        return KeypointParams(hypotheses=self.keypoint_hypotheses, descriptor=self.keypoint_descriptor,
                              ratio=self.keypoint_ratio, min_inliers=self.keypoint_min_inliers,
                              reproj_px=self.keypoint_reproj_px)

    def hypothesis_refine_params(self, params: "RefineParams") -> "RefineParams":
        """``params`` (of :meth:`refine_params`) for the competing hypotheses' first iterations: at
        ``hypothesis_refine_size`` pixels, the inlier threshold scaled alike (the same angle on the object)."""
        size = self.hypothesis_refine_size or params.size
        if not self.hypothesis_fb_check:
            params = replace(params, fb_check=False)
        if size == params.size:
            return params
        return replace(params, size=size, reproj_px=params.reproj_px * size / params.size)

    def refine_params(self, *, with_mask: bool) -> "RefineParams":
        """The parameters of refinement, for a query with a known mask (``with_mask``) or a box only."""
        background = self.reference_background
        if not with_mask and self.reference_background_box != "auto":  # box only, no estimated mask
            background = self.reference_background_box
        if background == "auto":
            background = "mean" if with_mask else "query"
        return RefineParams(size=self.crop_size, enlarge=self.refine_enlarge, reproj_px=self.pnp_reproj_px,
                            max_points=self.max_pnp_points, converge_deg=self.converge_deg,
                            converge_rel=self.converge_rel,
                            contour_weight=self.contour_weight if with_mask else self.contour_weight_box,
                            background=background, fill_px=self.reference_fill_px, pnp_solver=self.refine_pnp,
                            pnp_ransac_points=self.refine_pnp_points,
                            pnp_ransac_iterations=self.refine_ransac_iterations,
                            match_resolution=self.resolution_render, pnp_weighted=self.refine_pnp_weighted,
                            pnp_weighted_kernel=self.refine_pnp_weighted_kernel,
                            occlusion_aware=with_mask and self.silhouette_occlusion != "off",
                            occlusion_inward_weight=self.silhouette_inward_weight,
                            occlusion_inward_tol_px=self.silhouette_inward_tol_px,
                            silhouette_slide=self.silhouette_slide == "all"
                            or (with_mask and self.silhouette_slide == "mask"),
                            silhouette_subpixel=with_mask and self.silhouette_subpixel != "off",
                            flow_sigma=float(self.refine_flow_sigma),
                            silhouette_normal=with_mask and self.silhouette_normal == "mask",
                            query_light=self.refine_light == "query" or (with_mask and self.refine_light == "mask"),
                            light_fit=LightFitParams(behind=self.light_fit_behind))

    def estimated_mask_refine_params(self) -> "RefineParams":
        """:meth:`refine_params` for a query whose mask is the estimate of ``box_mask`` / ``mask_iterate``: its
        contour weighs ``box_mask_contour_weight``, and ``silhouette_occlusion`` / ``silhouette_slide`` apply only
        when "all"."""
        params = self.refine_params(with_mask=True)
        if self.reference_background_box != "auto":
            params = replace(params, background=self.reference_background_box)
        return replace(params, contour_weight=self.box_mask_contour_weight,
                       occlusion_aware=self.silhouette_occlusion == "all",
                       silhouette_slide=self.silhouette_slide == "all",
                       silhouette_subpixel=self.silhouette_subpixel == "all", silhouette_normal=False,
                       query_light=self.refine_light == "query")


@dataclass(frozen=True)
class TemplateParams:
    """Parameters of a template bank (:func:`refpose_cv.templates.build_template_bank`); all are in its cache key.

    Derived from :class:`EstimatorConfig` by :meth:`EstimatorConfig.template_params`; the defaults are the
    configuration's.
    """

    n_templates: int = EstimatorConfig.n_templates
    """[N] templates (viewpoints)."""
    size: int = EstimatorConfig.crop_size
    """Side S of the template crops, pixels; must match the query crops."""
    enlarge: float = EstimatorConfig.crop_enlarge
    """Crop side / silhouette box side; must match the query crops."""
    distance_diameters: float = EstimatorConfig.template_distance
    """Camera distance of the renders, in object diameters."""

    def __post_init__(self):
        if int(self.n_templates) < 1 or int(self.size) < 1:
            raise InputError(f"n_templates, size: expected positive integers, got {self.n_templates!r}, {self.size!r}")
        if not float(self.enlarge) >= 1.0 or not float(self.distance_diameters) > 0.5:
            raise InputError(f"enlarge >= 1 and distance_diameters > 0.5 expected, got {self.enlarge!r}, "
                             f"{self.distance_diameters!r}")


@dataclass(frozen=True)
class CoarseParams:
    """Parameters of hypothesis grouping and of the coarse stage (:func:`refpose_cv.coarse.coarse_pose`).

    Derived from :class:`EstimatorConfig` by :meth:`EstimatorConfig.coarse_params`; see the fields there.
    """

    n_inplane: int
    """In-plane angles searched per template."""
    candidate_limit: int
    """Best (angle, template) pairs hypotheses are grouped from."""
    hypotheses: int
    """Coarse hypotheses (groups of candidates)."""
    k: int
    """[k] candidates warped and voted per hypothesis."""
    separation_deg: float
    """Minimum rotation between two hypotheses' seeds, degrees."""
    neighbour_deg: float
    """Candidates within this rotation of a seed may join its group, degrees."""
    reproj_px: float
    """RANSAC inlier threshold of PnP, crop pixels."""
    max_points: int
    """Correspondences sampled for PnP."""
    fb_check: bool = True
    """Forward-backward check of the warping flows."""
    match_resolution: bool = False
    """Degrade each template's appearance to the query crop's resolution (``ImageQuery.upsampling``) before flow."""


@dataclass(frozen=True)
class KeypointParams:
    """Parameters of the keypoint hypotheses (:func:`refpose_cv.keypoints.keypoint_hypotheses`).

    Derived from :class:`EstimatorConfig` by :meth:`EstimatorConfig.keypoint_params`; see the ``keypoint_*``
    fields there.
    """

    hypotheses: int
    """Keypoint poses returned at most (0: none)."""
    descriptor: Literal["sift", "orb", "teblid"]
    """Local feature."""
    ratio: float
    """Ratio test threshold."""
    min_inliers: int
    """Matches a pose needs within ``reproj_px``."""
    reproj_px: float
    """RANSAC inlier threshold, crop pixels."""


@dataclass(frozen=True)
class LightFitParams:
    """Parameters of the query's light fit (:func:`refpose_cv.light_fit.fit_light`); from
    :class:`EstimatorConfig` (``light_fit_behind``).

    behind : "linear" (the fit's first round is linear, and a light from behind is judged on it) or "lit_share"
        (every round shades the pixels the last light left in shadow by the ambient term alone, the fallback's
        shadows at first, and a light is behind when it leaves less than ``min_lit`` of the fit's pixels lit) or
        "search" ("linear", and where its light ends behind, "lit_share", and where that ends behind too, the
        rounds again from the shadows of the one of 16 lights all round whose first round fits best: the clamped
        model is not linear, and from the fallback's shadows the rounds of a light from above or the side often
        end behind; where "linear" holds, its light).
    min_lit : with "lit_share", the share of the fit's pixels a light must leave lit (n . l > 0), in (0, 1].
    """

    behind: Literal["linear", "lit_share", "search"] = "linear"
    min_lit: float = 0.2

    def __post_init__(self):
        if self.behind not in LIGHT_FIT_BEHIND:
            raise InputError(f"behind: expected one of {', '.join(map(repr, LIGHT_FIT_BEHIND))}, got {self.behind!r}")
        _check_float("min_lit", self.min_lit)
        if not 0.0 < self.min_lit <= 1.0:
            raise InputError(f"min_lit: expected in (0, 1], got {self.min_lit!r}")


@dataclass(frozen=True)
class RefineParams:
    """Parameters of classical refinement (:func:`refpose_cv.refine.refine_classical`).

    Derived from :class:`EstimatorConfig` by :meth:`EstimatorConfig.refine_params`; see the fields there.
    """

    size: int
    """Side of the refinement crops, pixels."""
    enlarge: float
    """Crop side / projected-silhouette box side."""
    reproj_px: float
    """RANSAC inlier threshold of PnP, crop pixels."""
    max_points: int
    """Flow correspondences sampled for each PnP."""
    converge_deg: float
    """Stop when the rotation update is below this, degrees (and the translation update below converge_rel)."""
    converge_rel: float
    """Translation update relative to the object's distance below which refinement stops."""
    contour_weight: float
    """Silhouette correspondences as a multiple of the flow correspondences (0 disables)."""
    background: Literal["query", "mean", "black", "query_filled"]
    """What the rendered reference is pasted on before flow (``"auto"`` resolved already)."""
    fill_px: int = 9
    """Dilation (kernel side, crop px) of the region "query_filled" fills (``EstimatorConfig.reference_fill_px``)."""
    subpixel: bool = False
    """Shift each flow correspondence's image point by the rounding of its nearest-neighbour warp, so that the
    pixel and the 3D point it is paired with agree to sub-pixel precision (otherwise +-0.5 px of noise)."""
    pnp_solver: Literal["iterative", "sqpnp"] = "iterative"
    """How RANSAC solves its samples (:attr:`refpose_cv.pnp.RansacParams.solver`)."""
    pnp_ransac_points: int = 0
    """RANSAC on at most this many correspondences (:attr:`refpose_cv.pnp.RansacParams.max_points`; 0: all)."""
    pnp_ransac_iterations: int = 150
    """RANSAC iterations at most (:attr:`refpose_cv.pnp.RansacParams.iterations`)."""
    match_resolution: bool = False
    """Degrade the reference render's appearance to the query crop's resolution when the crop is an enlargement
    (:func:`refpose_cv.resolution.degrade_to`)."""
    pnp_weighted: bool = False
    """Solve each PnP on the unique correspondences with a weight each (the silhouette points' copy count):
    :func:`refpose_cv.pnp_weighted.solve_pnp_weighted` instead of the repeated points' ``solve_pnp``."""
    pnp_weighted_kernel: Literal["epnp", "gauss_newton"] = "epnp"
    """With ``pnp_weighted``: how RANSAC solves a sample (:data:`refpose_cv.pnp_weighted.KERNELS`)."""
    # -- occlusion-aware silhouette term (issue 9, eighth session, branch occl8; refpose_cv.contour.boundary_trust)
    occlusion_aware: bool = False
    """Weight the silhouette matches on the query mask by whether they are the object's own boundary
    (:func:`refpose_cv.contour.boundary_trust`); only where the view has a mask."""
    occlusion_inward_weight: float = 0.25
    """With ``occlusion_aware``: weight of a match that pulls the rendered contour inward (occluder or pose)."""
    occlusion_inward_tol_px: float = 2.0
    """With ``occlusion_aware``: inward offsets up to this many crop pixels count as the object's own."""
    silhouette_slide: bool = False
    """Move each silhouette match along the contour by the flow's motion there
    (:func:`refpose_cv.contour.tangential_motion`)."""
    silhouette_subpixel: bool = False
    """Match the silhouette to the query mask's sub-pixel boundary (:func:`refpose_cv.contour.subpixel_mask_matches`);
    only where the view has a mask (``EstimatorConfig.silhouette_subpixel``)."""
    fb_check: bool = True
    """Flow in both directions with the forward-backward check; False: the forward flow alone, every pixel kept
    (``EstimatorConfig.hypothesis_fb_check``)."""
    flow_sigma: float = 6.0
    """Scale (crop px) of the local contrast normalisation of the flow's two images
    (``EstimatorConfig.refine_flow_sigma``)."""
    silhouette_normal: bool = False
    """Finish each PnP with the silhouette matches along their normals only (:func:`refpose_cv.refine._normal_only`);
    only where the view has a mask (``EstimatorConfig.silhouette_normal``)."""
    query_light: bool = False
    """Shade the reference under the query's light fitted at the first view (:func:`refpose_cv.light_fit.fit_light_at`)
    instead of ``TEMPLATE_LIGHT`` (``EstimatorConfig.refine_light``)."""
    light_fit: LightFitParams = LightFitParams()
    """With ``query_light``: the light fit's parameters (``EstimatorConfig.light_fit_behind``)."""
