"""Batch assembly in ``torch.utils.data.DataLoader`` worker processes (SPEC §2, issue 13).

The main process draws an epoch's plan (:meth:`TaskSet.train_plan` / :meth:`TaskSet.test_plan`: task order,
context sizes and frames, every random draw); workers only assemble batches from specs, which involves no
randomness, and the loader returns them in plan order. Order and contents are therefore the same for any
number of workers (0 = assemble in the calling process) and equal ``taskset.train_batches(...)``.
With a :class:`~ltsgns_pyro.lazy_tasks.LazyTaskSet` each worker reads the file itself and keeps its own
cache (memory: about ``num_workers + 1`` cache bounds).
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Sequence

import torch
from torch.utils.data import DataLoader, Dataset

from ltsgns_pyro.tasks import BatchSpec, TaskBatch, TaskSet


class PlanDataset(Dataset):
    """Map-style data set: item ``k`` is the batch of ``plan[k]`` assembled from ``taskset``."""

    def __init__(self, taskset: TaskSet, plan: Sequence[BatchSpec]) -> None:
        self.taskset = taskset
        self.plan = list(plan)

    def __len__(self) -> int:
        return len(self.plan)

    def __getitem__(self, k: int) -> TaskBatch:
        return self.plan[k].build(self.taskset)


def _as_is(batch: TaskBatch) -> TaskBatch:
    return batch


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def plan_loader(
    taskset: TaskSet, plan: Sequence[BatchSpec], num_workers: int = 2, prefetch_factor: int = 4
) -> DataLoader:
    """A ``DataLoader`` yielding the batches of ``plan`` in order, assembled by ``num_workers`` processes."""
    if num_workers < 0:
        raise ValueError(f"num_workers: must be >= 0, got {num_workers}")
    if prefetch_factor < 1:
        raise ValueError(f"prefetch_factor: must be >= 1, got {prefetch_factor}")
    extra = {}
    if num_workers > 0:
        ctx = mp.get_context("fork" if os.name != "nt" else "spawn")
        extra = dict(prefetch_factor=prefetch_factor, multiprocessing_context=ctx, worker_init_fn=_worker_init)
    return DataLoader(
        PlanDataset(taskset, plan),
        batch_size=None,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=_as_is,
        **extra,
    )


def train_loader(
    taskset: TaskSet,
    epoch: int,
    num_workers: int = 2,
    prefetch_factor: int = 4,
    batch_cost: float = 60.0,
    context_range: tuple[int, int] = (1, 29),
    resample: bool = True,
    seed: int = 0,
) -> DataLoader:
    """The batches of ``taskset.train_batches(epoch, ...)``, assembled in worker processes."""
    plan = taskset.train_plan(epoch, batch_cost, context_range, resample, seed)
    return plan_loader(taskset, plan, num_workers, prefetch_factor)


def test_loader(
    taskset: TaskSet,
    context_size: int,
    batch_size: int = 16,
    seed: int = 0,
    num_workers: int = 2,
    prefetch_factor: int = 4,
) -> DataLoader:
    """The batches of ``taskset.test_batches(context_size, ...)``, assembled in worker processes."""
    return plan_loader(taskset, taskset.test_plan(context_size, batch_size, seed), num_workers, prefetch_factor)
