"""``results.csv`` of an experiment: one row per (run, method, seed, context type, C, metric), written atomically.

Columns: ``run, method, seed, context_type, C, metric, value``. ``C = 0`` marks a method that uses no context
(the baselines; timings). A run's rows are appended only after its evaluation finished, and a run counts as done
only once its ``done.json`` marker exists, so on resume the rows of unfinished runs are dropped first (no
duplicates after a kill between the append and the marker).
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable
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
    """Write ``text`` to ``path`` through a temporary file and ``os.replace`` (a kill leaves old or new)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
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


def append_results(path: str | os.PathLike, rows: Iterable[dict]) -> None:
    """Append ``rows`` (rewriting the file atomically, so a kill leaves either the old or the new file)."""
    write_results(path, [*read_results(path), *rows])


def keep_runs(path: str | os.PathLike, done: set[str]) -> int:
    """Drop rows of runs not in ``done``; returns how many were dropped."""
    rows = read_results(path)
    kept = [r for r in rows if r["run"] in done]
    if len(kept) != len(rows):
        write_results(path, kept)
    return len(rows) - len(kept)
