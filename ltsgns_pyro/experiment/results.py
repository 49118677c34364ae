"""``results.csv`` of an experiment: one row per (run, method, seed, context type, C, metric), written atomically.

Columns: ``run, method, seed, context_type, C, metric, value``. ``C = 0`` marks a method that uses no context
(the baselines; timings). A run's rows are appended only after its evaluation finished, and a run counts as done
only once its ``done.json`` marker exists, so on resume the rows of unfinished runs are dropped first (no
duplicates after a kill between the append and the marker). Several processes may append to one file
(``ltsgns experiment --workers N``): every read-modify-write holds an ``fcntl.flock`` on ``results.csv.lock``
beside it, and each process writes through a temporary file of its own.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

COLUMNS = ("run", "method", "seed", "context_type", "C", "metric", "value")


def read_results(path: str | os.PathLike) -> list[dict[str, str]]:
    """All rows of a results file (``[]`` when it does not exist)."""
    p = Path(path)
    if not p.exists():
        return []
    with p.open(newline="") as f:
        return list(csv.DictReader(f))


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and ``os.replace`` (a kill leaves old or new).

    The temporary name holds the process id, so processes writing the same path never share one."""
    p = Path(path)
    tmp = p.with_name(f"{p.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, p)


def write_results(path: str | os.PathLike, rows: Iterable[dict]) -> None:
    """Write ``rows`` (dicts with :data:`COLUMNS`) atomically."""
    p = Path(path)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r[k] for k in COLUMNS})
    write_text_atomic(p, buf.getvalue())


@contextlib.contextmanager
def results_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive ``fcntl.flock`` on ``{path}.lock`` (blocks until no other process holds it)."""
    p = Path(path)
    with open(p.with_name(p.name + ".lock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def append_results(path: str | os.PathLike, rows: Iterable[dict]) -> None:
    """Append ``rows`` (rewriting the file atomically, so a kill leaves either the old or the new file),
    under :func:`results_lock`, so concurrent appends from several processes lose no rows."""
    rows = list(rows)
    with results_lock(path):
        write_results(path, [*read_results(path), *rows])


def keep_runs(path: str | os.PathLike, done: set[str]) -> int:
    """Drop rows of runs not in ``done``; returns how many were dropped."""
    with results_lock(path):
        rows = read_results(path)
        kept = [r for r in rows if r["run"] in done]
        if len(kept) != len(rows):
            write_results(path, kept)
    return len(rows) - len(kept)


def sort_runs(path: str | os.PathLike, order: list[str]) -> None:
    """Rewrite the file with its rows grouped by run in ``order`` (a stable sort: a run's rows keep their
    order), so rows appended in completion order by parallel workers read as a one-process run's file."""
    rank = {k: i for i, k in enumerate(order)}
    with results_lock(path):
        rows = read_results(path)
        ordered = sorted(rows, key=lambda r: rank.get(r["run"], len(rank)))
        if ordered != rows:
            write_results(path, ordered)
