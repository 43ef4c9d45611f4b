"""Exceptions raised by refpose-cv.

Every error a user can trigger with bad input is a subclass of :class:`ValueError`
or :class:`TypeError`, and its message names the offending argument, what was
expected and what was given. Two errors concern the use of objects rather than input:
:class:`ClosedError` (a ``ValueError``, as Python's own "I/O operation on closed file")
and :class:`FailedEstimateError` (an ``AttributeError``: the pose attributes of a failed
estimate do not exist, so ``getattr(res, "R", None)`` and ``hasattr`` behave as expected).
"""

__all__ = [
    "RefPoseError",
    "InputError",
    "InputTypeError",
    "MeshError",
    "CameraError",
    "DetectionError",
    "ImageError",
    "DatasetError",
    "RenderError",
    "ClosedError",
    "FailedEstimateError",
]


class RefPoseError(Exception):
    """Base class of every refpose-cv error."""


class InputError(RefPoseError, ValueError):
    """An argument has the right type but an invalid value."""


class InputTypeError(RefPoseError, TypeError):
    """An argument has the wrong type."""


class MeshError(InputError):
    """A mesh is missing, unreadable, empty or degenerate."""


class CameraError(InputError):
    """A camera matrix is not 3x3, not finite, or has a non-positive focal length."""


class DetectionError(InputError):
    """A detection (box or mask) is empty, malformed or outside the image."""


class ImageError(InputError):
    """An image is missing, unreadable, or has the wrong shape or dtype."""


class DatasetError(InputError):
    """A dataset folder or file does not follow the expected (BOP / MegaPose) layout."""


class RenderError(RefPoseError, RuntimeError):
    """The off-screen renderer could not be created or failed."""


class ClosedError(InputError):
    """A renderer, estimator or ONNX session was used after its ``close()``."""


class FailedEstimateError(RefPoseError, AttributeError):
    """A pose attribute (``R``, ``t``, ``rvec``, ``tvec``, ``cam_from_obj``) of a failed estimate was read.

    The message names the failure's reason. Test ``result.success`` (or ``bool(result)``) first.
    """
