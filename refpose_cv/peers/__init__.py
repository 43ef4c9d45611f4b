"""Peer pose estimators with :class:`~refpose_cv.PoseEstimator`'s interface, for benchmarks.

``Line2DEstimator``: LINE-2D template matching (OpenCV contrib ``cv2.linemod.getDefaultLINE()``).
"""

from .line2d import Line2DConfig, Line2DEstimator, Line2DTemplates, build_line2d_templates

__all__ = ["Line2DConfig", "Line2DEstimator", "Line2DTemplates", "build_line2d_templates"]
