"""Data-set generation: seeded trajectories for the train/val/test splits of one task (docs/spec.md §1–2).

Every trajectory's seed is derived from ``(base_seed, split, index, attempt)`` with the project's one seeding
scheme (:func:`ltsgns_pyro.seeding.stream_seed`, stream ``TRAJECTORY``) and stored with it, so any
trajectory (and any whole file) can be regenerated bit for bit.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Sequence
from pathlib import Path

from threadpoolctl import threadpool_limits
from tqdm.auto import tqdm

from ltsgns_pyro.data.hdf5 import Normalization, write_trajectories
from ltsgns_pyro.data.shards import check_shard, select_jobs, write_shard
from ltsgns_pyro.families import FAMILIES, family
from ltsgns_pyro.scenes import SimulationError
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.seeding import Stream, stream_seed

SPLITS = ("train", "val", "test")

MAX_ATTEMPTS = 5


def trajectory_seed(base_seed: int, split: str, index: int, attempt: int = 0) -> int:
    """The recorded seed of trajectory ``index`` of ``split`` (a 32-bit integer).

    ``attempt > 0`` derives the replacement seeds used when a draw is rejected (see :func:`generate_dataset`).
    """
    if split not in SPLITS:
        raise ValueError(f"trajectory_seed: split must be one of {SPLITS}, got {split!r}")
    return stream_seed(base_seed, Stream.TRAJECTORY, SPLITS.index(split), index, attempt) & 0xFFFFFFFF


def _generate_one(job: tuple[str, int, str, int, str | float, int | None]) -> tuple[Trajectory, list[tuple[int, str]]]:
    """One trajectory; a draw the simulator rejects (SimulationError) is replaced by the next derived seed.

    BLAS runs single-threaded here: the scenes' dense solves are small (the plate's 144×144 Cholesky), and a
    multi-threaded OpenBLAS on a loaded 2-core machine made each factorisation ~0.5 s instead of ~1 ms (one
    plate trajectory 43 s against 1.4 s, measured); the worker processes already give the parallelism.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _generate_one_unlimited(job)


def _generate_one_unlimited(job: tuple[str, int, str, int, str | float, int | None]) -> tuple[Trajectory, list]:
    task, base_seed, split, index, nu, substeps = job
    rejected = []
    for attempt in range(MAX_ATTEMPTS):
        seed = trajectory_seed(base_seed, split, index, attempt)
        try:
            kw = {} if substeps is None else {"substeps": substeps}
            return family(task).generator(seed, nu=nu, **kw), rejected
        except SimulationError as e:
            rejected.append((seed, str(e)))
    raise SimulationError(
        f"{task} {split} trajectory {index}: {MAX_ATTEMPTS} seeds in a row were rejected; last: {rejected[-1][1]}"
    )


def parse_nu(nu: str) -> str | float:
    """``"discrete"``, ``"uniform"`` or a fixed float given on the command line."""
    if nu in ("discrete", "uniform"):
        return nu
    try:
        return float(nu)
    except ValueError:
        raise ValueError(f"--nu: expected 'discrete', 'uniform' or a number, got {nu!r}") from None


def generate_dataset(
    task: str,
    out_dir: str | os.PathLike,
    sizes: Sequence[int] | None = None,
    seed: int = 0,
    nu: str | float = "discrete",
    workers: int = 2,
    progress: bool = True,
    substeps: int | None = None,
    shard: tuple[int, int] | None = None,
) -> dict[str, Path]:
    """Generate ``out_dir/{task}_{train,val,test}.h5``; returns the written paths by split.

    The normalisation transform is fitted on the training split (on all splits if the training split is
    empty) and stored in every file. Files are written atomically, only after all trajectories succeeded.
    A draw that the simulator rejects (an element inverts: ``SimulationError``) is never stored; it is
    replaced by the next derived seed (``trajectory_seed(..., attempt)``), the stored seed regenerates the
    stored trajectory, and the rejected seeds are listed in the file's ``rejected_seeds`` attribute.
    ``substeps`` overrides the task's sub-steps per frame (default: chosen by accuracy, docs/spec.md §1); every
    trajectory records its sub-step count in its ``substeps`` attribute.

    ``shard=(I, N)`` generates only shard ``I`` of ``N`` (0-based) and writes shard files instead (world
    positions, no fitted normalisation); ``ltsgns_pyro.data.shards.merge_shards`` joins a complete set into
    the files of the unsharded run, bit for bit (module docstring of ``ltsgns_pyro.data.shards``).
    """
    if task not in FAMILIES:
        raise ValueError(f"task: unknown task {task!r}, expected one of {sorted(FAMILIES)}")
    sizes = tuple(family(task).default_splits if sizes is None else sizes)
    if len(sizes) != 3 or any(int(s) < 0 for s in sizes):
        raise ValueError(f"sizes: expected three non-negative integers TRAIN,VAL,TEST, got {sizes}")
    if shard is not None:
        shard = check_shard(shard)
    if workers < 1:
        raise ValueError(f"workers: must be at least 1, got {workers}")
    if substeps is not None and (isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1):
        raise ValueError(f"substeps: must be an integer >= 1 (or None for the task default), got {substeps!r}")
    jobs = [(split, (task, seed, split, i, nu, substeps))
            for split, n in zip(SPLITS, sizes, strict=True) for i in range(int(n))]
    jobs = [jobs[j] for j in select_jobs(len(jobs), shard)]
    bar = tqdm(total=len(jobs), desc=f"generate {task}", unit="traj", disable=not progress)
    results: list[Trajectory] = []
    rejected: dict[str, list[int]] = {s: [] for s in SPLITS}
    rejected_owner: dict[str, list[int]] = {s: [] for s in SPLITS}

    def collect(split: str, out: tuple[Trajectory, list[tuple[int, str]]]) -> None:
        results.append(out[0])
        rejected[split] += [seed for seed, _ in out[1]]
        rejected_owner[split] += [jobs[len(results) - 1][1][3]] * len(out[1])  # the split index it replaced
        bar.update()
        bar.set_postfix(rejected=sum(map(len, rejected.values())))

    if workers == 1 or len(jobs) <= 1:
        for split, job in jobs:
            collect(split, _generate_one(job))
    else:
        ctx = mp.get_context("spawn" if os.name == "nt" else "fork")
        with ctx.Pool(workers) as pool:
            for (split, _), out in zip(jobs, pool.imap(_generate_one, [j for _, j in jobs], chunksize=1), strict=True):
                collect(split, out)
    bar.close()
    by_split = {s: [tr for (sp, _), tr in zip(jobs, results, strict=True) if sp == s] for s in SPLITS}
    if shard is not None:
        indices = {s: [j[3] for sp, j in jobs if sp == s] for s in SPLITS}
        return write_shard(out_dir, task, shard, sizes, by_split, indices, rejected, rejected_owner, seed, str(nu))
    norm = Normalization.fit(by_split["train"] or results)
    out = {}
    for split in SPLITS:
        path = Path(out_dir) / f"{task}_{split}.h5"
        out[split] = write_trajectories(
            path,
            by_split[split],
            task=task,
            split=split,
            normalization=norm,
            base_seed=seed,
            nu_mode=str(nu),
            rejected_seeds=rejected[split],
        )
    return out
