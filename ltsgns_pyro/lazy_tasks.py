"""Task sets larger than memory: trajectories read from HDF5 on demand, an LRU cache bounded in MB (docs/spec.md §2).

:class:`LazyTaskSet` is a :class:`~ltsgns_pyro.tasks.TaskSet` whose trajectories stay in the file: a batch
reads the trajectories it needs, decodes and normalises them exactly as the eager reader does, and builds
its anchor graphs with the same vectorised builder, so every batch equals the eager task set's batch bit
for bit. ``cache_mb`` megabytes are split between three :class:`~ltsgns_pyro.data.lru.ByteLRU` s:

* ``static`` (1/8): the small per-trajectory part (material, seed, parameters, where the positions lie in
  the file). Topology arrays (faces, edges, collider faces, prescribed mask) equal to an earlier
  trajectory's are stored once per file (a plate file has one topology), so an entry is a few hundred
  bytes. While it is cached a re-read fetches only the two position datasets with plain ``os.pread`` s at
  their byte offsets (uncompressed chunks, :func:`~ltsgns_pyro.data.hdf5.raw_layout`; h5py otherwise).
* ``graphs`` (``graph_share``, default 1/4): built anchor graphs keyed by ``(trajectory, anchor)``, kept only
  when all the set's anchor graphs fit in the share. Tasks come in random order and each anchor graph is
  used once per epoch, so a partly cached graph set hits rarely while a cached trajectory serves every
  task of that trajectory; when they do not fit, the share goes to the trajectories.
* ``trajectories`` (the rest): decoded trajectories (normalised float64 positions).

With ``graph_store`` the anchor graphs are built once into a :class:`~ltsgns_pyro.graph_store.GraphStore`
file and read back per batch, and the graph share goes to trajectories. A batch then needs no trajectory,
only some rows of mesh positions: each task's rows from its anchor to its last used frame are read with one
plain ``os.preadv`` at an offset kept in a per-trajectory table (with the index of its prescribed mask;
filled when the trajectory is first read and validated), gathered, normalised and checked vectorised
(:meth:`LazyTaskSet._gather_frames`), about as cheap per batch as the eager set's in-memory gather.

Memory use is the cache bound plus one batch (and the reused scratch buffer of its raw rows), the gather
tables (10 bytes per trajectory, next to the graph store's index of 16 bytes per graph) and libhdf5's
metadata cache of the open file (bounded to :data:`HDF5_METADATA_BYTES`), whatever the size of the data set
(and the file's list of trajectory group names). Each process (``DataLoader`` worker) opens the file itself
and keeps its own cache.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import h5py
import numpy as np
import torch

from ltsgns_pyro.data.hdf5 import DatasetError, RawLayout, TrajectoryFile
from ltsgns_pyro.data.lru import ByteLRU, nbytes
from ltsgns_pyro.families import family
from ltsgns_pyro.graph import AnchorGraphBuilder, Graph, split_graphs
from ltsgns_pyro.graph_store import GraphStore
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.tasks import TOPOLOGY_FIELDS, TaskSet, share_topology

MB = 1 << 20
STATIC_SHARE = 1 / 8  # part of the cache bound for the per-trajectory parts (material, parameters, layout)
RECORD_BYTES = 512  # counted per static entry for its Python objects (scalars, parameter dict, layout)
HDF5_METADATA_BYTES = 1 << 20  # bound of libhdf5's metadata cache of the open data file
MAX_TOPOLOGIES = 8  # distinct topologies stored once per file; beyond, entries carry (and count) their own


@dataclass(frozen=True)
class _Record:
    """The per-trajectory part kept in the ``static`` cache: the trajectory without positions (its topology
    arrays shared with the file's topology table where equal) and where its positions lie in the file."""

    traj: Trajectory
    layouts: tuple[RawLayout, RawLayout] | None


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
        cache_mb: bound of the three caches together, in MB (``0``: no cache).
        graph_share: the part of ``cache_mb`` for built graphs (in ``[0, 1 - 1/8]``; used only when every
            anchor graph of the set fits in it, else it goes to trajectories: module docstring).
        graph_store: keep the built anchor graphs on disk (:class:`~ltsgns_pyro.graph_store.GraphStore`):
            ``True`` next to the data file, a folder, or None (build them per batch). Built on opening if
            missing or stale (one pass over the data); batches then read their graphs instead of building
            them, and the graph share goes to the trajectories.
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
        graph_store: bool | str | os.PathLike | None = None,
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
        self.static_cache = ByteLRU(int(limit * STATIC_SHARE), size_of=self._record_bytes)
        self.graph_cache = ByteLRU(int(limit * graph_share))
        self.cache = ByteLRU(
            limit - self.static_cache.limit_bytes - self.graph_cache.limit_bytes, size_of=self._trajectory_bytes
        )
        self.keeps_graphs: bool | None = None  # decided at the first built batch (module docstring)
        self._h5: h5py.File | None = None
        self._fd: int | None = None
        self._h5_pid: int | None = None
        kin = family(self.file.task).kinematic_name
        first = self.file.read(0, self._handle())
        self._topologies: list[Trajectory] = [first]  # references whose topology arrays entries share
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
        # the batch gather's tables (filled at each trajectory's first read): byte offset of the mesh positions
        # where they lie in the file as one run of rows (-1: unknown or not so), index of the prescribed mask
        self._mesh_shape = first.mesh_pos.shape
        self._mesh_at = np.full(len(self), -1, np.int64)
        self._mask_of = np.full(len(self), -1, np.int32)
        self._masks: dict[bytes, int] = {}  # the distinct masks, by value (N bytes each), -> row of _mask_table
        self._mask_table = np.zeros((0, first.mesh_pos.shape[1]), bool)
        self._center_row = np.tile(self.file.normalization.center, first.mesh_pos.shape[1])  # [N * D]
        self._scratch: np.ndarray | None = None
        self.store: GraphStore | None = None
        if graph_store is not None and graph_store is not False:
            if not isinstance(self.graphs, AnchorGraphBuilder):
                raise ValueError("LazyTaskSet.graph_store: needs an AnchorGraphBuilder as graphs")
            self.keeps_graphs = False
            self.cache.limit_bytes += self.graph_cache.limit_bytes
            self.graph_cache.limit_bytes = 0
            anchors = list(range(self.num_anchors))
            self.store = GraphStore(
                self.file.path, self.graphs.spec, dtype, len(self), self.num_anchors,
                lambda traj: self.graphs.batch_at([self._trajectory(traj)] * len(anchors), anchors, self.dtype),
                folder=None if graph_store is True else graph_store,
            )

    def __len__(self) -> int:
        return len(self.file)

    @property
    def trajectories(self) -> Sequence[Trajectory]:  # type: ignore[override]
        """The trajectories, read on access (through the cache)."""
        return _TrajectoryView(self)

    def _handle(self) -> h5py.File:
        """This process's open handle of the data file (reopened after a fork)."""
        self._open()
        return self._h5  # type: ignore[return-value]

    def _descriptor(self) -> int:
        """This process's file descriptor of the data file for plain reads (opened with the handle)."""
        self._open()
        return self._fd  # type: ignore[return-value]

    def _open(self) -> None:
        if self._h5 is None or self._h5_pid != os.getpid():
            self._h5 = h5py.File(self.file.path, "r")
            # HDF5 keeps the object headers it has visited in a metadata cache of up to 32 MB by default,
            # which would grow with the number of trajectories read: bound it (the raw re-reads bypass HDF5)
            config = self._h5.id.get_mdc_config()
            config.set_initial_size, config.initial_size = True, HDF5_METADATA_BYTES
            config.min_size, config.max_size = HDF5_METADATA_BYTES // 4, HDF5_METADATA_BYTES
            self._h5.id.set_mdc_config(config)
            self._fd = os.open(self.file.path, os.O_RDONLY)
            self._h5_pid = os.getpid()

    def _share(self, tr: Trajectory) -> Trajectory:
        """``tr`` with topology arrays shared with the file's topology table (module docstring)."""
        for ref in self._topologies:
            shared = share_topology(tr, ref)
            if all(getattr(shared, f) is getattr(ref, f) for f in TOPOLOGY_FIELDS):
                return shared
        if len(self._topologies) < MAX_TOPOLOGIES:
            self._topologies.append(tr)
        return tr

    def _record_bytes(self, record: _Record) -> int:
        """Size of a static entry: its arrays not stored in the topology table, plus :data:`RECORD_BYTES`."""
        return RECORD_BYTES + self._trajectory_bytes(record.traj)

    def _trajectory_bytes(self, tr: Trajectory) -> int:
        """Size of a trajectory entry: its positions and the topology arrays not shared with the table."""
        shared = {id(getattr(ref, f)) for ref in self._topologies for f in TOPOLOGY_FIELDS}
        own = [getattr(tr, f) for f in TOPOLOGY_FIELDS if id(getattr(tr, f)) not in shared]
        return tr.mesh_pos.nbytes + tr.collider_pos.nbytes + nbytes(own)

    def _entry(self, traj: int) -> Trajectory:
        """Trajectory ``traj`` through the cache.

        The first read of a trajectory reads and validates everything and caches its per-trajectory part
        (:class:`_Record`); while that entry is cached, a re-read fetches only the two position datasets
        (plain reads at their byte offsets where the layout allows).
        """

        def load() -> Trajectory:
            record = self.static_cache.get(traj)
            if record is None:
                tr = self._share(self.file.read(traj, self._handle()))
                layouts = self.file.position_layouts(traj, self._handle())
                if layouts is not None:
                    self._index_positions(traj, tr, layouts[0])
                empty = np.empty((0, *tr.mesh_pos.shape[1:])), np.empty((0, *tr.collider_pos.shape[1:]))
                self.static_cache.put(traj, _Record(replace(tr, mesh_pos=empty[0], collider_pos=empty[1]), layouts))
                return tr
            if record.layouts is None:
                mesh, kinematic = self.file.read_positions(traj, self._handle())
            else:
                mesh, kinematic = self.file.read_positions_raw(self._descriptor(), record.layouts)
            if not (np.isfinite(mesh).all() and np.isfinite(kinematic).all()):
                raise DatasetError(f"{self.file.path}: trajectory {traj}: positions contain NaN or Inf")
            return replace(record.traj, mesh_pos=mesh, collider_pos=kinematic)

        return self.cache.get_or_make(traj, load)

    def _index_positions(self, traj: int, tr: Trajectory, mesh: RawLayout) -> None:
        """Enter trajectory ``traj`` in the batch gather's tables: the file offset of its mesh positions if
        they are float64 rows of the set's shape in one run (chunks in row order, back to back) and the index
        of its prescribed mask in the table of distinct masks (by value: not bounded by :data:`MAX_TOPOLOGIES`,
        whose topologies are shared by identity; the tissue's grip column alone gives 19 masks)."""
        base, row = mesh.pieces[0][0], int(np.prod(mesh.shape[1:])) * mesh.dtype.itemsize
        if mesh.shape != self._mesh_shape or mesh.dtype != np.float64:
            return
        if any(offset != base + first * row for offset, _, first, _ in mesh.pieces):
            return
        mask = tr.prescribed_mask
        key = np.ascontiguousarray(mask, dtype=bool).tobytes()
        k = self._masks.get(key)
        if k is None:
            k = self._masks[key] = len(self._masks)
            self._mask_table = np.concatenate([self._mask_table, np.asarray(mask, dtype=bool)[None]])
        self._mesh_at[traj], self._mask_of[traj] = base, k

    def _trajectory(self, traj: int) -> Trajectory:
        return self._entry(traj)

    def graph(self, traj: int, anchor: int) -> Graph:
        """The anchor graph of trajectory ``traj`` at frame ``anchor`` (through the graph cache)."""
        return self.graph_cache.get_or_make(
            (traj, anchor), lambda: self.graphs(self._trajectory(traj), anchor, self.dtype)
        )

    def _batch_graph(
        self, traj_index: Sequence[int], anchors: Sequence[int], trajs: Sequence[Trajectory] | None = None
    ) -> Graph:
        """From the graph store where it holds the batch's graphs, else as :meth:`TaskSet._batch_graph`."""
        if self.store is not None and self.store.covers(traj_index, anchors):
            return self.store.batch(traj_index, anchors)
        return super()._batch_graph(traj_index, anchors, trajs)

    def _gather_frames(
        self, traj_index: Sequence[int], sels: Sequence[Sequence]
    ) -> tuple[list[np.ndarray], list[Trajectory] | None, np.ndarray]:
        """As :meth:`TaskSet._gather_frames`; with a graph store (no trajectory needed for the graphs) in a
        few vectorised steps, the same bits. For each task, the rows from its first to its last selected frame
        are read in world units with one ``os.preadv`` into a reused scratch buffer (at the offset entered by
        :meth:`_index_positions` when the trajectory was first read and validated); each selection is
        gathered from it with one fancy index, normalised in place (the operations of ``Normalization.apply``,
        the centre tiled over a row so the inner loop is a whole row) and checked for NaN/Inf; the masks are
        one gather from the mask table. Trajectories that plain reads cannot fetch this way take the generic
        path."""
        if self.store is None:
            return super()._gather_frames(traj_index, sels)
        b = len(traj_index)
        at, mask_of = self._mesh_at[traj_index], self._mask_of[traj_index]
        if (at < 0).any() or (mask_of < 0).any():
            for i in sorted({traj_index[k] for k in np.flatnonzero((at < 0) | (mask_of < 0)).tolist()}):
                self._entry(i)  # first read of the trajectory: validates it, enters it in the tables
            at, mask_of = self._mesh_at[traj_index], self._mask_of[traj_index]
            if (at < 0).any() or (mask_of < 0).any():
                return super()._gather_frames(traj_index, sels)
        picks = [np.asarray(sel, dtype=np.intp) for sel in sels]
        frames = np.concatenate([k.reshape(b, -1) for k in picks], axis=1)
        lo, hi = frames.min(1), frames.max(1)
        if b and (lo.min() < 0 or hi.max() > self._mesh_shape[0] - 1):  # a read outside the rows: other bytes
            raise IndexError(f"frames {int(lo.min())}..{int(hi.max())} outside [0, {self._mesh_shape[0] - 1}]")
        count = hi + 1 - lo
        start = np.cumsum(count) - count
        scratch = self._scratch_rows(int(start[-1] + count[-1]) if b else 0)
        row = scratch.shape[1] * scratch.itemsize
        fd = self._descriptor()
        for offset, a, n, s in zip(at.tolist(), lo.tolist(), count.tolist(), start.tolist(), strict=True):
            if os.preadv(fd, [scratch[s : s + n]], offset + a * row) != n * row:
                raise DatasetError(f"{self.file.path}: short read at byte {offset + a * row}: the file was truncated")
        base = start - lo  # scratch row of frame f of task t: base[t] + f
        norm, shape = self.file.normalization, self._mesh_shape[1:]
        center = self._center_row
        out = []
        for k in picks:
            x = scratch[base.reshape(-1, *(1,) * (k.ndim - 1)) + k]  # fresh array [B, ...selection, N * D]
            np.subtract(x, center, out=x)
            np.divide(x, norm.scale, out=x)
            if not np.isfinite(x).all():
                bad = int(np.flatnonzero(~np.isfinite(x).reshape(b, -1).all(1))[0])
                raise DatasetError(f"{self.file.path}: trajectory {traj_index[bad]}: positions contain NaN or Inf")
            out.append(x.reshape(*x.shape[:-1], *shape))
        return out, None, self._mask_table[mask_of]

    def _scratch_rows(self, rows: int) -> np.ndarray:
        """A reused float64 buffer of ``rows`` mesh-position rows (``N * D`` values each) for a batch's raw
        reads: grown to the largest batch seen (at most a batch's frames), so reads do not fault in fresh pages."""
        width = int(np.prod(self._mesh_shape[1:]))
        if self._scratch is None or self._scratch.shape[0] < rows:
            self._scratch = np.empty((rows, width))
        return self._scratch[:rows]

    def _cached_graph(self, key: tuple[int, int]) -> Graph | None:
        if self.keeps_graphs is False or self.graph_cache.limit_bytes == 0:
            return None
        return self.graph_cache.get(key)

    def _store_graphs(self, keys, built: Graph) -> list[Graph] | None:
        """Cache the built graphs if the set's graphs all fit in the graph share; decided at the first call
        from the built graphs' size: if not, the share goes to the trajectory cache (module docstring)."""
        if self.keeps_graphs is None:
            per_graph = nbytes(built) / built.num_graphs
            self.keeps_graphs = per_graph * self.num_train_tasks <= self.graph_cache.limit_bytes
            if not self.keeps_graphs:
                self.cache.limit_bytes += self.graph_cache.limit_bytes
                self.graph_cache.limit_bytes = 0
        if not self.keeps_graphs:
            return None
        pieces = split_graphs(built, copy=True)  # one tensor per graph: evicting one frees its bytes
        for key, g in zip(keys, pieces, strict=True):
            self.graph_cache.put(key, g)
        return pieces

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
        """Close this process's file handle and descriptor (reopened on the next read)."""
        if self._h5 is not None and self._h5_pid == os.getpid():
            self._h5.close()
            os.close(self._fd)  # type: ignore[arg-type]
        self._h5, self._fd = None, None

    def __getstate__(self) -> dict:
        """Pickled without the file handle and with an empty cache (a worker process reads for itself)."""
        state = dict(self.__dict__)
        state["_h5"], state["_fd"], state["_h5_pid"], state["_scratch"] = None, None, None, None
        for name in ("cache", "static_cache", "graph_cache"):
            state[name] = ByteLRU(getattr(self, name).limit_bytes)
        del state["family"]  # the registry entry (holds a mappingproxy); looked up again on unpickling
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.static_cache._size_of, self.cache._size_of = self._record_bytes, self._trajectory_bytes
        self.family = family(self.task)
