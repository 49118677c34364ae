"""Built anchor graphs on disk, read back by plain ``os.preadv`` s (docs/spec.md §2–3).

Building a batch's anchor graphs costs several times more than concatenating cached ones, and a data set
larger than memory cannot keep its graphs in memory (a plate anchor graph is ~35 kB, 30 per trajectory).
A :class:`GraphStore` builds every anchor graph ``(trajectory, anchor < num_anchors)`` of a task set once,
with the set's own vectorised builder, and writes them to a file next to the data; a batch then reads its
graphs with one ``preadv`` per graph straight into the batch's buffers. The process keeps only a 16-byte
index entry per graph (offset, edge count), so memory stays independent of the data set's size.

Layout: ``<data file>.graphs-<key hash>.bin`` holds per graph ``edge_index`` as int32 ``[E, 2]``, then
``edge_features`` ``[E, F]`` and ``node_features`` ``[N, Fn]`` in the set's dtype (bytes of the built
graph, so a read graph equals the built one bit for bit); ``.index.npy`` the offsets and edge counts;
``.json`` the key (data file path, size and modification time, graph spec, dtype, anchors, format) and the
node layout, written last as the completion marker. A store whose key does not match is rebuilt; files are
written atomically (temporary name, then rename).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import BinaryIO

import numpy as np
import torch

from ltsgns_pyro.graph import Graph, GraphSpec, split_graphs

FORMAT = 1


def _atomic_write(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """``write(f)`` into a temporary file next to ``path``, then rename it to ``path``."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _node_types(nodes: int, mesh: int) -> torch.Tensor:
    """Node types of one anchor graph: ``mesh`` mesh nodes (0), then kinematic nodes (1)."""
    return torch.cat([torch.zeros(mesh, dtype=torch.long), torch.ones(nodes - mesh, dtype=torch.long)])


