"""Threads over the hypotheses (``EstimatorConfig.workers``): a pool whose threads hold their own flow estimators.

OpenCV's optical flow, remapping and PnP release the GIL, so two hypotheses' warps, flows and PnPs can run at
once on two cores. What is never shared between threads, so that a result does not depend on the scheduling:

- a DIS instance (it keeps its buffers): :meth:`WorkerPool.flow` gives each thread its own;
- a numpy Generator: a job either gets its own stream or its draws are made before, in the serial order;
- OpenCV's RANSAC seed: it is thread-local in OpenCV, and every :func:`~refpose_cv.pnp.solve_pnp` sets it in
  the thread that runs it.

The renderer serialises its calls under its own lock (its GL context is made current per call), so workers may
render; the callers here render on the calling thread where the order of a memo matters.
"""

from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Iterable

from .closing import Closing
from .errors import InputError
from .flow import FlowEstimator

__all__ = ["WorkerPool", "ConcurrentFlow"]


class WorkerPool(Closing):
    """``workers`` threads (>= 2) running jobs (order-preserving maps, jobs started ahead) and one side thread for
    short jobs; :meth:`close` (or ``with``) stops them."""

    def __init__(self, workers: int):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 2:
            raise InputError(f"workers: expected an integer >= 2 for a pool, got {workers!r}")
        self.workers = workers
        self._executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="refpose-worker")
        # Short jobs of the calling thread (a backward flow) get a thread of their own, so that they never wait
        # behind the jobs computed ahead in the pool.
        self._side = ThreadPoolExecutor(max_workers=1, thread_name_prefix="refpose-side")
        self._local = threading.local()

    def flow(self, like: FlowEstimator) -> FlowEstimator:
        """The calling thread's own flow estimator with the settings of ``like`` (made on first use)."""
        flows = self._local.__dict__.setdefault("flows", {})
        key = (like.preset, like.fb_threshold_px, like.method)
        if key not in flows:
            flows[key] = FlowEstimator(preset=like.preset, fb_threshold_px=like.fb_threshold_px, method=like.method)
        return flows[key]

    def in_worker(self) -> bool:
        """Whether the calling thread is one of the pool's (a job must not wait on another job of the pool)."""
        return getattr(self._local, "worker", False)

    def ahead(self, fn: Callable) -> Future:
        """Start ``fn()`` in a pool thread (in submission order); its Future."""
        return self._executor.submit(self._as_worker, fn)

    def side(self, fn: Callable) -> Future:
        """Run the short job ``fn()`` in the side thread (never queued behind :meth:`ahead` jobs); its Future."""
        return self._side.submit(self._as_worker, fn)

    def _as_worker(self, fn: Callable):
        self._local.worker = True
        return fn()

    def map(self, fn: Callable, items: Iterable) -> list:
        """``[fn(x) for x in items]`` computed in the pool's threads; the first exception raised is re-raised."""
        return list(self._executor.map(lambda x: self._as_worker(lambda: fn(x)), list(items)))

    def close(self) -> None:
        """Wait for running jobs and stop the threads. Safe to call twice."""
        self._executor.shutdown(wait=True)
        self._side.shutdown(wait=True)


class ConcurrentFlow:
    """A :class:`~refpose_cv.flow.FlowEstimator` whose :meth:`flow_checked` computes the backward flow in a pool
    thread while the calling thread computes the forward one (the same two flows, the same check). Called from a
    pool thread, it computes both there, one after the other. Other attributes are the wrapped estimator's."""

    def __init__(self, flow: FlowEstimator, pool: WorkerPool):
        self._flow, self._pool = flow, pool

    def __getattr__(self, name):
        return getattr(self._flow, name)

    def flow_checked(self, a, b) -> tuple:
        """Flow a -> b (H, W, 2) float32 and its (H, W) bool forward-backward mask (``FlowEstimator.flow_checked``)."""
        if self._pool.in_worker():
            return self._pool.flow(self._flow).flow_checked(a, b)
        back = self._pool.side(lambda: self._pool.flow(self._flow).flow(b, a))
        f_ab = self._flow.flow(a, b)
        return f_ab, self._flow.consistent(f_ab, back.result())
