"""Sharded data generation and the merge of shard files into the usual split files (docs/spec.md §2).

``generate_dataset(..., shard=(I, N))`` generates only the trajectories whose position ``j`` in the run's job
list (all splits in order ``train, val, test``, indices ascending) satisfies ``j % N == I``, with the same
per-trajectory seeds as the unsharded run, and writes one shard file per split,
``{task}_{split}.shard{I:04d}-of{N:04d}.h5``. A shard file is an ordinary data file (world positions; an
identity normalisation) with extra root attributes: ``shard_index``, ``shard_count``, ``run_sizes`` (the
whole run's TRAIN,VAL,TEST), ``traj_indices`` (the split index of each stored trajectory) and
``rejected_owner`` (for each rejected seed, the split index of the trajectory that replaced it).

:func:`merge_shards` checks that a folder holds one complete shard set of one run, puts the trajectories
back in split order, fits the normalisation on the training split as the unsharded run does and writes
``{task}_{split}.h5`` atomically: the datasets and root attributes are those of the unsharded run.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ltsgns_pyro.data.hdf5 import DatasetError, Normalization, TrajectoryFile, write_trajectories
from ltsgns_pyro.families import family
from ltsgns_pyro.scenes.trajectory import Trajectory

SHARD_ATTRS = ("shard_index", "shard_count", "run_sizes", "traj_indices", "rejected_owner")
# root attributes that write_trajectories sets itself (recomputed by the merge)
_OWN_ATTRS = (
    "format",
    "schema_version",
    "generator_version",
    "task",
    "split",
    "base_seed",
    "nu_mode",
    "num_trajectories",
    "norm_center",
    "norm_scale",
    "rejected_seeds",
)
# root attributes that must agree across the shard files of one run
_RUN_ATTRS = ("task", "base_seed", "nu_mode", "generator_version", "schema_version", "shard_count", "run_sizes")
_NAME = re.compile(r"^(?P<task>\w+?)_(?P<split>train|val|test)\.shard(?P<i>\d+)-of(?P<n>\d+)\.h5$")


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` (0-based shard ``I`` of ``N``) -> ``(I, N)``; ``ValueError`` naming ``--shard`` otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if m is None:
        raise ValueError(f"--shard: expected I/N with integers 0 <= I < N (e.g. 0/4), got {text!r}")
    return check_shard((int(m.group(1)), int(m.group(2))))


def check_shard(shard: tuple[int, int]) -> tuple[int, int]:
    """Validate ``(I, N)``: ``N >= 1`` and ``0 <= I < N``."""
    try:
        i, n = (int(x) for x in shard)
    except (TypeError, ValueError):
        raise ValueError(f"shard: expected a pair (I, N) of integers, got {shard!r}") from None
    if n < 1:
        raise ValueError(f"shard: the shard count N must be at least 1, got {n}")
    if not 0 <= i < n:
        raise ValueError(f"shard: the shard index I must satisfy 0 <= I < N={n} (0-based), got {i}")
    return i, n


def shard_path(out_dir: str | os.PathLike, task: str, split: str, shard: tuple[int, int]) -> Path:
    """The file of shard ``(I, N)`` of ``task``/``split`` in ``out_dir``."""
    i, n = shard
    return Path(out_dir) / f"{task}_{split}.shard{i:04d}-of{n:04d}.h5"


def select_jobs(num_jobs: int, shard: tuple[int, int] | None) -> list[int]:
    """Positions in the run's job list that shard ``(I, N)`` generates: ``j % N == I`` (all when ``shard`` is None)."""
    if shard is None:
        return list(range(num_jobs))
    i, n = check_shard(shard)
    return list(range(i, num_jobs, n))


def identity_normalization(task: str) -> Normalization:
    """The normalisation stored in shard files (positions stay in world units; the merge fits the real one)."""
    return Normalization(center=np.zeros(family(task).dim), scale=1.0)


def write_shard(
    out_dir: str | os.PathLike,
    task: str,
    shard: tuple[int, int],
    sizes: Sequence[int],
    trajectories: Mapping[str, Sequence[Trajectory]],
    indices: Mapping[str, Sequence[int]],
    rejected: Mapping[str, Sequence[int]],
    rejected_owner: Mapping[str, Sequence[int]],
    base_seed: int,
    nu_mode: str,
) -> dict[str, Path]:
    """Write the shard files of shard ``(I, N)``: per split its trajectories, their split indices, its rejected
    seeds and the split index each rejected seed belonged to (module docstring)."""
    i, n = check_shard(shard)
    return {
        split: write_trajectories(
            shard_path(out_dir, task, split, (i, n)),
            trajectories[split],
            task=task,
            split=split,
            normalization=identity_normalization(task),
            base_seed=base_seed,
            nu_mode=nu_mode,
            rejected_seeds=rejected[split],
            extra_attrs=dict(
                shard_index=i,
                shard_count=n,
                run_sizes=np.asarray(sizes, dtype=np.int64),
                traj_indices=np.asarray(indices[split], dtype=np.int64),
                rejected_owner=np.asarray(rejected_owner[split], dtype=np.int64),
            ),
        )
        for split in ("train", "val", "test")
    }


