"""``refpose bop estimate --scheduler``: the images of a BOP run as tasks on a real dask.distributed cluster give
the rows of a run in one process, survive a worker killed mid-run, and resume like the serial runner."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli.main import cli
from refpose_cv.errors import InputError

from helpers import ROOT, spawn_bop_estimate, wait_for_journal

distributed = pytest.importorskip("distributed")

FAST = ["--templates", "32", "--hypotheses", "1", "--iterations", "2"]
N_IMAGES = 6


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """6 small images of 2 procedural objects, 2 per image (12 targets)."""
    ds = tmp_path_factory.mktemp("dask") / "ds"
    res = CliRunner().invoke(cli, ["synth", str(ds), "--procedural", "2", "--images", str(N_IMAGES),
                                   "--objects-per-image", "2", "--width", "240", "--height", "180", "--seed", "9"])
    assert res.exit_code == 0, res.output
    return ds


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("dask_cache"))


@pytest.fixture(scope="module")
def serial(dataset, cache, tmp_path_factory):
    """The rows of the run in one process (which also fills the shared template cache)."""
    out = tmp_path_factory.mktemp("dask_serial") / "serial.csv"
    res = _estimate(dataset, out, cache)
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def cluster():
    """A real LocalCluster of 2 single-threaded worker processes, each image's task allowed to lose 3 workers."""
    import dask

    with dask.config.set({"distributed.scheduler.allowed-failures": 3}):
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                      scheduler_kwargs={"dashboard_address": ":0"}) as c, \
                distributed.Client(c) as client:
            yield c, client


def _estimate(ds, out, cache, *extra):
    return CliRunner().invoke(cli, ["bop", "estimate", str(ds), "--out", str(out), "--cache", cache, *FAST, *extra])


def _rows(csv: Path) -> list:
    """(scene, image, object, score, R, t) of each row, without the time column."""
    return [tuple(line.split(",")[:6]) for line in csv.read_text().splitlines()[1:]]


def _times(csv: Path) -> dict:
    """The time column, per image."""
    out: dict = {}
    for line in csv.read_text().splitlines()[1:]:
        f = line.split(",")
        out.setdefault((f[0], f[1]), set()).add(float(f[6]))
    return out


def test_local_cluster_gives_the_rows_of_a_serial_run(dataset, cache, serial, tmp_path):
    out = tmp_path / "dask.csv"
    res = _estimate(dataset, out, cache, "--scheduler", "local", "--workers", "2")
    assert res.exit_code == 0, res.output
    assert len(_rows(serial)) == 2 * N_IMAGES
    assert _rows(out) == _rows(serial)  # the same rows, scores and poses, in the same order
    times = _times(out)
    assert len(times) == N_IMAGES and all(len(t) == 1 and next(iter(t)) > 0 for t in times.values())
    report = json.loads((tmp_path / "dask.csv.report.json").read_text())
    assert report["complete"] is True and report["n_images_done"] == N_IMAGES and not report["failures"]
    assert not list(tmp_path.glob("dask.csv.partial*"))


def test_a_worker_killed_mid_run_loses_nothing(dataset, cache, serial, cluster, tmp_path):
    c, client = cluster
    before = set(client.scheduler_info()["workers"])
    out = tmp_path / "killed.csv"
    proc = spawn_bop_estimate(dataset, out, cache, *FAST, "--scheduler", c.scheduler_address)
    wait_for_journal(proc, Path(str(out) + ".partial.jsonl"), 1)
    busy = [w for w, tasks in client.processing().items() if tasks]
    assert busy, "no worker was estimating an image when the first one finished"
    try:
        client.run(os._exit, 1, workers=busy[:1], on_error="ignore")
    except Exception:  # the worker died before it could answer
        pass
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert _rows(out) == _rows(serial)
    report = json.loads((tmp_path / "killed.csv.report.json").read_text())
    assert report["complete"] is True and report["n_images_done"] == N_IMAGES and not report["failures"]
    client.wait_for_workers(2, timeout=60)
    after = set(client.scheduler_info()["workers"])
    assert busy[0] not in after and len(after - before) == 1  # that worker died, and its nanny started a new one


