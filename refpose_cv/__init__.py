"""refpose-cv: torch-free, CPU-first 6D pose estimation of unseen objects (the RefPose pipeline).

Public names are imported lazily so that ``import refpose_cv`` does nothing costly.
"""

from importlib import import_module

__version__ = "0.1.0"

_PUBLIC = {
    "PoseEstimator": "estimator",
    "PoseResult": "estimator",
    "EstimatorConfig": "config",
    "load_mesh": "mesh",
    "Mesh": "mesh",
    "Renderer": "render",
    "Light": "render",
}

__all__ = sorted(_PUBLIC) + ["__version__"]


def __getattr__(name):
    if name in _PUBLIC:
        return getattr(import_module(f".{_PUBLIC[name]}", __name__), name)
    raise AttributeError(f"module 'refpose_cv' has no attribute {name!r}")


def __dir__():
    return __all__
