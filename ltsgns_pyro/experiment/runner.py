"""Run an experiment grid into ``OUT`` (``ltsgns experiment FILE.toml --out OUT``), resumably.

Layout: ``OUT/experiment.json`` (the grid's config, written on the first run; a later run with another
config is refused, naming the first differing field), ``OUT/data/`` (simulated once unless ``[data] dir``),
``OUT/runs/{method}_{context}_s{seed}/`` (checkpoints, evaluation, ``done.json``), ``OUT/results.csv``,
``OUT/summary.md`` and ``OUT/figures/``. Killed and restarted, finished runs (with ``done.json``) are skipped,
unfinished ones resume from their checkpoints, and rows of unfinished runs are dropped before they are re-run.

With ``workers > 1`` (``--workers N``) the parent does the config check, the row drop and the data first, then
N spawned worker processes take the cells not done (:mod:`ltsgns_pyro.experiment.parallel`), and the parent
sorts ``results.csv`` into grid order and writes the summary once they all finished. ``OUT/experiment.lock``
(an ``fcntl.flock`` held for the whole call) refuses a second ``ltsgns experiment`` into the same ``OUT``.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ltsgns_pyro.experiment.config import LTSGNS, ExperimentConfig
from ltsgns_pyro.experiment.methods import Cell, Runner, run_method
from ltsgns_pyro.experiment.results import append_results, keep_runs, sort_runs, write_text_atomic

DONE = "done.json"
FROZEN = "experiment.json"
LOCK = "experiment.lock"
#: held shared (``fcntl.flock``) by every parallel worker for its whole life, so that a worker left running by a
#: killed parent (it finishes its cell: rows, ``done.json``) keeps a restart from running its cell a second time
WORKERS_LOCK = "experiment.workers.lock"
#: how long a restart waits for such workers to exit (they notice the parent's death within a second)
ORPHAN_WAIT_S = 10.0


class CellFailed(RuntimeError):
    """A cell of a parallel grid raised (or its worker died); the message names the cell and the error."""


def _first_difference(a: Any, b: Any, path: str = "") -> str | None:
    """Dotted path of the first field where two JSON-like values differ (None if equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d is not None:
                return d
        return None
    return None if a == b else (path or "<root>")


def check_frozen_config(cfg: ExperimentConfig, out: Path) -> None:
    """Write ``OUT/experiment.json`` on the first run; refuse a later run of another config into ``OUT``
    (finished cells would be skipped and their rows mixed with the new config's)."""
    now = json.loads(json.dumps(asdict(cfg), default=str))
    path = out / FROZEN
    if not path.exists():
        write_text_atomic(path, json.dumps(now, indent=1, sort_keys=True) + "\n")
        return
    field = _first_difference(json.loads(path.read_text()), now)
    if field is not None:
        raise ValueError(
            f"{out} holds an experiment run with another config (field {field!r} differs from {path}); "
            "use another --out or restore the config"
        )


def grid(cfg: ExperimentConfig) -> list[Cell]:
    """The runs in order: per seed, LTS-GNS per context type, then each baseline."""
    cells = []
    for seed in cfg.seeds:
        for m in cfg.methods:
            types = cfg.context_types if m == LTSGNS else ("none",)
            cells += [Cell(m, seed, t) for t in types]
    return cells


def ensure_data(cfg: ExperimentConfig, out: Path, progress: bool) -> Path:
    """The data folder: ``[data] dir`` if given, else ``OUT/data`` simulated once (files written atomically)."""
    if cfg.data.dir:
        return Path(cfg.data.dir)
    from ltsgns_pyro.data.generate import generate_dataset

    d = out / "data"
    if not all((d / f"{cfg.task}_{s}.h5").exists() for s in ("train", "val", "test")):
        generate_dataset(cfg.task, d, sizes=cfg.data.sizes, seed=cfg.data.seed, workers=cfg.data.workers,
                         progress=progress)
    return d


def run_cell_into(cfg: ExperimentConfig, cell: Cell, data: Path, out: Path, progress: bool,
                  run_cell: Runner | None = None) -> int:
    """Run one cell into ``OUT/runs/KEY``, append its rows to ``OUT/results.csv``, then write its ``done.json``
    (the order that makes a kill anywhere resumable); returns the number of rows. Workers call it too."""
    run_dir = out / "runs" / cell.key
    t0 = time.perf_counter()
    rows = (run_cell or run_method)(cfg, cell, data, run_dir, progress)
    append_results(out / "results.csv", rows)
    write_text_atomic(run_dir / DONE, json.dumps({"rows": len(rows), "wall_s": time.perf_counter() - t0}) + "\n")
    return len(rows)


@contextlib.contextmanager
def _exclusive(out: Path) -> Iterator[None]:
    """Hold ``OUT/experiment.lock`` (non-blocking): a second grid run into ``OUT`` is refused, which also makes
    clearing the claims of a killed parallel run at start safe."""
    with open(out / LOCK, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"another `ltsgns experiment` is running into {out} (it holds {out / LOCK})") from None
        try:
            _wait_for_orphan_workers(out)
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _wait_for_orphan_workers(out: Path) -> None:
    """Wait (up to :data:`ORPHAN_WAIT_S`) until no worker of an earlier parallel call into ``OUT`` is alive (none
    holds :data:`WORKERS_LOCK`); refuse to start otherwise. The experiment lock dies with a killed parent, its
    workers do not: one still in its cell would append that cell's rows next to the restart's."""
    with open(out / WORKERS_LOCK, "a") as f:
        deadline = time.monotonic() + ORPHAN_WAIT_S
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise ValueError(
                        f"workers of an earlier `ltsgns experiment --workers` into {out} are still running (they "
                        f"hold {out / WORKERS_LOCK}); wait for them to finish or stop them"
                    ) from None
                time.sleep(0.05)
        fcntl.flock(f, fcntl.LOCK_UN)


def run_experiment(
    cfg: ExperimentConfig,
    out_dir: str | os.PathLike,
    progress: bool = False,
    log: Callable[[str], None] = print,
    summarize: bool = True,
    workers: int = 1,
    threads: int | None = None,
    run_cell: Runner | None = None,
) -> Path:
    """Run every cell of the grid not yet done, then write the summary and figures; returns ``results.csv``.

    ``workers > 1`` runs the cells in that many spawned processes (:func:`ltsgns_pyro.experiment.parallel.
    run_parallel`), each with ``threads`` torch threads (default: this process's torch threads // workers) and
    no progress bars; a failing cell raises :class:`CellFailed` naming it once the other workers stopped.
    ``run_cell`` replaces :func:`~ltsgns_pyro.experiment.methods.run_method` (tests; with workers it must be
    importable by module and name)."""
    if workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.protocol is not None:  # the claims protocol: cells claimed one by one, so processes may share OUT
        from ltsgns_pyro.experiment.protocol import run_protocol

        if workers > 1 or run_cell is not None:
            raise ValueError("a [protocol] grid runs one cell per process: start the command once per core instead "
                             "of --workers")
        check_frozen_config(cfg, out)
        data = ensure_data(cfg, out, progress)
        run_protocol(cfg, out, data, log=log)
        if summarize:
            from ltsgns_pyro.experiment.claims import write_claims_summary

            write_claims_summary(cfg, out, data)
        return out / "results.csv"
    with _exclusive(out):
        return _run(cfg, out, progress, log, summarize, workers, threads, run_cell)


def _run(cfg: ExperimentConfig, out: Path, progress: bool, log: Callable[[str], None], summarize: bool,
         workers: int, threads: int | None, run_cell: Runner | None) -> Path:
    check_frozen_config(cfg, out)
    results = out / "results.csv"
    runs = out / "runs"
    cells = grid(cfg)
    done = {c.key for c in cells if (runs / c.key / DONE).exists()}
    dropped = keep_runs(results, done)
    if dropped:
        log(f"dropped {dropped} rows of unfinished runs from {results}")
    data = ensure_data(cfg, out, progress)
    if workers == 1:
        for i, cell in enumerate(cells):
            run_dir = runs / cell.key
            if cell.key in done:
                log(f"[{i + 1}/{len(cells)}] {cell.key}: done, skipped")
                continue
            log(f"[{i + 1}/{len(cells)}] {cell.key}: {'resuming' if run_dir.exists() else 'starting'}")
            run_cell_into(cfg, cell, data, out, progress, run_cell)
            done.add(cell.key)
    else:
        from ltsgns_pyro.experiment.parallel import run_parallel

        for i, cell in enumerate(cells):
            if cell.key in done:
                log(f"[{i + 1}/{len(cells)}] {cell.key}: done, skipped")
        run_parallel(cfg, out, data, cells, workers, threads, run_cell, log)
        sort_runs(results, [c.key for c in cells])
    if summarize:
        from ltsgns_pyro.experiment.summary import write_summary

        write_summary(results, out, cfg.task, split=cfg.split, data_dir=data)
    return results
