"""What runs inside a dask worker for :mod:`refpose_cv.bop.cluster`: the per-worker estimators and the task.

Imported only when a run is given a dask scheduler (this module imports ``distributed``). Each worker holds,
in the :class:`EstimatorPlugin` registered under :data:`PLUGIN_NAME`, one estimator per estimator settings
(the hash of the pickled factory and models folder) and per executor thread (a renderer's GL context belongs
to one thread), built on the first image that needs it and closed when the worker shuts down, so meshes and
templates are loaded once per worker.
"""

from __future__ import annotations

import logging
import threading

from distributed import get_worker
from distributed.diagnostics.plugin import WorkerPlugin

from .run import ImageResult, ImageTask, estimate_image

log = logging.getLogger(__name__)

PLUGIN_NAME = "refpose-cv-estimators"


class EstimatorPlugin(WorkerPlugin):
    """The estimators of one worker, by (settings key, thread id).

    Parameters
    ----------
    opencv_threads : threads OpenCV may use in this worker process (``cv2.setNumThreads``).
    """

    def __init__(self, opencv_threads: int = 1):
        self.opencv_threads = int(opencv_threads)
        self._estimators: dict = {}
        self._lock = threading.Lock()

    def __getstate__(self):  # travels to the workers without its estimators (or its lock)
        return {"opencv_threads": self.opencv_threads}

    def __setstate__(self, state):
        self.__init__(**state)

    def setup(self, worker) -> None:
        import cv2

        cv2.setNumThreads(self.opencv_threads)

    def estimator(self, settings_key: str, estimator_factory, models_dir):
        """This thread's estimator for ``settings_key``, made by ``estimator_factory(models_dir)`` on first use."""
        key = (settings_key, threading.get_ident())
        with self._lock:
            est = self._estimators.get(key)
        if est is None:
            est = estimator_factory(models_dir)
            with self._lock:
                self._estimators[key] = est
        return est

    def teardown(self, worker) -> None:
        with self._lock:
            estimators, self._estimators = list(self._estimators.values()), {}
        for est in estimators:
            try:
                est.close()
            except Exception as exc:  # a GL context current in another thread: the process exit frees it
                log.debug("closing an estimator on worker shutdown: %s", exc)


def estimate_on_worker(task: ImageTask, settings_key: str, estimator_factory, models_dir) -> ImageResult:
    """The dask task of one image: :func:`~refpose_cv.bop.run.estimate_image` with this worker's estimator."""
    plugin = get_worker().plugins[PLUGIN_NAME]
    return estimate_image(task, plugin.estimator(settings_key, estimator_factory, models_dir))
