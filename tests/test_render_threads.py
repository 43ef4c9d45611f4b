"""Issue 8, item 9: a renderer (and an estimator) used from another thread, and GL freed without close()."""

from __future__ import annotations

import gc
import threading
import weakref

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.crop import bbox_from_mask
from refpose_cv.geometry import make_pose
from refpose_cv.render import Renderer

from helpers import synthetic_query

K = np.array([[500.0, 0, 64.0], [0, 500.0, 64.0], [0, 0, 1]])


def _in_thread(fn):
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # reported in the calling thread
            out["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    t.join(120)
    if "error" in out:
        raise out["error"]
    return out["value"]


def test_renderer_built_in_one_thread_renders_in_another(box_mesh):
    with Renderer() as r:
        pose = make_pose(np.eye(3), [0, 0, 400.0])
        # The other thread is the first to render: it creates the mesh's buffers and the framebuffer.
        there = _in_thread(lambda: r.render(box_mesh, pose, K, (128, 128)))
        assert there.mask.sum() > 100
        # And back on the first thread after the other one used it.
        here = r.render(box_mesh, pose, K, (128, 128))
        assert np.array_equal(here.mask, there.mask) and np.array_equal(here.rgb, there.rgb)


def test_estimator_built_in_one_thread_estimates_in_another(renderer, box_mesh, tmp_path):
    img, Kq, T, mask = synthetic_query(renderer, box_mesh, np.random.default_rng(4))
    cfg = EstimatorConfig(n_templates=32, hypotheses=1, refine_iterations=2)
    with PoseEstimator(box_mesh, config=cfg, cache_dir=tmp_path) as est:  # owns a renderer made here
        res = _in_thread(lambda: est.estimate(img, Kq, bbox=bbox_from_mask(mask), mask=mask))
        assert res.success, res.reason
        again = est.estimate(img, Kq, bbox=bbox_from_mask(mask), mask=mask)
        assert np.allclose(again.cam_from_obj, res.cam_from_obj)


def test_concurrent_calls_are_serialised_and_correct(box_mesh):
    with Renderer() as r:
        pose = make_pose(np.eye(3), [0, 0, 400.0])
        want = r.render(box_mesh, pose, K, (96, 96)).geometry
        results, errors = [], []

        def work():
            try:
                for _ in range(5):
                    results.append(np.array_equal(r.render(box_mesh, pose, K, (96, 96)).geometry, want))
            except Exception as exc:
                errors.append(exc)

        threads = [threading.Thread(target=work) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert not errors and len(results) == 20 and all(results)


def test_a_dropped_renderer_is_released_by_its_finaliser(box_mesh):
    r = Renderer()
    r.render(box_mesh, make_pose(np.eye(3), [0, 0, 400.0]), K, (64, 64))
    fin = r._finalizer
    ctx = weakref.ref(r._ctx)
    assert fin.alive
    del r
    gc.collect()
    assert not fin.alive  # the GL objects and the context were released
    assert ctx() is None or ctx().mglo.__class__.__name__ == "InvalidObject"


def test_close_then_drop_runs_the_release_once(box_mesh):
    r = Renderer()
    r.close()
    assert not r._finalizer.alive and r.closed
    r.close()  # twice is fine
    with pytest.raises(Exception, match="after close"):
        r.render(box_mesh, make_pose(np.eye(3), [0, 0, 400.0]), K, (64, 64))


def test_a_dropped_estimator_frees_its_renderer(box_mesh, tmp_path):
    est = PoseEstimator(box_mesh, cache_dir=tmp_path)
    fin = est.renderer._finalizer
    del est
    gc.collect()
    assert not fin.alive


_RASTER_PROBE = """
import os, sys
import numpy as np
from refpose_cv.geometry import make_pose
from refpose_cv.render import Renderer
from helpers import textured_box
threads = None if sys.argv[2] == "none" else int(sys.argv[2])
with Renderer(raster_threads=threads) as r:
    mesh, K = textured_box(), np.array([[500.0, 0, 64.0], [0, 500.0, 64.0], [0, 0, 1]])
    poses = [make_pose(np.eye(3), [0, 0, 400.0]), make_pose(np.diag([1.0, -1, -1]), [10, -5, 380.0])]
    out = r.render_many(mesh, poses, K, (128, 128))
names = [open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")]
np.savez(sys.argv[1], rgb=np.stack([o.rgb for o in out]), geometry=np.stack([o.geometry for o in out]),
         llvmpipe=sum(n.startswith("llvmpipe") for n in names))
"""


def test_raster_threads_draws_on_the_calling_thread_with_the_same_renders(tmp_path):
    # Each in a new process: llvmpipe reads LP_NUM_THREADS once, at the process's first context.
    import os
    import subprocess
    import sys

    from helpers import ROOT

    def probe(name, threads, env_threads):
        env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"}
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "tests")])
        if env_threads is not None:
            env["LP_NUM_THREADS"] = env_threads
        subprocess.run([sys.executable, "-c", _RASTER_PROBE, str(tmp_path / name), threads], env=env, check=True,
                       timeout=120, capture_output=True)
        return np.load(tmp_path / f"{name}.npz")

    own, pool, told = probe("own", "0", None), probe("pool", "none", "2"), probe("told", "0", "2")
    if int(pool["llvmpipe"]) == 0:
        pytest.skip("not Mesa's llvmpipe (no rasteriser threads with LP_NUM_THREADS=2)")
    assert int(own["llvmpipe"]) == 0  # the default draws on the calling thread
    assert int(pool["llvmpipe"]) == 2 and int(told["llvmpipe"]) == 2  # None, and the environment, win
    for key in ("rgb", "geometry"):
        assert np.array_equal(own[key], pool[key])


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2"])
def test_raster_threads_refuses_what_is_not_a_count(bad):
    from refpose_cv.errors import InputError

    with pytest.raises(InputError, match="raster_threads"):
        Renderer(raster_threads=bad)