def test_a_killed_client_resumes_on_the_cluster(dataset, cache, serial, cluster, tmp_path):
    c, _ = cluster
    out = tmp_path / "res.csv"
    proc = spawn_bop_estimate(dataset, out, cache, *FAST, "--scheduler", c.scheduler_address)
    wait_for_journal(proc, Path(str(out) + ".partial.jsonl"), 1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists() and Path(str(out) + ".partial").is_file()
    res = _estimate(dataset, out, cache, "--scheduler", c.scheduler_address, "--resume")
    assert res.exit_code == 0, res.output
    assert _rows(out) == _rows(serial)
    report = json.loads((tmp_path / "res.csv.report.json").read_text())
    assert report["complete"] is True and report["n_images_resumed"] >= 1 and report["n_images_done"] == N_IMAGES


def test_scheduler_options_are_checked(dataset, tmp_path):
    from refpose_cv.bop.cluster import DaskScheduler

    for extra, what in ((["--workers", "2"], "needs --scheduler local"),
                        (["--scheduler", "somewhere"], "tcp://HOST:8786"),
                        (["--scheduler", "tcp://127.0.0.1:1", "--workers", "2"], "only for a local cluster")):
        res = _estimate(dataset, tmp_path / "x.csv", str(tmp_path / "c"), *extra)
        assert res.exit_code == 2 and what in res.output, res.output
    with pytest.raises(InputError, match="workers"):
        DaskScheduler("local", workers=0)
    with pytest.raises(InputError, match="allowed_failures"):
        DaskScheduler(allowed_failures=-1)


_NO_DASK = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("dask", "distributed"):
            raise ImportError("dask is blocked in this test")
sys.meta_path.insert(0, _Block())
from click.testing import CliRunner
from cli.main import cli
res = CliRunner().invoke(cli, ["bop", "estimate", sys.argv[1], "--out", sys.argv[2], "--scheduler", "local"])
print(res.exit_code)
print(res.output)
"""


def test_without_dask_the_scheduler_option_says_which_extra_to_install(dataset, tmp_path):
    out = subprocess.run([sys.executable, "-c", _NO_DASK, str(dataset), str(tmp_path / "x.csv")], cwd=ROOT,
                         capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    code, _, output = out.stdout.partition("\n")
    assert code == "2" and "pip install 'refpose-cv[dask]'" in output, out.stdout + out.stderr
    assert not (tmp_path / "x.csv").exists()


def test_an_image_that_kills_its_workers_fails_alone(dataset, cache):
    """An image whose task kills every worker it runs on (here: reading it exits the process) becomes a failed
    image once it has killed allowed_failures + 1 workers; the other images are estimated."""
    import functools

    from refpose_cv.bop.cluster import DaskScheduler
    from refpose_cv.bop.dataset import read_bop_dataset
    from refpose_cv.bop.run import ImageTask, _targets_by_image, bop_image_tasks
    from refpose_cv.config import EstimatorConfig
    from refpose_cv.estimator import PoseEstimator

    ds = read_bop_dataset(dataset)
    by_image = _targets_by_image(ds, None)
    tasks = list(bop_image_tasks(ds, by_image, sorted(by_image)[:2]))
    poison = ImageTask("poison", tasks[0].K, functools.partial(os._exit, 3), tasks[0].requests)
    config = EstimatorConfig().with_(n_templates=32, hypotheses=1, refine_iterations=2)
    factory = functools.partial(PoseEstimator.from_bop_models, config=config, cache_dir=cache)
    with DaskScheduler("local", workers=2, allowed_failures=1).open(factory, ds.models_dir) as map_images:
        results = {r.key: r for r in map_images([tasks[0], poison, tasks[1]])}
    assert sorted(results, key=str) == sorted([tasks[0].key, "poison", tasks[1].key], key=str)
    lost = results["poison"]
    assert lost.error and "worker process died while estimating it, on 2 workers" in lost.error
    assert len(lost.records) == 2 and all(not r.success and r.reason == lost.error for r in lost.records)
    for t in tasks:
        assert all(r.success for r in results[t.key].records), results[t.key].records