class GraphStore:
    """The anchor graphs of a task set on disk (module docstring).

    Args:
        data_path: the task set's data file (its size and modification time are part of the key).
        spec: the graph builder's spec; dtype: the graphs' float dtype.
        num_trajectories, num_anchors: graphs ``(traj, anchor)`` for ``traj < num_trajectories``,
            ``anchor < num_anchors``.
        build: ``build(traj) -> Graph``, the batch of the anchor graphs ``0..num_anchors-1`` of one
            trajectory (graph-major, as ``AnchorGraphBuilder.batch_at`` builds them); called only when the
            store is (re)built.
        folder: where the store files go (default: next to the data file).
    """

    def __init__(
        self,
        data_path: str | os.PathLike,
        spec: GraphSpec,
        dtype: torch.dtype,
        num_trajectories: int,
        num_anchors: int,
        build: Callable[[int], Graph],
        folder: str | os.PathLike | None = None,
    ) -> None:
        data = Path(data_path).resolve()
        st = data.stat()
        self.key = dict(
            format=FORMAT, data=str(data), size=st.st_size, mtime_ns=st.st_mtime_ns, spec=dataclasses.asdict(spec),
            dtype=str(dtype), num_trajectories=num_trajectories, num_anchors=num_anchors,
        )
        digest = hashlib.sha256(json.dumps(self.key, sort_keys=True).encode()).hexdigest()[:16]
        base = (Path(folder) if folder is not None else data.parent) / f"{data.name}.graphs-{digest}"
        self.path, self._index_path, self._meta_path = (
            base.with_name(base.name + s) for s in (".bin", ".index.npy", ".json")
        )
        self.dtype, self.num_anchors, self.num_trajectories = dtype, num_anchors, num_trajectories
        self.built = False
        if not self._load():
            self._build(build)
            if not self._load():
                raise RuntimeError(f"GraphStore: {self._meta_path} unreadable right after writing it")
        self._fd: int | None = None
        self._pid: int | None = None
        self._np_dtype = torch.empty(0, dtype=dtype).numpy().dtype
        self._types = _node_types(self.num_nodes, self.num_mesh)

    def _load(self) -> bool:
        try:
            meta = json.loads(self._meta_path.read_text())
        except (OSError, ValueError):
            return False
        if meta.get("key") != self.key or not self.path.is_file():
            return False
        self.index = np.load(self._index_path)
        self.num_nodes, self.num_mesh = int(meta["num_nodes"]), int(meta["num_mesh"])
        self.edge_dim, self.node_dim = int(meta["edge_dim"]), int(meta["node_dim"])
        if self.index.shape != (self.num_trajectories * self.num_anchors, 2):
            return False
        return True

    def _build(self, build: Callable[[int], Graph]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        index = np.zeros((self.num_trajectories * self.num_anchors, 2), np.int64)
        layout: dict[str, int] = {}

        def write(f: BinaryIO) -> None:
            offset = 0
            for traj in range(self.num_trajectories):
                for anchor, g in enumerate(split_graphs(build(traj), copy=False)):
                    nodes, mesh = g.node_type.numel(), int(g.num_mesh_nodes[0])
                    if not layout:
                        layout.update(num_nodes=nodes, num_mesh=mesh, edge_dim=g.edge_features.shape[1],
                                      node_dim=g.node_features.shape[1])
                    same = (nodes, mesh) == (layout["num_nodes"], layout["num_mesh"])
                    if not same or not torch.equal(g.node_type, _node_types(nodes, mesh)):
                        raise ValueError(f"GraphStore: trajectory {traj} anchor {anchor} has another node layout")
                    blob = b"".join((
                        g.edge_index.T.to(torch.int32).contiguous().numpy().tobytes(),
                        g.edge_features.to(self.dtype).contiguous().numpy().tobytes(),
                        g.node_features.to(self.dtype).contiguous().numpy().tobytes(),
                    ))
                    f.write(blob)
                    index[traj * self.num_anchors + anchor] = offset, g.edge_index.shape[1]
                    offset += len(blob)

        _atomic_write(self.path, write)

        _atomic_write(self._index_path, lambda f: np.save(f, index))
        meta = json.dumps(dict(key=self.key, **layout), sort_keys=True).encode()
        _atomic_write(self._meta_path, lambda f: f.write(meta))
        self.built = True

    def _descriptor(self) -> int:
        if self._fd is None or self._pid != os.getpid():
            self._fd, self._pid = os.open(self.path, os.O_RDONLY), os.getpid()
        return self._fd

    def covers(self, traj_index: Sequence[int], anchors: Sequence[int]) -> bool:
        """Whether every ``(traj, anchor)`` is in the store."""
        return all(0 <= t < self.num_trajectories for t in traj_index) and all(
            0 <= a < self.num_anchors for a in anchors
        )

    def batch(self, traj_index: Sequence[int], anchors: Sequence[int]) -> Graph:
        """The batch ``batch_graphs([graph(t, a) ...])`` of the stored graphs, bit for bit: one ``preadv`` per
        graph straight into the batch's three buffers (byte slices of flat views, the bytes per graph known
        from the index, so the loop does nothing else), then one pass that widens and shifts the edge index."""
        ids = np.asarray(traj_index, np.int64) * self.num_anchors + np.asarray(anchors, np.int64)
        rows = self.index[ids]
        b, n = len(rows), self.num_nodes
        edges = rows[:, 1]
        end = np.cumsum(edges)
        total = int(end[-1]) if b else 0
        np_dtype = self._np_dtype
        index = np.empty((total, 2), np.int32)
        efeat = np.empty((total, self.edge_dim), np_dtype)
        nfeat = np.empty((b * n, self.node_dim), np_dtype)
        iv, ev, nv = (memoryview(x).cast("B") for x in (index, efeat, nfeat))
        erow, nbytes = self.edge_dim * np_dtype.itemsize, n * self.node_dim * np_dtype.itemsize
        fd, preadv = self._descriptor(), os.preadv
        spans = zip(rows[:, 0].tolist(), (end - edges).tolist(), end.tolist(), strict=True)
        got = [
            preadv(fd, (iv[8 * a : 8 * z], ev[erow * a : erow * z], nv[nbytes * k : nbytes * (k + 1)]), offset)
            for k, (offset, a, z) in enumerate(spans)
        ]
        if b and (np.asarray(got) != edges * (8 + erow) + nbytes).any():
            raise OSError(f"GraphStore: short read in {self.path} (file changed or truncated?)")
        edge_index = np.empty((2, total), np.int64)
        np.add(index.T, np.repeat(np.arange(b, dtype=np.int64) * n, edges), out=edge_index)
        return Graph(
            node_features=torch.from_numpy(nfeat),
            edge_index=torch.from_numpy(edge_index),
            edge_features=torch.from_numpy(efeat),
            node_type=self._types.repeat(b),
            node_ptr=torch.arange(b + 1) * n,
            num_mesh_nodes=torch.full((b,), self.num_mesh, dtype=torch.long),
        )

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_fd"], state["_pid"] = None, None
        return state
