"""Kill ``refpose bop estimate`` with SIGKILL at random points, resume, and compare with an uninterrupted run.

    python benchmarks/resume_check.py DATASET_DIR OUT_DIR [--kills 5] [--seed 0] [--cache DIR] [-- OPTIONS...]

1. An uninterrupted run writes ``OUT_DIR/reference.csv`` (kept when there; its per-image times set the range
   of the kill times).
2. ``OUT_DIR/resumed.csv`` is started, then killed with SIGKILL after a random delay, ``--kills`` times, each
   restart with ``--resume``; when a run finishes before its kill, the whole sequence starts again from nothing
   (so the result always comes from exactly ``--kills`` interruptions and one last resume).
3. A last ``--resume`` run completes it.
4. The two CSVs are compared: the same rows in the same order (scene, image, object, score, R, t; not the time
   column), each (scene, image, object, pose) once. Prints a JSON summary; exit status 1 on any difference.

OPTIONS are passed to every ``bop estimate`` run (e.g. ``--templates 32 --hypotheses 1``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _command(dataset, out, cache, options, resume: bool) -> list:
    cmd = [sys.executable, "-m", "cli", "bop", "estimate", str(dataset), "--out", str(out), "--cache", str(cache),
           *options]
    return cmd + (["--resume"] if resume else [])


def _run(cmd) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, env=_env(), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _journalled(out: Path) -> int:
    path = Path(str(out) + ".partial.jsonl")
    return max(0, len(path.read_text().splitlines()) - 1) if path.is_file() else 0


def _kill_after(cmd, delay: float, out: Path) -> dict:
    """Start ``cmd``, SIGKILL it after ``delay`` s; what was journalled before and after, or None if it finished."""
    before = _journalled(out)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=delay)
        return None  # it finished first
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    return {"delay_s": round(delay, 2), "images_journalled_before": before, "images_journalled_at_kill": _journalled(out),
            "final_csv_exists": out.exists()}


def _rows(csv: Path) -> list:
    return [tuple(line.split(",")[:6]) for line in csv.read_text().splitlines()[1:]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("out_dir")
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default=None, help="template cache (default OUT_DIR/cache)")
    ap.add_argument("--min-delay", type=float, default=3.0, help="seconds; start-up (imports, GL) takes some")
    ap.add_argument("--reach", type=float, default=0.5,
                    help="each kill falls at a uniform time in [MIN_DELAY, MIN_DELAY + REACH x the work left]")
    ap.add_argument("--new-reference", action="store_true", help="rerun the reference even if OUT_DIR has one")
    argv = list(sys.argv[1:] if argv is None else argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    a, options = ap.parse_args(argv[:cut]), argv[cut + 1 :]  # after --: options of bop estimate
    out_dir = Path(a.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cache = Path(a.cache) if a.cache else out_dir / "cache"
    ref, out = out_dir / "reference.csv", out_dir / "resumed.csv"
    for p in out_dir.glob(out.name + "*"):  # the results, report and journal of an earlier check
        p.unlink()
    if not ref.is_file() or a.new_reference:
        _run(_command(a.dataset, ref, cache, options, False))  # also fills the template cache
    n_images = json.loads(Path(str(ref) + ".report.json").read_text())["n_images"]
    ref_wall = sum({r[:2]: float(line.split(",")[6]) for r, line in
                    zip(_rows(ref), ref.read_text().splitlines()[1:])}.values())  # seconds of estimation
    rng = np.random.default_rng(a.seed)
    kills, attempts, finished_first = [], 0, 0
    while len(kills) < a.kills and attempts < 4 * a.kills:
        attempts += 1
        left = ref_wall * (1.0 - _journalled(out) / max(1, n_images))
        delay = float(rng.uniform(a.min_delay, a.min_delay + a.reach * left))
        k = _kill_after(_command(a.dataset, out, cache, options, resume=bool(kills) or attempts > 1), delay, out)
        if k is None:  # finished before its kill: start the interrupted run again from nothing
            finished_first += 1
            for p in out_dir.glob(out.name + "*"):
                p.unlink()
            kills = []
            continue
        kills.append(k)
    final_wall = _run(_command(a.dataset, out, cache, options, True))
    ref_rows, got = _rows(ref), _rows(out)
    report = json.loads(Path(str(out) + ".report.json").read_text())
    summary = {"reference_rows": len(ref_rows), "resumed_rows": len(got), "identical": got == ref_rows,
               "duplicates": len(got) - len(set(got)), "reference_image_seconds": round(ref_wall, 1),
               "final_resume_wall_s": round(final_wall, 1), "kills": kills,
               "runs_that_finished_before_their_kill": finished_first,
               "final_report": {k: report[k] for k in ("complete", "n_images", "n_images_done", "n_images_resumed",
                                                        "n_estimates")},
               "failures_reference": len(json.loads(Path(str(ref) + ".report.json").read_text())["failures"]),
               "failures_resumed": len(report["failures"])}
    print(json.dumps(summary, indent=2))
    return 0 if summary["identical"] and not summary["duplicates"] and report["complete"] else 1


if __name__ == "__main__":
    sys.exit(main())
