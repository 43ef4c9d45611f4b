"""The journal of a BOP run: what is finished, kept on disk image by image, so that nothing is lost.

Beside the results file ``OUT`` a running :func:`~refpose_cv.bop.run.run_bop_estimation` keeps

- ``OUT.partial``: a BOP19 CSV of the rows of the finished images, appended and flushed after every image;
- ``OUT.partial.jsonl``: a first line with the run's settings, then one line per finished image (its key, its
  number of rows, its failures and stage timings), appended after that image's rows.

A line reaches ``OUT.partial.jsonl`` only after the image's rows are in ``OUT.partial``, so an image is finished
exactly when its journal line is there and the CSV holds as many of its rows; a process killed in the middle of
a write leaves a torn last line, which is ignored (that image is estimated again). Data is flushed to the
operating system, which keeps it when the process is killed (not on a power cut). An interrupted run (SIGINT,
SIGTERM) also leaves ``OUT.partial.report.json``. ``OUT`` and ``OUT.report.json`` are written only when the run
completes, and then the journal is removed: they always describe a finished run.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Mapping, Sequence

from ..atomic import write_json_atomic, write_text_atomic
from ..errors import InputError
from .results import RESULTS_HEADER, ResultsError, _format_row, _parse_line, read_bop_results

log = logging.getLogger(__name__)


def jsonable(value):
    """``value`` as it reads back from JSON (tuples become lists, unknown objects their ``str``)."""
    return json.loads(json.dumps(value, default=str))


def report_path(out_csv) -> Path:
    """``OUT.report.json``: the report of the run that wrote ``OUT``."""
    return Path(str(out_csv) + ".report.json")


def write_json(path, data: Mapping) -> Path:
    """Write ``data`` atomically as JSON."""
    return write_json_atomic(path, jsonable(dict(data)))


def _read_rows(path: Path) -> dict:
    """Rows of a partial CSV grouped by (scene_id, im_id), file order kept; unreadable lines are skipped."""
    out: dict = {}
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for n, line in enumerate(fh, start=1):
            line = line.strip()
            if not line or line.replace(" ", "") == RESULTS_HEADER:
                continue
            try:
                e = _parse_line(line, f"{path} line {n}")
            except ResultsError:
                log.info("%s line %d is incomplete (an interrupted write); ignored", path, n)
                continue
            out.setdefault((e.scene_id, e.im_id), []).append(e)
    return out


def _read_log(path: Path) -> tuple:
    """(settings, {key: (n_rows, failures, timings)}) of a journal; reading stops at a torn line."""
    settings, entries = None, {}
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for line in fh:
            try:
                item = json.loads(line)
                if settings is None:
                    settings = item["settings"]
                    continue
                entries[tuple(item["key"])] = (int(item["n_rows"]), item["failures"], item["timings"])
            except (ValueError, TypeError, KeyError):
                break  # the last line of a killed write
    return settings, entries


class Journal:
    """Writer (and, on resume, reader) of a run's journal. Use :meth:`start`, then :meth:`add` per image."""

    def __init__(self, out_csv, settings: Mapping):
        self.final = Path(out_csv)
        self.partial = Path(str(out_csv) + ".partial")
        self.log_path = Path(str(out_csv) + ".partial.jsonl")
        self.report = Path(str(out_csv) + ".partial.report.json")
        self.settings = jsonable(dict(settings))
        self._csv = self._log = None

    def _resumed(self, keys: Sequence) -> dict:
        """Finished images of an earlier run: {key: (rows, failures, timings)}."""
        wanted = set(keys)
        if self.partial.is_file() and self.log_path.is_file():
            settings, entries = _read_log(self.log_path)
            if settings != self.settings:
                diff = sorted(k for k in set(settings or {}) | set(self.settings)
                              if (settings or {}).get(k) != self.settings.get(k))
                raise InputError(f"resume: {self.log_path} was written by a run with other settings ({', '.join(diff)}); "
                                 "run with the same settings, or without --resume to start over")
            rows = _read_rows(self.partial)
            return {k: (rows.get(k, []), f, t) for k, (n, f, t) in entries.items()
                    if k in wanted and len(rows.get(k, [])) == n}
        if self.final.is_file():
            log.info("resume: no journal; the images with rows in %s are kept, the others estimated", self.final)
            try:
                rows = read_bop_results(self.final)
            except ResultsError as exc:
                raise InputError(f"resume: cannot read {self.final}: {exc}") from exc
            by_key: dict = {}
            for e in rows:
                by_key.setdefault((e.scene_id, e.im_id), []).append(e)
            return {k: (v, [], []) for k, v in by_key.items() if k in wanted}
        log.info("resume: nothing to resume next to %s; starting from the beginning", self.final)
        return {}

    def start(self, *, resume: bool, keys: Sequence) -> dict:
        """Open the journal (rewritten with what is kept) and return the finished images, by key."""
        done = self._resumed(keys) if resume else {}
        self.report.unlink(missing_ok=True)  # an interrupted run's report is stale once a new run starts
        if not resume and self.partial.exists():
            log.warning("%s: a journal of an interrupted run is there; starting over (use resume to continue it)",
                        self.partial)
        order = [k for k in keys if k in done]
        write_text_atomic(self.partial, "\n".join([RESULTS_HEADER] + [_format_row(e) for k in order
                                                                         for e in done[k][0]]) + "\n")
        lines = [json.dumps({"settings": self.settings})]
        lines += [self._entry(k, *done[k]) for k in order]
        write_text_atomic(self.log_path, "\n".join(lines) + "\n")
        self._csv = open(self.partial, "a", encoding="utf-8")
        self._log = open(self.log_path, "a", encoding="utf-8")
        return {k: done[k] for k in order}

    @staticmethod
    def _entry(key, rows, failures, timings) -> str:
        return json.dumps(jsonable({"key": list(key), "n_rows": len(rows), "failures": failures, "timings": timings}))

    def add(self, key, rows: Sequence, failures: Sequence, timings: Sequence) -> None:
        """Record one finished image: its rows first, then its journal line, each flushed."""
        if rows:
            self._csv.write("".join(_format_row(e) + "\n" for e in rows))
        self._csv.flush()
        self._log.write(self._entry(key, rows, failures, timings) + "\n")
        self._log.flush()

    def write_report(self, data: Mapping) -> Path:
        """The report of an interrupted run, ``OUT.partial.report.json`` (``OUT.report.json`` stays the complete
        run's)."""
        return write_json(self.report, data)

    def close(self) -> None:
        for fh in (self._csv, self._log):
            if fh is not None:
                fh.close()
        self._csv = self._log = None

    def remove(self) -> None:
        """Delete the journal (after the final results file was written)."""
        self.close()
        for p in (self.partial, self.log_path, self.report):
            try:
                os.unlink(p)
            except FileNotFoundError:
                pass
