"""BOP benchmark support: dataset reading, BOP19 results files, pose errors and the BOP19 evaluation.

Public names are imported lazily, so ``import refpose_cv.bop`` reads nothing and imports no renderer.
"""

from importlib import import_module

_PUBLIC = {
    # dataset.py
    "BopDataset": "dataset",
    "BopScene": "dataset",
    "BopImage": "dataset",
    "BopTarget": "dataset",
    "GtInstance": "dataset",
    "ModelInfo": "dataset",
    "CameraInfo": "dataset",
    "read_bop_dataset": "dataset",
    "read_targets": "dataset",
    "targets_from_gt": "dataset",
    # results.py
    "PoseEstimate": "results",
    "ResultsError": "results",
    "read_bop_results": "results",
    "write_bop_results": "results",
    "mean_time_per_image": "results",
    # symmetry.py
    "get_symmetry_transformations": "symmetry",
    "ContinuousSymmetry": "symmetry",
    # pose_error.py
    "mssd": "pose_error",
    "mspd": "pose_error",
    "add": "pose_error",
    "adi": "pose_error",
    "re": "pose_error",
    "te": "pose_error",
    "vsd": "pose_error",
    "vsd_render": "pose_error",
    "VsdParams": "pose_error",
    # evaluate.py
    "Bop19Config": "evaluate",
    "Bop19Scores": "evaluate",
    "evaluate_bop19": "evaluate",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name):
    if name in _PUBLIC:
        return getattr(import_module(f".{_PUBLIC[name]}", __name__), name)
    raise AttributeError(f"module 'refpose_cv.bop' has no attribute {name!r}")


def __dir__():
    return __all__
