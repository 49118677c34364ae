"""Batch assembly in ``torch.utils.data.DataLoader`` worker processes (docs/spec.md §2).

The main process draws an epoch's plan (:meth:`TaskSet.train_plan` / :meth:`TaskSet.test_plan`: task order,
context sizes and frames, every random draw); workers only assemble batches from specs, which involves no
randomness, and the loader returns them in plan order. Order and contents are therefore the same for any
number of workers (0 = assemble in the calling process) and equal ``taskset.train_batches(...)``.
With a :class:`~ltsgns_pyro.lazy_tasks.LazyTaskSet` each worker reads the file itself and keeps its own
cache (memory: about ``num_workers + 1`` cache bounds).

:class:`BatchLoader` keeps one ``DataLoader`` whose workers persist across epochs (``persistent_workers``),
so their open files and caches stay warm and no process is forked per epoch; :func:`train_loader` /
:func:`test_loader` make a one-off loader for one plan.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Iterator, Sequence

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from ltsgns_pyro.tasks import BatchSpec, TaskBatch, TaskSet


class _SpecDataset(Dataset):
    """Map-style data set whose "indices" are the :class:`BatchSpec` s themselves (from :class:`_PlanSampler`)."""

    def __init__(self, taskset: TaskSet) -> None:
        self.taskset = taskset

    def __getitem__(self, spec: BatchSpec) -> TaskBatch:  # type: ignore[override]
        return spec.build(self.taskset)


class _PlanSampler(Sampler):
    """Yields the specs of the current plan in order; the plan is replaced per epoch in the main process."""

    def __init__(self, plan: Sequence[BatchSpec] = ()) -> None:
        self.plan = list(plan)

    def __iter__(self) -> Iterator[BatchSpec]:
        return iter(self.plan)

    def __len__(self) -> int:
        return len(self.plan)


class BatchLoader:
    """Batches of any plan of ``taskset``, assembled by ``num_workers`` processes that live across epochs.

    ``loader.train(epoch, ...)`` yields ``taskset.train_batches(epoch, ...)`` and ``loader.test(C, ...)``
    ``taskset.test_batches(C, ...)``, bit for bit and in order, for any ``num_workers``. Finish (or drop)
    one epoch's iterator before starting the next. ``prefetch_factor`` batches per worker are assembled
    ahead.
    """

    def __init__(self, taskset: TaskSet, num_workers: int = 2, prefetch_factor: int = 4) -> None:
        _check(num_workers, prefetch_factor)
        self.taskset, self.num_workers = taskset, num_workers
        self._sampler = _PlanSampler()
        extra = {}
        if num_workers > 0:
            extra = dict(persistent_workers=True, **_worker_options(prefetch_factor))
        self._loader = DataLoader(
            _SpecDataset(taskset), batch_size=None, sampler=self._sampler, num_workers=num_workers,
            collate_fn=_as_is, **extra,
        )

    def batches(self, plan: Sequence[BatchSpec]) -> Iterator[TaskBatch]:
        """The batches of ``plan`` in order (without workers, built directly: the ``DataLoader``'s in-process
        iterator would only add its per-batch bookkeeping)."""
        if self.num_workers == 0:
            return (spec.build(self.taskset) for spec in list(plan))
        self._sampler.plan = list(plan)
        return iter(self._loader)

    def train(
        self,
        epoch: int,
        batch_cost: float = 60.0,
        context_range: tuple[int, int] = (1, 29),
        resample: bool = True,
        seed: int = 0,
    ) -> Iterator[TaskBatch]:
        """The batches of ``taskset.train_batches(epoch, ...)``."""
        return self.batches(self.taskset.train_plan(epoch, batch_cost, context_range, resample, seed))

    def test(self, context_size: int, batch_size: int = 16, seed: int = 0) -> Iterator[TaskBatch]:
        """The batches of ``taskset.test_batches(context_size, ...)``."""
        return self.batches(self.taskset.test_plan(context_size, batch_size, seed))


def _check(num_workers: int, prefetch_factor: int) -> None:
    if num_workers < 0:
        raise ValueError(f"num_workers: must be >= 0, got {num_workers}")
    if prefetch_factor < 1:
        raise ValueError(f"prefetch_factor: must be >= 1, got {prefetch_factor}")


def _worker_options(prefetch_factor: int) -> dict:
    ctx = mp.get_context("fork" if os.name != "nt" else "spawn")
    return dict(prefetch_factor=prefetch_factor, multiprocessing_context=ctx, worker_init_fn=_worker_init)


def _as_is(batch: TaskBatch) -> TaskBatch:
    return batch


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def plan_loader(
    taskset: TaskSet, plan: Sequence[BatchSpec], num_workers: int = 2, prefetch_factor: int = 4
) -> DataLoader:
    """A ``DataLoader`` yielding the batches of ``plan`` in order, assembled by ``num_workers`` processes."""
    _check(num_workers, prefetch_factor)
    extra = _worker_options(prefetch_factor) if num_workers > 0 else {}
    return DataLoader(
        _SpecDataset(taskset),
        batch_size=None,
        sampler=_PlanSampler(plan),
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
