"""Images of a BOP run as tasks on a ``dask.distributed`` cluster (the optional extra ``refpose-cv[dask]``).

:func:`~refpose_cv.bop.run.run_bop_estimation` takes a :class:`DaskScheduler` as its ``scheduler``; nothing
else of the run changes. Each image is one task running :func:`~refpose_cv.bop.run.estimate_image` on a
worker, with that worker's estimator (one per estimator settings, kept by a worker plugin, so meshes and
templates are loaded once per worker; a ``cache_dir`` given to the estimator is shared by every worker that
sees the folder). Results come back to this process as they finish and are journalled here, so ``resume``
and interruption work as in one process; the results file is written in the run's own image order, so it
holds the same rows as a run in one process.

A worker that dies (killed, out of memory) loses only its running task, which the scheduler gives to another
worker; an image whose task has lost ``allowed_failures`` workers becomes a failed image of the run.

``dask`` is imported only when :meth:`DaskScheduler.open` runs.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import pickle
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Optional

from ..errors import InputError, InputTypeError
from .run import DetectionRecord, ImageResult, ImageTask

__all__ = ["DaskScheduler", "LOCAL", "require_distributed"]

log = logging.getLogger(__name__)

LOCAL = "local"
"""The scheduler address that starts a ``LocalCluster`` on this machine."""


def require_distributed():
    """``distributed``, or an InputError saying which extra to install."""
    try:
        import distributed
    except ImportError as exc:
        raise InputError("scheduler: running on a dask cluster needs the optional dask extra: "
                         "pip install 'refpose-cv[dask]' (dask[distributed])") from exc
    return distributed


@dataclass(frozen=True)
class DaskScheduler:
    """Where and how the images of a run are estimated on dask."""

    address: str = LOCAL
    """``"local"``: start a ``LocalCluster`` here; else a scheduler address (``tcp://HOST:8786``)."""
    workers: Optional[int] = None
    """Worker processes of the local cluster, one thread each (default: the CPU count); None with an address."""
    allowed_failures: int = 3
    """Workers an image's task may lose (the worker dies under it) before the image fails (local cluster only;
    a remote scheduler keeps its own ``distributed.scheduler.allowed-failures``)."""
    opencv_threads: int = 1
    """Threads OpenCV may use in each worker process."""

    def __post_init__(self):
        if not isinstance(self.address, str):
            raise InputTypeError(f"address: expected 'local' or a scheduler address, got {type(self.address).__name__}")
        if self.address != LOCAL and "://" not in self.address:
            raise InputError(f"scheduler: expected 'local' or an address such as tcp://HOST:8786, got {self.address!r}")
        if self.workers is not None:
            if self.address != LOCAL:
                raise InputError(f"workers: only for a local cluster; the workers of {self.address} are its own")
            if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
                raise InputError(f"workers: expected an integer >= 1, got {self.workers!r}")
        for name in ("allowed_failures", "opencv_threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if name == "allowed_failures" else 1):
                raise InputError(f"{name}: expected a non-negative integer, got {value!r}")

    @contextlib.contextmanager
    def _client(self):
        distributed = require_distributed()
        if self.address != LOCAL:
            with distributed.Client(self.address) as client:
                yield client
            return
        import dask

        n = self.workers or os.cpu_count() or 1
        with dask.config.set({"distributed.scheduler.allowed-failures": self.allowed_failures}):
            # no dashboard; the scheduler's HTTP endpoints on a free port, not 8787 (other clusters may hold it)
            with distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                          scheduler_kwargs={"dashboard_address": ":0"}) as cluster, \
                    distributed.Client(cluster) as client:
                yield client

    @contextlib.contextmanager
    def open(self, estimator_factory: Callable, models_dir) -> Iterator[Callable]:
        """Connect (or start the local cluster) and yield ``map_images(tasks, *, progress, total)``, an iterator of
        :class:`~refpose_cv.bop.run.ImageResult` in the order the images finish.

        ``estimator_factory`` and the tasks must pickle; the factory runs on the workers.
        """
        from ._dask_worker import PLUGIN_NAME, EstimatorPlugin

        try:
            settings_key = hashlib.sha256(pickle.dumps((estimator_factory, str(models_dir)))).hexdigest()
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            raise InputTypeError(f"estimator_factory: must pickle to run on dask workers ({exc})") from exc
        with self._client() as client:
            client.register_plugin(EstimatorPlugin(self.opencv_threads), name=PLUGIN_NAME)
            log.info("dask: %s, %d workers", client.scheduler.address, len(client.scheduler_info()["workers"]))
            yield functools.partial(_map_images, client, (settings_key, estimator_factory, str(models_dir)))


def _map_images(client, job: tuple, tasks: Iterable[ImageTask], *, progress: bool = False,
                total: Optional[int] = None) -> Iterator[ImageResult]:
    """Submit every task, then yield the results as they finish; the unfinished are cancelled when the consumer
    stops (an interruption)."""
    from distributed import as_completed
    from distributed.scheduler import KilledWorker
    from tqdm import tqdm

    from ._dask_worker import estimate_on_worker

    futures = {}
    for task in tasks:
        futures[client.submit(estimate_on_worker, task, *job, pure=False)] = task
    try:
        with tqdm(total=total if total is not None else len(futures), desc="images", unit="img",
                  disable=not progress) as bar:
            for fut in as_completed(list(futures)):
                task = futures.pop(fut)
                try:
                    res = fut.result()
                except KilledWorker as exc:  # the image kept killing its workers: a failure of that image
                    res = _lost_image(task, f"the worker process died while estimating it, on "
                                            f"{exc.allowed_failures + 1} workers")
                bar.update(1)
                yield res
    finally:
        if futures:
            client.cancel(list(futures))


def _lost_image(task: ImageTask, reason: str) -> ImageResult:
    """The failed result of an image whose task could not be run."""
    records = tuple(DetectionRecord(task.key, r.obj_id, reason=reason, image_seconds=0.0) for r in task.requests)
    return ImageResult(task.key, task.K, records, 0.0, reason)
