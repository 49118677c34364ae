"""Task sets larger than memory: trajectories read from HDF5 on demand, an LRU cache bounded in MB (SPEC §2).

:class:`LazyTaskSet` is a :class:`~ltsgns_pyro.tasks.TaskSet` whose trajectories stay in the file: a batch
reads the trajectories it needs (whole chunked datasets, ``ltsgns_pyro.data.hdf5``), decodes and normalises
them exactly as the eager reader does, and builds its anchor graphs with the same builder, so every batch
equals the eager task set's batch bit for bit. ``cache_mb`` megabytes are split between three
:class:`~ltsgns_pyro.data.lru.ByteLRU` s: the small per-trajectory parts (topology, material, parameters:
1/8; while cached, a re-read fetches only the positions), decoded trajectories with their position tensors,
and built graphs (``graph_share``, default 1/4: within an epoch each anchor graph is used once, so graphs
pay off only when they all fit, while a trajectory serves ~30 tasks). Memory use is the cache bound plus
one batch, whatever the size of the data set. Each process (``DataLoader`` worker) opens
the file itself and keeps its own cache.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import torch

from ltsgns_pyro.data.hdf5 import DatasetError, TrajectoryFile
from ltsgns_pyro.data.lru import ByteLRU
from ltsgns_pyro.families import family
from ltsgns_pyro.graph import AnchorGraphBuilder, Graph
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.tasks import TaskSet

MB = 1 << 20
STATIC_SHARE = 1 / 8  # part of the cache bound for the per-trajectory parts (topology, material, parameters)


class _TrajectoryView(Sequence):
    """``LazyTaskSet.trajectories``: the trajectories as a read-only sequence, read on access."""

    def __init__(self, owner: LazyTaskSet) -> None:
        self._owner = owner

    def __len__(self) -> int:
        return len(self._owner)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self._owner._trajectory(j) for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"trajectory index {i} out of range [0, {len(self)})")
        return self._owner._trajectory(i % len(self))


class LazyTaskSet(TaskSet):
    """A :class:`TaskSet` over an HDF5 data file that keeps at most ``cache_mb`` MB of decoded data.

    Args:
        source: path of a data file (``ltsgns generate``) or an open :class:`TrajectoryFile` (normalised).
        cache_mb: bound of the caches of decoded trajectories and built graphs together, in MB (``0``: no cache).
        graph_share: the part of ``cache_mb`` for built graphs (in ``[0, 1 - 1/8]``; module docstring).
        graphs, context, num_anchors, point_noise, num_points, dtype: as for :class:`TaskSet`.

    Opening reads one trajectory and the dataset shapes of the others (HDF5 metadata); a trajectory with
    another mesh size or length raises like the eager task set; a corrupt trajectory raises
    ``DatasetError`` when it is first read.
    """

    def __init__(
        self,
        source: str | os.PathLike | TrajectoryFile,
        cache_mb: float = 256.0,
        graph_share: float = 0.25,
        graphs: AnchorGraphBuilder | None = None,
        context: str = "mesh",
        num_anchors: int = 30,
        point_noise: float = 0.0,
        num_points: int | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        self.file = source if isinstance(source, TrajectoryFile) else TrajectoryFile(Path(source))
        if not self.file.normalized:
            raise ValueError("LazyTaskSet.source: give a normalised TrajectoryFile (normalized=True)")
        if cache_mb < 0:
            raise ValueError(f"LazyTaskSet.cache_mb: must be >= 0, got {cache_mb}")
        if len(self.file) == 0:
            raise ValueError("TaskSet: the source holds no trajectories")
        if context not in ("mesh", "pointcloud"):
            raise ValueError(f"TaskSet.context: expected 'mesh' or 'pointcloud', got {context!r}")
        self.context = context
        if not 0 <= graph_share <= 1 - STATIC_SHARE:
            raise ValueError(f"LazyTaskSet.graph_share: must lie in [0, {1 - STATIC_SHARE}], got {graph_share}")
        self.cache_mb = float(cache_mb)
        limit = int(cache_mb * MB)
        self.static_cache = ByteLRU(int(limit * STATIC_SHARE))
        self.graph_cache = ByteLRU(int(limit * graph_share))
        self.cache = ByteLRU(limit - self.static_cache.limit_bytes - self.graph_cache.limit_bytes)
        self._h5: h5py.File | None = None
        self._h5_pid: int | None = None
        kin = family(self.file.task).kinematic_name
        first = self.file.read(0, self._handle())
        want = {"mesh_pos": first.mesh_pos.shape, kin: first.collider_pos.shape}
        for i in range(1, len(self.file)):
            shapes = self.file.shapes(i, self._handle())
            have = {k: shapes.get(k) for k in want}
            if have != want:
                raise ValueError(
                    f"TaskSet: trajectory {i} of {self.file.path} has mesh {have['mesh_pos']}/collider {have[kin]}, "
                    f"trajectory 0 has {want['mesh_pos']}/{want[kin]}: one task family needs one mesh size and length"
                )
        self._configure(first, graphs, num_anchors, point_noise, num_points, dtype)

    def __len__(self) -> int:
        return len(self.file)

    @property
    def trajectories(self) -> Sequence[Trajectory]:  # type: ignore[override]
        """The trajectories, read on access (through the cache)."""
        return _TrajectoryView(self)

    def _handle(self) -> h5py.File:
        """This process's open handle of the data file (reopened after a fork)."""
        if self._h5 is None or self._h5_pid != os.getpid():
            self._h5 = h5py.File(self.file.path, "r")
            self._h5_pid = os.getpid()
        return self._h5

    def _entry(self, traj: int) -> tuple[Trajectory, torch.Tensor]:
        """Trajectory ``traj`` and its position tensor, through the cache.

        The first read of a trajectory reads and validates everything and caches its small per-trajectory
        part (mesh topology, material, seed, parameters) as a separate entry; while that entry is cached, a
        re-read fetches only the two position datasets (several times faster).
        """

        def load() -> tuple[Trajectory, torch.Tensor]:
            static = self.static_cache.get(traj)
            if static is None:
                tr = self.file.read(traj, self._handle())
                empty = np.empty((0, *tr.mesh_pos.shape[1:])), np.empty((0, *tr.collider_pos.shape[1:]))
                self.static_cache.put(traj, replace(tr, mesh_pos=empty[0], collider_pos=empty[1]))
            else:
                mesh, kinematic = self.file.read_positions(traj, self._handle())
                tr = replace(static, mesh_pos=mesh, collider_pos=kinematic)
                try:
                    tr.validate()
                except ValueError as e:
                    raise DatasetError(f"{self.file.path}: trajectory {traj}: {e}") from e
            return tr, torch.as_tensor(tr.mesh_pos, dtype=self.dtype)

        return self.cache.get_or_make(traj, load)

    def _trajectory(self, traj: int) -> Trajectory:
        return self._entry(traj)[0]

    def _positions(self, traj: int) -> torch.Tensor:
        return self._entry(traj)[1]

    def graph(self, traj: int, anchor: int) -> Graph:
        """The anchor graph of trajectory ``traj`` at frame ``anchor`` (through the cache)."""
        return self.graph_cache.get_or_make(
            (traj, anchor), lambda: self.graphs(self._trajectory(traj), anchor, self.dtype)
        )

    @property
    def caches(self) -> dict[str, ByteLRU]:
        """The three caches: ``static`` (per-trajectory parts), ``trajectories``, ``graphs``."""
        return {"static": self.static_cache, "trajectories": self.cache, "graphs": self.graph_cache}

    def cache_info(self) -> dict[str, int]:
        """Statistics of the caches together in this process (:meth:`ByteLRU.info`, summed; ``peak_bytes`` is
        the sum of the caches' peaks, an upper bound of the joint peak)."""
        infos = [c.info() for c in self.caches.values()]
        return {k: sum(i[k] for i in infos) for k in infos[0]}

    def close(self) -> None:
        """Close this process's file handle (reopened on the next read)."""
        if self._h5 is not None and self._h5_pid == os.getpid():
            self._h5.close()
        self._h5 = None

    def __getstate__(self) -> dict:
        """Pickled without the file handle and with an empty cache (a worker process reads for itself)."""
        state = dict(self.__dict__)
        state["_h5"], state["_h5_pid"] = None, None
        for name in ("cache", "static_cache", "graph_cache"):
            state[name] = ByteLRU(getattr(self, name).limit_bytes)
        del state["family"]  # the registry entry (holds a mappingproxy); looked up again on unpickling
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.family = family(self.task)
