"""Benchmark eager vs lazy data loading: peak memory and batches/s (docs/spec.md §2).

Generates two plate training sets by simulation, a base set of ``--base`` trajectories and one
``--factor`` (10) times larger, into a git-ignored folder under ``runs/`` that is deleted afterwards. For
each set and mode a fresh subprocess builds the task set and iterates ``--epochs`` training epochs
(assembling every batch, no model):

* ``eager``: ``TaskSet(TrajectoryFile(...))`` in the process (all trajectories in memory, graphs cached
  without bound as they are built);
* ``lazy``: ``LazyTaskSet(path, cache_mb=--cache-mb, graph_store=True)``: anchor graphs built once into a
  graph store on disk when the set is opened (counted in ``open_s``, its size printed as ``store_mb``) and
  read back per batch, batches assembled by ``--workers`` DataLoader worker processes that persist across
  epochs (``ltsgns_pyro.loader.BatchLoader``; default: 2 if the process may use 3 or more CPUs, else 0,
  i.e. in the process: workers pinned to the same core only add inter-process copies);
* ``lazyb``: the same without a graph store (every batch builds its graphs, vectorised);
* ``lazy0`` (large set only, when ``--workers`` > 0): ``lazy`` assembling batches in the process.

All modes draw the same plans (``TaskSet.train_plan``, same seed and epochs), so they assemble the same
batches (bit-identical, tests/test_lazy_tasks.py), and all start with no built graph: the eager set
keeps every graph it builds in epoch 0 (without bound), ``lazy`` builds its store when opening, ``lazyb``
keeps graphs only when they all fit in its graph share. The cache bound is below the size of either
data set (file size printed).

Memory is the peak, sampled every 20 ms, of the proportional set size (PSS, Linux ``smaps_rollup``) summed
over the process and its worker processes (pages shared after fork counted once), so workers are charged
fairly (the page cache holding the files is not process memory in either mode); the interpreter with
torch imported is reported as ``base_mb``. Throughput is batches over seconds of iteration; construction
(eager: reading every trajectory; lazy: building the store) is shown separately as ``open_s``. The last
line compares the epochs after the first, where both modes have every graph built (the same warm-up),
for the large set; epoch 0 and whole-run ratios are printed above it. Without workers (the default on a
machine of 2 CPUs) the iterating thread does all the work, and the last line counts its CPU seconds
(``time.thread_time``), so another process on the same core does not skew one mode's rate more than the
other's (the modes run one after the other); wall-clock rates are in the table and the line above. With
workers it counts wall seconds. Both files are in the page cache (just generated): a CPU-time rate does not
count waits for a disk. Timing is printed, never asserted::

    eager_mb=A lazy_mb=B lazy_batches_per_s=C eager_batches_per_s=D

Usage: ``python benchmarks/bench_data.py [--quick]`` (``--quick``: sets of 6 and 60 trajectories, about
three minutes on the loaded 2-core machine).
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
    from ltsgns_pyro.loader import BatchLoader
    from ltsgns_pyro.tasks import TaskSet

    mem = PeakMemory()
    base_mb = mem.sample() / 1024
    with mem:
        t0 = time.perf_counter()
        if mode == "eager":
            ts = TaskSet(TrajectoryFile(path))
        else:
            ts = LazyTaskSet(path, cache_mb=cache_mb, graph_store=None if mode == "lazyb" else True)
        workers = 0 if mode == "lazy0" else workers
        loader = None if mode == "eager" else BatchLoader(ts, num_workers=workers)
        t1 = time.perf_counter()
        batches = tasks = 0
        epoch_s, epoch_cpu, epoch_batches = [], [], []
        for epoch in range(epochs):
            te, ce, nb = time.perf_counter(), time.thread_time(), batches
            it = ts.train_batches(epoch) if mode == "eager" else loader.train(epoch)
            for b in it:
                batches += 1
                tasks += b.num_tasks
            epoch_s.append(time.perf_counter() - te)
            epoch_cpu.append(time.thread_time() - ce)
            epoch_batches.append(batches - nb)
        t2 = time.perf_counter()
    store = getattr(ts, "store", None)
    return dict(
        mode=mode,
        store_mb=store.path.stat().st_size / 2**20 if store is not None else 0.0,
        trajectories=len(ts),
        base_mb=base_mb,
        peak_mb=mem.peak_mb,
        open_s=t1 - t0,
        iter_s=t2 - t1,
        batches=batches,
        tasks=tasks,
        epoch_s=epoch_s,
        epoch_cpu=epoch_cpu,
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
    p.add_argument("--quick", action="store_true", help="smaller sets (base 6 trajectories), about a minute")
    p.add_argument("--base", type=int, default=None, help="trajectories of the base set (default 30; quick 6)")
    p.add_argument("--factor", type=int, default=10, help="the large set has factor x base trajectories")
    p.add_argument("--epochs", type=int, default=None, help="epochs per measurement (default 3)")
    p.add_argument(
        "--workers", type=int, default=None, help="lazy mode DataLoader workers (default 2 with >= 3 CPUs, else 0)"
    )
    p.add_argument(
        "--cache-mb", type=float, default=None,
        help="LazyTaskSet cache bound per process (MB; default 2, quick 0.5: below the size of either set)",
    )
    p.add_argument("--gen-workers", type=int, default=2, help="processes for generating the data")
    p.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        mode, path, epochs, workers, cache_mb = args.child
        print(json.dumps(child(mode, path, int(epochs), int(workers), float(cache_mb))))
        return
    base = args.base if args.base is not None else (6 if args.quick else 30)
    if args.workers is None:
        args.workers = 2 if len(os.sched_getaffinity(0)) >= 3 else 0
    args.epochs = max(2, args.epochs) if args.epochs is not None else 3
    args.cache_mb = args.cache_mb if args.cache_mb is not None else (0.5 if args.quick else 2.0)
    from ltsgns_pyro.data.generate import generate_dataset

    work = ROOT / "runs" / f"bench_data_{os.getpid()}"  # runs/ is git-ignored
    try:
        rows: list[dict] = []
        for n in (base, base * args.factor):
            t0 = time.perf_counter()
            path = generate_dataset(
                "plate", work / f"n{n}", sizes=(n, 0, 0), seed=0, workers=args.gen_workers, progress=False
            )["train"]
            mb = path.stat().st_size / 2**20
            print(f"generated {n} plate trajectories ({mb:.1f} MB on disk) in {time.perf_counter() - t0:.1f} s")
            modes = ("eager", "lazy", "lazyb") + (("lazy0",) if n != base and args.workers > 0 else ())
            for mode in modes:
                r = measure(mode, path, args)
                r["file_mb"] = mb
                rows.append(r)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(
        f"\nplate, {args.epochs} epoch(s) of training batches; lazy: cache {args.cache_mb:g} MB per process, "
        f"{args.workers} DataLoader workers (machine shared and loaded: timings are noisy)"
    )
    cols = ("trajs", "mode", "file_mb", "store_mb", "base_mb", "peak_mb", "open_s", "batches", "batch/s", "ep0 b/s")
    widths = (6, 6, 8, 8, 8, 8, 7, 8, 8, 8, 10, 10)
    print(" ".join(f"{c:>{w}}" for c, w in zip((*cols, "later b/s", "later cpu"), widths, strict=True)))
    for r in rows:
        print(
            f"{r['trajectories']:>6} {r['mode']:>6} {r['file_mb']:>8.1f} {r['store_mb']:>8.1f} {r['base_mb']:>8.0f} "
            f"{r['peak_mb']:>8.0f} {r['open_s']:>7.2f} {r['batches']:>8} {rate(r):>8.1f} {first_rate(r):>8.1f} "
            f"{later_rate(r):>10.1f} {later_rate(r, 'epoch_cpu'):>10.1f}"
        )
    print(
        "open_s: construction (eager: reads every trajectory; lazy: builds the graph store); ep0: the first epoch, "
        "where eager builds every anchor graph; later: eager reuses its graphs (kept without bound), lazy reads "
        "them from the store, lazyb rebuilds them; lazy0: lazy without workers; later cpu: later epochs' batches per "
        "CPU second of the iterating thread (all the work without workers; independent of other load on the core)"
    )
    pick = {(r["trajectories"], r["mode"]): r for r in rows}
    big = base * args.factor
    e, lz = pick[big, "eager"], pick[big, "lazy"]
    with_open = lambda r: r["batches"] / (r["open_s"] + r["iter_s"])  # noqa: E731
    print(
        f"\nlarge/base peak memory: eager {e['peak_mb'] / pick[base, 'eager']['peak_mb']:.2f}x, "
        f"lazy {lz['peak_mb'] / pick[base, 'lazy']['peak_mb']:.2f}x; lazy/eager throughput on the large set: "
        f"{later_rate(lz) / later_rate(e):.2f} in later epochs (both with every graph built), "
        f"{rate(lz) / rate(e):.2f} over all epochs (eager builds its graphs in epoch 0, lazy when opening), "
        f"{with_open(lz) / with_open(e):.2f} counting construction; without the store "
        f"{later_rate(pick[big, 'lazyb']) / later_rate(e):.2f} in later epochs"
    )
    clock = "epoch_cpu" if args.workers == 0 else "epoch_s"
    print(
        f"later epochs, large set, lazy/eager: {later_rate(lz, 'epoch_cpu') / later_rate(e, 'epoch_cpu'):.2f} per CPU "
        f"second, {later_rate(lz) / later_rate(e):.2f} per wall second; the last line counts "
        + ("CPU seconds of the iterating thread (no workers: it does all the work)" if args.workers == 0
           else "wall seconds (the work is spread over worker processes)")
    )
    print(
        f"eager_mb={e['peak_mb']:.1f} lazy_mb={lz['peak_mb']:.1f} "
        f"lazy_batches_per_s={later_rate(lz, clock):.2f} eager_batches_per_s={later_rate(e, clock):.2f}"
    )


def rate(r: dict) -> float:
    """Batches per second over all epochs."""
    return r["batches"] / r["iter_s"]


def first_rate(r: dict) -> float:
    """Batches per second in epoch 0."""
    return r["epoch_batches"][0] / r["epoch_s"][0]


def later_rate(r: dict, clock: str = "epoch_s") -> float:
    """Batches per second in the epochs after the first: wall seconds (``epoch_s``) or CPU seconds of the
    iterating thread (``epoch_cpu``)."""
    return sum(r["epoch_batches"][1:]) / sum(r[clock][1:]) if len(r[clock]) > 1 else float("nan")


if __name__ == "__main__":
    main()
