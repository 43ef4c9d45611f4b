"""blas_threads: numpy's (and OpenCV's) OpenBLAS on one thread during an estimate, the same poses (fifteenth session)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from refpose_cv import EstimatorConfig, PoseEstimator
from refpose_cv.blas import BlasThreads, limited_blas
from refpose_cv.crop import bbox_from_mask
from refpose_cv.errors import InputError

from helpers import synthetic_query
from test_keypoints import _printed_box


@pytest.fixture()
def blas():
    """The loaded OpenBLAS libraries at 2 threads each (their counts restored after the test)."""
    control = BlasThreads.find()
    if control is None:
        if sys.platform.startswith("linux") and "openblas" in str(np.show_config(mode="dicts")).lower():
            pytest.fail("numpy uses OpenBLAS on Linux, but BlasThreads.find() found none")
        pytest.skip("no OpenBLAS with a thread-count function is loaded")
    before = control.get()
    control.set(2)
    yield control
    control.set(before)


def test_limited_sets_every_library_and_restores_their_counts(blas):
    assert blas.get() == (2,) * len(blas.get())
    with blas.limited(1):
        assert set(blas.get()) == {1}
        with blas.limited(1):  # nested: the inner block restores the outer's count
            assert set(blas.get()) == {1}
        assert set(blas.get()) == {1}
    assert set(blas.get()) == {2}
    with pytest.raises(RuntimeError):
        with blas.limited(1):
            raise RuntimeError("inside")
    assert set(blas.get()) == {2}
    with limited_blas(blas, 0):  # 0: left as it is
        assert set(blas.get()) == {2}
    with limited_blas(None, 1):  # no library: nothing to do
        pass


@pytest.mark.parametrize("threads", [0, -1, True, "2", 1.5, (1,) * 9])
def test_thread_counts_are_validated(blas, threads):
    with pytest.raises(InputError, match="threads: expected"):
        blas.set(threads)


def test_no_libraries_or_no_map_give_none(tmp_path):
    assert BlasThreads.find(str(tmp_path / "missing")) is None
    maps = tmp_path / "maps"
    maps.write_text("7f00-7f01 r-xp 00000000 08:01 1234 /usr/lib/libc.so.6\n7f01-7f02 rw-p 00000000 00:00 0\n")
    assert BlasThreads.find(str(maps)) is None
    with pytest.raises(InputError, match="libraries"):
        BlasThreads([])


@pytest.mark.parametrize("value", [-1, 1.0, True])
def test_blas_threads_field_is_validated(value):
    with pytest.raises(InputError, match="blas_threads"):
        EstimatorConfig(blas_threads=value)


def test_estimate_runs_on_one_blas_thread_with_the_same_poses(renderer, blas, tmp_path, monkeypatch):
    """During estimate and refine (with a mask: the mask preset's twin too, and box only) every library runs on
    one thread, after them the counts before are back; blas_threads=0 leaves them at 2; the poses are the same."""
    box = _printed_box()
    img, K, _, mask = synthetic_query(renderer, box, np.random.default_rng(21))
    seen = []
    import refpose_cv.estimator as estimator_module

    real = estimator_module.refine_classical
    monkeypatch.setattr(estimator_module, "refine_classical",
                        lambda *a, **k: seen.append(blas.get()) or real(*a, **k))
    poses = {}
    for threads in (1, 0):
        seen.clear()
        config = EstimatorConfig(n_templates=32, blas_threads=threads)
        with PoseEstimator(box, config=config, renderer=renderer, cache_dir=tmp_path) as est:
            results = [est.estimate(img, K, bbox=bbox_from_mask(mask), mask=m) for m in (mask, None)]
            results.append(est.refine(img, K, results[0].cam_from_obj, mask=mask))
        assert set(blas.get()) == {2}
        assert seen and all(set(s) == {2 if threads == 0 else 1} for s in seen)
        poses[threads] = [r.cam_from_obj for r in results]
    assert all(np.array_equal(a, b) for a, b in zip(poses[1], poses[0]))
