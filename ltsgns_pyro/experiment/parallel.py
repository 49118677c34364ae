"""Parallel grid cells (``ltsgns experiment FILE.toml --out OUT --workers N``): N spawned worker processes.

The parent (:func:`~ltsgns_pyro.experiment.runner.run_experiment`) has already checked the frozen config,
dropped the rows of unfinished runs and made the data; :func:`run_parallel` then starts N workers with the
multiprocessing ``"spawn"`` context and waits for them.

Cells are assigned dynamically: each worker walks the cells not done and takes the next one nobody holds by
creating ``OUT/claims/KEY.claim`` (holding its pid) with ``O_CREAT | O_EXCL``, an atomic test-and-set, so every
cell runs exactly once. Dynamic beats a static ``i % N`` split because LTS-GNS cells take 5–10x as long as
baseline cells; workers also take the LTS-GNS cells first (longest first), so the short baseline cells fill in
at the end instead of one long cell running alone. Claims only live for one call: the parent clears
``OUT/claims/`` before it starts workers (a claim left by a killed run does not block the restart; the
``OUT/experiment.lock`` the parent holds rules out a concurrent run whose claims this would clear) and after
they stop. A cell itself runs exactly as with one process (:func:`~ltsgns_pyro.experiment.runner.
run_cell_into`: train/resume, evaluate, append rows under the ``results.csv.lock`` flock, write ``done.json``),
so a grid killed and restarted with any N resumes like a one-process grid.

Each worker sets its own torch thread count, runs without progress bars, and sends its log lines through a
pipe of its own to the parent, which prints them whole, prefixed ``[wRANK]``. A cell that raises stops its
worker; the other workers finish their current cell, take no new one, and then
:class:`~ltsgns_pyro.experiment.runner.CellFailed` names the cell and the error (a worker that dies without
reporting, e.g. killed, is named with the cell it held).
"""

from __future__ import annotations

import fcntl
import multiprocessing as mp
import os
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from ltsgns_pyro.experiment.config import LTSGNS, ExperimentConfig
from ltsgns_pyro.experiment.methods import Cell, Runner
from ltsgns_pyro.experiment.runner import DONE, WORKERS_LOCK, CellFailed, run_cell_into

CLAIMS = "claims"


def claim_path(out: Path, key: str) -> Path:
    """``OUT/claims/KEY.claim``: exists while a worker of the current call holds cell ``key``."""
    return out / CLAIMS / f"{key}.claim"


