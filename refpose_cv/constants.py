"""Named constants of the pipeline, in one place.

Tunable stage parameters live in :class:`~refpose_cv.config.EstimatorConfig` (and travel to the stages as
:class:`~refpose_cv.config.CoarseParams` / :class:`~refpose_cv.config.RefineParams`). What is here are the
fixed choices of the implementation that used to be literals in the code: image-processing thresholds, kernel
sizes, and the defaults of the synthetic data. Several of them shape the cached templates;
:func:`refpose_cv.templates.cache_key` hashes those by value, so changing one invalidates the cache.
"""

from __future__ import annotations

__all__ = [
    "SCORE_CANNY_THRESHOLDS",
    "CONTOUR_CANNY_THRESHOLDS",
    "LINE2D_CANNY_THRESHOLDS",
    "RIM_ERODE_PX",
    "BACKGROUND_RING_PX",
    "TEMPLATE_CROP_FOCAL_PX",
    "TEMPLATE_CROP_MAX_VERTICES",
    "SYNTH_DIAMETER_RANGE_MM",
    "FOCAL_RANGE",
    "MAX_BOX_TO_IMAGE",
    "DEPTH_RANGE",
    "MAX_CROP_SIZE",
    "KEYPOINT_MAX_TEMPLATE",
    "KEYPOINT_MAX_QUERY",
    "KEYPOINT_TEMPLATE_ERODE_PX",
    "KEYPOINT_KNN",
    "KEYPOINT_SAME_POINT_DIAMETERS",
    "KEYPOINT_VIEW_NEIGHBOUR_DEG",
    "KEYPOINT_RANSAC_ITERATIONS",
    "KEYPOINT_MIN_MATCHES",
    "KEYPOINT_BATCH",
    "KEYPOINT_PLANAR_RATIO",
]

SCORE_CANNY_THRESHOLDS = (40, 100)
"""(low, high) hysteresis thresholds of Canny in the render-and-compare score (:mod:`refpose_cv.scoring`),
on a uint8 image blurred with sigma 1 px."""

CONTOUR_CANNY_THRESHOLDS = (30, 80)
"""(low, high) Canny thresholds of the query edges sought by the silhouette correspondences when only a box is
known (:func:`refpose_cv.contour.query_edges`, sigma 1.2 px blur): lower than the score's, since a missed
outline costs more there than a spurious edge."""

LINE2D_CANNY_THRESHOLDS = (40, 100)
"""(low, high) Canny thresholds of the LINE-2D peer's chamfer refinement without a mask."""

RIM_ERODE_PX = 5
"""Side (px) of the square kernel eroding the rendered reference's mask in refinement: flow on the rim
(within about 2 px of the silhouette) mixes object and background and is not used."""

BACKGROUND_RING_PX = 15
"""Side (px) of the square kernel dilating the reference's mask to find the ring of query pixels whose mean
colour fills the reference's background (``reference_background="mean"``)."""

TEMPLATE_CROP_FOCAL_PX = 1000.0
"""Focal length (px) of the virtual camera at which template silhouettes are framed into their crops."""

TEMPLATE_CROP_MAX_VERTICES = 20000
"""Mesh vertices projected (at most, evenly subsampled) to frame each template crop."""

SYNTH_DIAMETER_RANGE_MM = (60.0, 250.0)
"""Default range (mm) of the diameters synthetic objects are rescaled to (training data, benchmark sets,
``refpose synth``)."""


# -- input validation and the plausibility of results (issue 8) -----------------------------------

FOCAL_RANGE = (1e-3, 1e7)
"""Plausible focal lengths (fx, fy), as multiples of the image's larger side in pixels
(:func:`refpose_cv.geometry.validate_K`): a K in metres, or for another resolution, falls outside."""

MAX_BOX_TO_IMAGE = 4.0
"""A detection box wider than this many image widths (or taller than this many heights) is rejected
(:func:`refpose_cv.estimator.validate_query`): a box that large is in another image's pixels or format."""

DEPTH_RANGE = (0.1, 100.0)
"""Plausible depth t_z of a result as multiples of the distance implied by its box, focal length x mesh
diameter / box side (:mod:`refpose_cv.plausibility`)."""

MAX_CROP_SIZE = 4096
"""Largest crop side (px) of :class:`~refpose_cv.config.EstimatorConfig`. Crops are rendered into GL
renderbuffers; 4096 is within what OpenGL 3.3 drivers provide in practice (llvmpipe: 16384), and a larger
crop is a typo rather than a wish for more detail."""


# -- keypoint hypotheses (issue 9 item 3, refpose_cv.keypoints) ------------------------------------

KEYPOINT_MAX_TEMPLATE = 300
"""Keypoints kept per template render (the strongest; SIFT/ORB ``nfeatures``)."""

KEYPOINT_MAX_QUERY = 1000
"""Keypoints kept in the query crop."""

KEYPOINT_TEMPLATE_ERODE_PX = 2
"""Keypoints of a template closer than this to its silhouette are dropped: their descriptor sees the black
background of the render, which a query never shows."""

KEYPOINT_KNN = 8
"""Nearest template descriptors searched per query keypoint, among which the ratio test looks for the
nearest one of another object point."""

KEYPOINT_SAME_POINT_DIAMETERS = 0.05
"""Template keypoints closer than this (x mesh diameter) in the object frame are the same object point seen
from neighbouring templates."""

KEYPOINT_VIEW_NEIGHBOUR_DEG = 40.0
"""Templates whose viewing directions are within this angle form the neighbourhood whose matches are solved
together; two kept hypotheses differ by at least half of it in rotation."""

KEYPOINT_RANSAC_ITERATIONS = 1000
"""RANSAC iterations of each keypoint PnP (matches have more outliers than warped geometry)."""

KEYPOINT_MIN_MATCHES = 8
"""Fewer matches than this (or keypoints in the query) gives no keypoint hypothesis."""

KEYPOINT_BATCH = 16
"""Templates rendered per batch while extracting the bank's keypoints."""

KEYPOINT_PLANAR_RATIO = 0.05
"""Inlier object points whose smallest principal spread is under this fraction of their largest are planar,
and the two IPPE solutions of the plane join RANSAC's pose (:func:`refpose_cv.keypoints._pnp_group`)."""
