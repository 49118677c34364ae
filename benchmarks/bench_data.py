"""Benchmark eager vs lazy data loading: peak memory and batches/s (SPEC §2, issue 13).

Generates two plate training sets by simulation, a base set of ``--base`` trajectories and one
``--factor`` (10) times larger, into a git-ignored folder under ``runs/`` that is deleted afterwards. For
each set and mode a fresh subprocess builds the task set and iterates ``--epochs`` training epochs
(assembling every batch, no model):

* ``eager``: ``TaskSet(TrajectoryFile(...))`` in the process (all trajectories in memory, graphs cached
  without bound as they are built);
* ``lazy``: ``LazyTaskSet(path, cache_mb=--cache-mb)`` with batches assembled by ``--workers``
  DataLoader worker processes (``ltsgns_pyro.loader.train_loader``);
* ``lazy0`` (large set only): the same lazy set assembling batches in the process itself.

Memory is the peak, sampled every 20 ms, of the proportional set size (PSS, Linux ``smaps_rollup``) summed
over the process and its worker processes (pages shared after fork counted once), so workers are charged
fairly; the interpreter with torch imported is reported as ``base_mb``. Throughput is batches over
seconds of iteration (construction time, which the eager set spends reading every trajectory, is shown
separately as ``open_s``). Timing is printed, never asserted. Last line::

    eager_mb=A lazy_mb=B lazy_batches_per_s=C eager_batches_per_s=D

for the large set. Usage: ``python benchmarks/bench_data.py [--quick]`` (``--quick``: smaller sets, about a
minute).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _children(pid: int) -> list[int]:
    out = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(c) for c in f.read().split()]
    except OSError:
        pass
    return out


class PeakMemory:
    """Samples the summed PSS of this process and its descendants in a thread; ``peak_mb`` is the maximum."""

    def __init__(self, interval: float = 0.02) -> None:
        self.interval, self.peak_kb, self._stop = interval, 0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def sample(self) -> int:
        todo, total = [os.getpid()], 0
        while todo:
            pid = todo.pop()
            total += _pss_kb(pid)
            todo += _children(pid)
        self.peak_kb = max(self.peak_kb, total)
        return total

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.sample()

    def __enter__(self) -> PeakMemory:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.sample()

    @property
    def peak_mb(self) -> float:
        return self.peak_kb / 1024


def child(mode: str, path: str, epochs: int, workers: int, cache_mb: float) -> dict:
    """One measurement (run in a fresh subprocess): open the task set, iterate ``epochs`` epochs."""
    import torch

    torch.set_num_threads(1)
    from ltsgns_pyro.data.hdf5 import TrajectoryFile
    from ltsgns_pyro.lazy_tasks import LazyTaskSet
    from ltsgns_pyro.loader import train_loader
    from ltsgns_pyro.tasks import TaskSet

    mem = PeakMemory()
    base_mb = mem.sample() / 1024
    with mem:
        t0 = time.perf_counter()
        ts = TaskSet(TrajectoryFile(path)) if mode == "eager" else LazyTaskSet(path, cache_mb=cache_mb)
        workers = 0 if mode == "lazy0" else workers
        t1 = time.perf_counter()
        batches = tasks = 0
        epoch_s, epoch_batches = [], []
        for epoch in range(epochs):
            te, nb = time.perf_counter(), batches
            it = ts.train_batches(epoch) if mode == "eager" else train_loader(ts, epoch, num_workers=workers)
            for b in it:
                batches += 1
                tasks += b.num_tasks
            epoch_s.append(time.perf_counter() - te)
            epoch_batches.append(batches - nb)
        t2 = time.perf_counter()
    return dict(
        mode=mode,
        trajectories=len(ts),
        base_mb=base_mb,
        peak_mb=mem.peak_mb,
        open_s=t1 - t0,
        iter_s=t2 - t1,
        batches=batches,
        tasks=tasks,
        epoch_s=epoch_s,
        epoch_batches=epoch_batches,
    )


def measure(mode: str, path: Path, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, __file__, "--child", mode, str(path)]
    cmd += [str(args.epochs), str(args.workers), str(args.cache_mb)]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sets (base 6 trajectories, 1 epoch), about a minute")
    p.add_argument("--base", type=int, default=None, help="trajectories of the base set (default 30; quick 6)")
    p.add_argument("--factor", type=int, default=10, help="the large set has factor x base trajectories")
    p.add_argument("--epochs", type=int, default=None, help="epochs iterated per measurement (default 2; quick 1)")
    p.add_argument("--workers", type=int, default=2, help="DataLoader workers of the lazy mode")
    p.add_argument(
        "--cache-mb", type=float, default=8.0, help="LazyTaskSet cache bound per process (MB; the base set exceeds it)"
    )
    p.add_argument("--gen-workers", type=int, default=2, help="processes for generating the data")
    p.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        mode, path, epochs, workers, cache_mb = args.child
        print(json.dumps(child(mode, path, int(epochs), int(workers), float(cache_mb))))
        return
    base = args.base if args.base is not None else (6 if args.quick else 30)
    args.epochs = args.epochs if args.epochs is not None else (1 if args.quick else 2)
    from ltsgns_pyro.data.generate import generate_dataset

    work = ROOT / "runs" / f"bench_data_{os.getpid()}"  # runs/ is git-ignored
    try:
        rows = []
        for n in (base, base * args.factor):
            t0 = time.perf_counter()
            path = generate_dataset(
                "plate", work / f"n{n}", sizes=(n, 0, 0), seed=0, workers=args.gen_workers, progress=False
            )["train"]
            mb = path.stat().st_size / 2**20
            print(f"generated {n} plate trajectories ({mb:.1f} MB on disk) in {time.perf_counter() - t0:.1f} s")
            for mode in ("eager", "lazy") if n == base else ("eager", "lazy", "lazy0"):
                r = measure(mode, path, args)
                r["file_mb"] = mb
                rows.append(r)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(
        f"\nplate, {args.epochs} epoch(s) of training batches; lazy: cache {args.cache_mb:g} MB per process, "
        f"{args.workers} DataLoader workers (machine shared and loaded: timings are noisy)"
    )
    cols = ("trajs", "mode", "file_mb", "base_mb", "peak_mb", "open_s", "batches", "batch/s", "ep0 b/s", "later b/s")
    print(" ".join(f"{c:>{w}}" for c, w in zip(cols, (6, 6, 8, 8, 8, 7, 8, 8, 8, 10), strict=True)))
    for r in rows:
        rate = r["batches"] / r["iter_s"]
        first = r["epoch_batches"][0] / r["epoch_s"][0]
        later = sum(r["epoch_batches"][1:]) / sum(r["epoch_s"][1:]) if len(r["epoch_s"]) > 1 else float("nan")
        print(
            f"{r['trajectories']:>6} {r['mode']:>6} {r['file_mb']:>8.1f} {r['base_mb']:>8.0f} {r['peak_mb']:>8.0f} "
            f"{r['open_s']:>7.2f} {r['batches']:>8} {rate:>8.1f} {first:>8.1f} {later:>10.1f}"
        )
    print(
        "lazy0: lazy, batches assembled in the process (no workers); "
        "ep0: the first epoch, where both modes build every anchor graph; later: the eager set reuses its graphs "
        "(cached without bound), the lazy set rebuilds those that left its cache"
    )
    small, large = rows[:2], rows[2:]
    e, lz = large[:2]
    print(
        f"\nlarge/base peak memory: eager {e['peak_mb'] / small[0]['peak_mb']:.2f}x, "
        f"lazy {lz['peak_mb'] / small[1]['peak_mb']:.2f}x; lazy/eager throughput on the large set "
        f"{(lz['batches'] / lz['iter_s']) / (e['batches'] / e['iter_s']):.2f}"
    )
    print(
        f"eager_mb={e['peak_mb']:.1f} lazy_mb={lz['peak_mb']:.1f} "
        f"lazy_batches_per_s={lz['batches'] / lz['iter_s']:.2f} eager_batches_per_s={e['batches'] / e['iter_s']:.2f}"
    )


if __name__ == "__main__":
    main()