def try_claim(out: Path, key: str) -> bool:
    """Atomically take cell ``key`` (``O_CREAT | O_EXCL``; the file holds this pid); False if already taken."""
    p = claim_path(out, key)
    p.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(p, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write(f"{os.getpid()}\n")
    return True


def clear_claims(out: Path) -> int:
    """Remove every claim in ``OUT/claims/`` (stale ones of a killed run included); returns how many."""
    d = out / CLAIMS
    stale = sorted(d.glob("*.claim")) if d.is_dir() else []
    for p in stale:
        p.unlink(missing_ok=True)
    return len(stale)


def claim_order(todo: list[tuple[int, Cell]]) -> list[tuple[int, Cell]]:
    """The order workers take cells in: LTS-GNS cells (the long ones) first, then the baselines, each in grid
    order."""
    return sorted(todo, key=lambda ic: (ic[1].method != LTSGNS, ic[0]))


@dataclass(frozen=True)
class _Job:
    """What a worker needs (pickled into each spawned process)."""

    cfg: ExperimentConfig
    out: Path
    data: Path
    todo: list[tuple[int, Cell]]
    total: int
    threads: int
    run_cell: Runner | None


def _exit_with_parent(parent: int, period_s: float = 0.2) -> None:
    """Watchdog thread of a worker: end the process once its parent is gone (re-parented: SIGKILL, OOM)."""
    while os.getppid() == parent:
        time.sleep(period_s)
    os._exit(3)  # like a kill: every file a cell writes is replaced atomically, so the restart resumes it


def _worker(rank: int, job: _Job, conn: Connection, stop: Any, parent: int) -> None:
    """A worker's loop: take the next free cell, run it, report; stop after a failure anywhere.

    Messages go through this worker's own pipe (no lock shared with other workers, so a worker killed while
    sending cannot block the others), ``stop`` is a lock-free shared byte. For its whole life the worker holds
    ``OUT/experiment.workers.lock`` shared and exits when its parent dies (a restart waits for that)."""
    import torch

    alive = open(job.out / WORKERS_LOCK, "a")  # noqa: SIM115 (held, with its lock, until the process exits)
    fcntl.flock(alive, fcntl.LOCK_SH)
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()
    torch.set_num_threads(job.threads)
    for i, cell in job.todo:
        if stop.value:
            break
        run_dir = job.out / "runs" / cell.key
        if (run_dir / DONE).exists() or not try_claim(job.out, cell.key):
            continue
        head = f"[{i + 1}/{job.total}] {cell.key}"
        conn.send(("start", cell.key, f"{head}: {'resuming' if run_dir.exists() else 'starting'}"))
        t0 = time.perf_counter()
        try:
            n = run_cell_into(job.cfg, cell, job.data, job.out, False, job.run_cell)
        except BaseException as e:  # a KeyboardInterrupt in a worker is reported too
            stop.value = 1
            conn.send(("error", cell.key, f"{type(e).__name__}: {e}", traceback.format_exc()))
            conn.close()
            return
        conn.send(("log", cell.key, f"{head}: done ({n} rows, {time.perf_counter() - t0:.1f} s)"))
    conn.send(("exit", None, ""))
    conn.close()


def run_parallel(cfg: ExperimentConfig, out: Path, data: Path, cells: list[Cell], workers: int,
                 threads: int | None, run_cell: Runner | None, log: Callable[[str], None]) -> None:
    """Run the cells of ``cells`` without ``done.json`` in ``workers`` spawned processes (see the module doc);
    raises :class:`CellFailed` naming every failed cell after all workers stopped."""
    import torch

    todo = claim_order([(i, c) for i, c in enumerate(cells) if not (out / "runs" / c.key / DONE).exists()])
    if not todo:
        return
    stale = clear_claims(out)
    if stale:
        log(f"cleared {stale} stale claims in {out / CLAIMS}")
    n_threads = threads or max(1, torch.get_num_threads() // workers)
    job = _Job(cfg, out, Path(data), todo, len(cells), n_threads, run_cell)
    ctx = mp.get_context("spawn")
    stop = ctx.RawValue("b", 0)
    n = min(workers, len(todo))
    log(f"{len(todo)} cells in {n} worker processes, {n_threads} torch threads each")
    current: dict[int, str | None] = {}
    failures: dict[int, str] = {}
    finished: set[int] = set()
    procs: list[Any] = []
    readers: dict[Connection, int] = {}
    try:
        for r in range(n):
            recv, send = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_worker, args=(r, job, send, stop, os.getpid()), name=f"ltsgns-experiment-w{r}")
            p.start()
            send.close()  # the worker holds the write end: its exit (or death) ends the pipe
            procs.append(p)
            readers[recv] = r
        while readers:
            for conn in wait(list(readers)):
                r = readers[conn]
                try:
                    kind, key, text, *rest = conn.recv()
                except EOFError:  # the worker exited; without a last message it died (killed)
                    del readers[conn]
                    conn.close()
                    if r not in finished and r not in failures:
                        stop.value = 1
                    continue
                if kind == "start":
                    current[r] = key
                elif kind == "log":
                    current[r] = None
                elif kind == "exit":
                    finished.add(r)
                    continue
                elif kind == "error":
                    stop.value = 1
                    failures[r] = f"cell {key} failed in worker {r}: {text}"
                    log(f"[w{r}] {key}: failed\n{rest[0].rstrip()}")
                    continue
                log(f"[w{r}] {text}")
    finally:
        for p in procs:
            if p.is_alive() and readers:  # interrupted: do not leave workers behind
                p.terminate()
        for p in procs:
            p.join()
        for conn in readers:
            conn.close()
        clear_claims(out)
    for r, p in enumerate(procs):
        if r not in failures and r not in finished:
            held = current.get(r)
            where = f"while running cell {held}" if held else "outside a cell"
            failures[r] = f"worker {r} (pid {p.pid}) died with exit code {p.exitcode} {where}"
    if failures:
        raise CellFailed("; ".join(failures[r] for r in sorted(failures)))