def _shard_files(directory: Path) -> list[tuple[Path, re.Match]]:
    found = [(p, _NAME.match(p.name)) for p in sorted(directory.iterdir()) if ".shard" in p.name]
    bad = [p.name for p, m in found if m is None]
    if bad:
        raise DatasetError(f"{directory}: files {bad} look like shards but are not named TASK_SPLIT.shardI-ofN.h5")
    if not found:
        raise DatasetError(f"{directory}: no shard files (TASK_SPLIT.shardI-ofN.h5) found")
    return found  # type: ignore[return-value]


class _Stored(Sequence):
    """Trajectories read from their shard files on access (the merge streams; nothing is held in memory)."""

    def __init__(self, slots: list[tuple[TrajectoryFile, int]]) -> None:
        self._slots = slots

    def __len__(self) -> int:
        return len(self._slots)

    def __getitem__(self, j):  # type: ignore[override]
        f, k = self._slots[j]
        return f.read(k)


def merge_shards(directory: str | os.PathLike, out_dir: str | os.PathLike | None = None) -> dict[str, Path]:
    """Join the shard files in ``directory`` into ``out_dir/{task}_{split}.h5`` (default: ``directory``).

    Refuses (``DatasetError`` naming the file and the problem) shard files of different runs (task, base
    seed, ν mode, versions, shard count or run sizes differ), a missing shard, a shard given twice, and
    trajectory indices that repeat, are missing or fall outside a split. Files are written atomically, only
    after every check passed.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise DatasetError(f"{directory}: no such folder")
    files = _shard_files(directory)
    ref_path, ref = None, None
    by_split: dict[str, dict[int, Path]] = {}
    for p, m in files:
        attrs = TrajectoryFile(p, normalized=False).attrs
        missing = [k for k in SHARD_ATTRS if k not in attrs]
        if missing:
            raise DatasetError(f"{p}: not a shard file (root attributes {missing} missing)")
        i, n, split = int(attrs["shard_index"]), int(attrs["shard_count"]), str(attrs["split"])
        if (m["task"], m["split"], int(m["i"]), int(m["n"])) != (str(attrs["task"]), split, i, n):
            raise DatasetError(
                f"{p}: the file name does not match its attributes (task {attrs['task']}, {split}, {i}/{n})"
            )
        if ref is None:
            ref_path, ref = p, attrs
        for k in _RUN_ATTRS:
            if not np.array_equal(np.asarray(attrs[k]), np.asarray(ref[k])):
                raise DatasetError(
                    f"{p}: foreign shard: {k}={np.asarray(attrs[k]).tolist()!r} but {ref_path.name} has "
                    f"{k}={np.asarray(ref[k]).tolist()!r} "
                    "(shards of different runs)"
                )
        if i in by_split.setdefault(split, {}):
            raise DatasetError(f"{p}: duplicate shard {i}/{n} of split {split!r} (also {by_split[split][i].name})")
        by_split[split][i] = p
    task, n = str(ref["task"]), int(ref["shard_count"])
    sizes = dict(zip(("train", "val", "test"), (int(s) for s in ref["run_sizes"]), strict=True))
    for split in sizes:
        have = sorted(by_split.get(split, {}))
        if have != list(range(n)):
            lacking = sorted(set(range(n)) - set(have))
            raise DatasetError(f"{directory}: incomplete shard set: split {split!r} lacks shards {lacking} of {n}")
    merged: dict[str, list] = {}
    rejected: dict[str, list[int]] = {}
    for split, size in sizes.items():
        slots: list = [None] * size
        owners, seeds = [], []
        for i in range(n):
            p = by_split[split][i]
            f = TrajectoryFile(p, normalized=False)
            idx = [int(x) for x in np.asarray(f.attrs["traj_indices"]).ravel()]
            if len(idx) != len(f):
                raise DatasetError(f"{p}: traj_indices lists {len(idx)} trajectories, the file holds {len(f)}")
            for k, j in enumerate(idx):
                if not 0 <= j < size:
                    raise DatasetError(f"{p}: trajectory index {j} outside split {split!r} of size {size}")
                if slots[j] is not None:
                    raise DatasetError(f"{p}: duplicate trajectory {split} #{j} (also in another shard)")
                slots[j] = (f, k)
            owners += [int(x) for x in np.asarray(f.attrs["rejected_owner"]).ravel()]
            seeds += [int(x) for x in np.asarray(f.attrs["rejected_seeds"]).ravel()]
        gaps = [j for j, tr in enumerate(slots) if tr is None]
        if gaps:
            raise DatasetError(f"{directory}: incomplete shard set: split {split!r} lacks trajectories {gaps[:10]}")
        merged[split] = _Stored(slots)
        order = np.argsort(np.asarray(owners, dtype=np.int64), kind="stable")
        rejected[split] = [seeds[k] for k in order]
    norm = Normalization.fit(merged["train"] if len(merged["train"]) else (tr for s in sizes for tr in merged[s]))
    extra = {k: v for k, v in ref.items() if k not in _OWN_ATTRS and k not in SHARD_ATTRS}
    out_dir = Path(out_dir) if out_dir is not None else directory
    return {
        split: write_trajectories(
            out_dir / f"{task}_{split}.h5",
            merged[split],
            task=task,
            split=split,
            normalization=norm,
            base_seed=int(ref["base_seed"]),
            nu_mode=str(ref["nu_mode"]),
            rejected_seeds=rejected[split],
            extra_attrs=extra,
        )
        for split in sizes
    }
