"""Data sets larger than memory (docs/spec.md §2): lazy task set, byte-bounded cache, DataLoader workers."""

from __future__ import annotations

import dataclasses
import os

import h5py
import numpy as np
import pytest
import torch

from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.data.hdf5 import CHUNK_BYTES, DatasetError, TrajectoryFile, chunk_shape, raw_layout, read_raw
from ltsgns_pyro.data.lru import ByteLRU, nbytes
from ltsgns_pyro.graph import batch_graphs, split_graphs
from ltsgns_pyro.lazy_tasks import RECORD_BYTES, LazyTaskSet
from ltsgns_pyro.loader import BatchLoader, train_loader
from ltsgns_pyro.loader import test_loader as make_test_loader
from ltsgns_pyro.tasks import TaskSet


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("lazy")
    return generate_dataset("plate", out, sizes=(4, 0, 3), seed=11, workers=1, progress=False)


def assert_same(a, b, where="batch"):
    """Recursive bitwise equality of batches (tensors: dtype and bytes; arrays; dataclasses; scalars)."""
    assert type(a) is type(b), where
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b), where
    elif dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    else:
        assert a == b, where


@pytest.mark.parametrize("context, cache_mb", [("mesh", 0.3), ("mesh", 64.0), ("pointcloud", 0.0)])
def test_lazy_batches_equal_eager_batches(data, context, cache_mb):
    eager = TaskSet(TrajectoryFile(data["train"]), context=context, num_anchors=10)
    lazy = LazyTaskSet(data["train"], cache_mb=cache_mb, context=context, num_anchors=10)
    assert lazy.cache_info()["entries"] == 0  # opening reads no trajectory into memory
    assert len(lazy) == len(eager) == 4 and lazy.num_train_tasks == eager.num_train_tasks
    epochs = (0, 1) if context == "mesh" else (0,)
    for epoch in epochs:
        pairs = list(zip(eager.train_batches(epoch, seed=3), lazy.train_batches(epoch, seed=3), strict=True))
        assert len(pairs) > 1
        for a, b in pairs:
            assert_same(a, b)
    for a, b in zip(eager.train_batches(0, resample=False), lazy.train_batches(0, resample=False), strict=True):
        assert_same(a, b)
    assert_same(lazy.trajectories[2], eager.trajectories[2])


def test_lazy_test_batches_equal_eager(data):
    eager, lazy = TaskSet(TrajectoryFile(data["test"])), LazyTaskSet(data["test"], cache_mb=0.2)
    batches = zip(eager.test_batches(5, batch_size=2, seed=1), lazy.test_batches(5, batch_size=2, seed=1), strict=True)
    for a, b in batches:
        assert_same(a, b)
        assert b.target_pos.shape == (b.num_tasks, 51, 81, 2)


def test_cache_bound_is_respected_and_evicts(data):
    lazy = LazyTaskSet(data["train"], cache_mb=0.25, num_anchors=10)
    for _ in lazy.train_batches(0):
        for cache in lazy.caches.values():
            assert cache.bytes <= cache.limit_bytes
            assert cache.bytes == sum(size for _, size in cache._items.values())
    info = lazy.cache_info()
    assert info["limit_bytes"] == int(0.25 * 2**20) and 0 < info["peak_bytes"] <= info["limit_bytes"]
    assert info["evictions"] > 0 and info["hits"] > 0
    # a trajectory entry is its arrays (positions; the topology is shared with the file's first trajectory)
    tr = lazy.trajectories[0]
    assert lazy.cache.get(0) is tr or 0 not in lazy.cache
    # a static entry: the topology is stored once per file, an entry counts only its own small part
    record = lazy.static_cache.get(3)
    assert record.traj.edges is lazy._topologies[0].edges and record.traj.faces is lazy._topologies[0].faces
    assert lazy.static_cache._size_of(record) == RECORD_BYTES < nbytes(record.traj)
    # the eager set's graph cache grows with the data; a big lazy cache holds everything once
    big = LazyTaskSet(data["train"], cache_mb=64, num_anchors=10)
    list(big.train_batches(0))
    assert big.cache_info()["evictions"] == 0 and big.cache_info()["entries"] == 2 * 4 + 4 * 10  # traj, static, graphs
    assert len(big.graph_cache) == 40 and len(big.static_cache) == 4 and big.keeps_graphs


def test_graph_cache_hits_equal_fresh_graphs_and_respect_the_bound(data):
    eager = TaskSet(TrajectoryFile(data["train"]), num_anchors=10)
    big = LazyTaskSet(data["train"], cache_mb=64, num_anchors=10)
    list(big.train_batches(0, seed=5))  # epoch 0 builds every graph and keeps them (they all fit)
    hits, batches = big.graph_cache.hits, 0
    for a, b in zip(eager.train_batches(1, seed=5), big.train_batches(1, seed=5), strict=True):
        batches += 1
        assert_same(a, b)
        # a cached graph equals the one built alone, bit for bit, and no batch shares memory with the cache
        g = big.graph_cache.get((int(b.traj_index[0]), int(b.anchor_steps[0])))
        assert_same(g, eager.graphs(eager.trajectories[int(b.traj_index[0])], int(b.anchor_steps[0])))
        assert g.edge_features.untyped_storage().data_ptr() != b.graph.edge_features.untyped_storage().data_ptr()
    assert big.graph_cache.hits - hits == big.num_train_tasks + batches  # epoch 1 found every graph (+ the checks)
    # a graph share smaller than the set's graphs: cached one by one through graph(), evicted within the bound
    small = LazyTaskSet(data["train"], cache_mb=0.8, graph_share=0.5, num_anchors=10)
    one = nbytes(small.graph(0, 0))
    for traj in range(4):
        for anchor in range(10):
            g = small.graph(traj, anchor)
            assert_same(g, eager.graph(traj, anchor))
            assert small.graph_cache.bytes <= small.graph_cache.limit_bytes
    assert small.graph_cache.evictions > 0 and 0 < len(small.graph_cache) * one < 1.2 * small.graph_cache.limit_bytes
    assert_same(small.graph(3, 9), eager.graph(3, 9))  # a hit returns the same graph
    # in batches they do not all fit: graphs are not kept and their share goes to the trajectories
    limits = small.cache.limit_bytes + small.graph_cache.limit_bytes
    for a, b in zip(eager.train_batches(0), small.train_batches(0), strict=True):
        assert_same(a, b)
    assert small.keeps_graphs is False and small.graph_cache.limit_bytes == 0 and small.cache.limit_bytes == limits


def test_graph_store_batches_equal_eager_and_a_stale_store_is_rebuilt(data, tmp_path):
    eager = TaskSet(TrajectoryFile(data["train"]), num_anchors=10)
    lazy = LazyTaskSet(data["train"], cache_mb=0.3, num_anchors=10, graph_store=tmp_path / "store")
    assert lazy.store.built and lazy.store.index.shape == (40, 2) and lazy.graph_cache.limit_bytes == 0
    for epoch in (0, 1):
        for a, b in zip(eager.train_batches(epoch, seed=2), lazy.train_batches(epoch, seed=2), strict=True):
            assert_same(a, b)
    got = list(BatchLoader(lazy, num_workers=2, prefetch_factor=2).train(0, seed=2))  # workers read the store
    for a, b in zip(eager.train_batches(0, seed=2), got, strict=True):
        assert_same(a, b)
    # the next opening finds the store; another spec or dtype gets its own; a rewritten data file a new one
    assert not LazyTaskSet(data["train"], num_anchors=10, graph_store=tmp_path / "store").store.built
    other = LazyTaskSet(data["train"], num_anchors=10, graph_store=tmp_path / "store", dtype=torch.float64)
    assert other.store.built and other.store.path != lazy.store.path
    want = TaskSet(TrajectoryFile(data["train"]), num_anchors=10, dtype=torch.float64)
    assert_same(next(iter(want.train_batches(0))), next(iter(other.train_batches(0))))
    copy = tmp_path / "copy.h5"
    copy.write_bytes(data["train"].read_bytes())
    first = LazyTaskSet(copy, num_anchors=10, graph_store=True).store
    os.utime(copy, ns=(first.key["mtime_ns"] + 10**9, first.key["mtime_ns"] + 10**9))
    second = LazyTaskSet(copy, num_anchors=10, graph_store=True).store
    assert first.built and second.built and second.path != first.path and second.path.parent == tmp_path


def test_split_graphs_inverts_batch_graphs(data):
    eager = TaskSet(TrajectoryFile(data["train"]), num_anchors=10)
    graphs = [eager.graph(t, a) for t, a in ((0, 3), (2, 0), (1, 9))]
    batch = batch_graphs(graphs)
    for copy in (True, False):
        parts = split_graphs(batch, copy=copy)
        for got, want in zip(parts, graphs, strict=True):
            assert_same(got, want)
        assert_same(batch_graphs(parts), batch)
        assert parts[0].edge_features.untyped_storage().data_ptr() != batch.edge_features.untyped_storage().data_ptr()


def test_reread_of_positions_only_equals_full_read(data, monkeypatch):
    lazy = LazyTaskSet(data["train"], cache_mb=8)
    eager = TaskSet(TrajectoryFile(data["train"]))
    lazy.trajectories[1]
    lazy.cache.discard(1)  # the per-trajectory part stays cached: the re-read fetches positions only
    assert 1 in lazy.static_cache and 1 not in lazy.cache
    monkeypatch.setattr(lazy.file, "read", lambda *a: pytest.fail("a full read although the static part is cached"))
    assert_same(lazy.trajectories[1], eager.trajectories[1])
    assert_same(lazy._positions(1), eager._positions(1))
    assert lazy.static_cache.get(1).traj.mesh_pos.nbytes == 0
    # the re-read used plain reads at the datasets' byte offsets, not h5py
    assert lazy.static_cache.get(1).layouts is not None
    lazy.cache.discard(1)
    monkeypatch.setattr(lazy.file, "read_positions", lambda *a: pytest.fail("an h5py read where pread suffices"))
    assert_same(lazy.trajectories[1], eager.trajectories[1])


def test_raw_reads_equal_h5py_reads_for_every_layout(tmp_path):
    """Contiguous, one chunk, several chunks with a partial last one: pread gives dset[()]; compressed: None."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(23, 5, 3))
    path = tmp_path / "raw.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("contiguous", data=a)
        f.create_dataset("one_chunk", data=a, chunks=a.shape)
        f.create_dataset("chunks", data=a, chunks=(4, 5, 3))  # 6 chunks, the last holds 3 of 4 rows
        f.create_dataset("gzip", data=a, chunks=(4, 5, 3), compression="gzip")
        f.create_dataset("split_rows", data=a, chunks=(4, 5, 1))
    fd = os.open(path, os.O_RDONLY)
    try:
        with h5py.File(path, "r") as f:
            for name in ("contiguous", "one_chunk", "chunks"):
                layout = raw_layout(f[name])
                assert layout is not None, name
                got = read_raw(fd, layout)
                assert got.dtype == a.dtype and np.array_equal(got, f[name][()]), name
            assert len(raw_layout(f["chunks"]).pieces) == 6
            assert raw_layout(f["gzip"]) is None and raw_layout(f["split_rows"]) is None
    finally:
        os.close(fd)


def test_byte_lru_evicts_least_recently_used():
    lru = ByteLRU(100)
    arr = {k: np.zeros(n, np.uint8) for k, n in (("a", 40), ("b", 40), ("c", 30), ("big", 101))}
    for k in ("a", "b"):
        lru.get_or_make(k, lambda k=k: arr[k])
    lru.get_or_make("a", lambda: pytest.fail("a is cached"))  # a becomes most recent
    lru.get_or_make("c", lambda: arr["c"])  # 110 > 100: evicts b, the least recently used
    assert "a" in lru and "c" in lru and "b" not in lru and lru.bytes == 70
    assert lru.get_or_make("big", lambda: arr["big"]) is arr["big"] and "big" not in lru and lru.bytes == 70
    assert lru.info()["hits"] == 1 and lru.info()["misses"] == 4 and lru.info()["evictions"] == 1
    with pytest.raises(ValueError, match="limit_bytes"):
        ByteLRU(-1)


def test_dataloader_order_and_content_independent_of_workers(data):
    lazy = LazyTaskSet(data["train"], cache_mb=0.5, num_anchors=10)
    reference = list(TaskSet(TrajectoryFile(data["train"]), num_anchors=10).train_batches(2, seed=4))
    for workers in (0, 1, 2):
        got = list(train_loader(lazy, 2, num_workers=workers, seed=4, prefetch_factor=2))
        assert len(got) == len(reference)
        for a, b in zip(reference, got, strict=True):
            assert_same(a, b, f"workers={workers}")
    test = LazyTaskSet(data["test"], cache_mb=0.5)
    ref = list(test.test_batches(10, batch_size=2))
    for a, b in zip(ref, make_test_loader(test, 10, batch_size=2, num_workers=2), strict=True):
        assert_same(a, b)


def test_batch_loader_keeps_its_workers_across_epochs(data):
    lazy = LazyTaskSet(data["train"], cache_mb=0.5, num_anchors=10)
    eager = TaskSet(TrajectoryFile(data["train"]), num_anchors=10)
    for workers in (0, 2):
        loader = BatchLoader(lazy, num_workers=workers, prefetch_factor=2)
        pids = []
        for epoch in (0, 1):
            got = list(loader.train(epoch, seed=4))
            want = list(eager.train_batches(epoch, seed=4))
            assert len(got) == len(want)
            for a, b in zip(want, got, strict=True):
                assert_same(a, b, f"workers={workers} epoch={epoch}")
            if workers:
                pids.append(sorted(w.pid for w in loader._loader._iterator._workers))
        if workers:
            assert pids[0] == pids[1] and len(pids[0]) == 2  # the same processes served both epochs
        for a, b in zip(eager.test_batches(3, batch_size=2), loader.test(3, batch_size=2), strict=True):
            assert_same(a, b)


def test_writer_chunks_along_frames(data):
    assert chunk_shape((51, 81, 2), 8) == (51, 81, 2)  # a plate trajectory is one chunk
    assert chunk_shape((1001, 2000, 3), 8) == (CHUNK_BYTES // 48000, 2000, 3)  # big: whole frames per chunk
    assert chunk_shape((), 8) is None and chunk_shape((0, 3), 8) is None
    with h5py.File(data["train"]) as f:
        d = f["traj_00000/mesh_pos"]
        assert d.chunks == chunk_shape(d.shape, 8) and f["traj_00000/faces"].chunks is not None


def test_lazy_rejects_bad_arguments(data, tmp_path):
    with pytest.raises(ValueError, match="cache_mb"):
        LazyTaskSet(data["train"], cache_mb=-1)
    with pytest.raises(ValueError, match="graph_share"):
        LazyTaskSet(data["train"], graph_share=0.9)
    with pytest.raises(ValueError, match="normalised"):
        LazyTaskSet(TrajectoryFile(data["train"], normalized=False))
    with pytest.raises(ValueError, match="num_workers"):
        train_loader(LazyTaskSet(data["train"]), 0, num_workers=-1)


def test_pickled_lazy_set_reopens_the_file_with_an_empty_cache(data):
    import pickle

    lazy = LazyTaskSet(data["train"], cache_mb=8, num_anchors=5)
    first = next(iter(lazy.train_batches(0)))
    assert lazy.cache_info()["entries"] > 0
    clone = pickle.loads(pickle.dumps(lazy))  # what a spawned DataLoader worker receives
    assert clone.cache_info()["entries"] == 0 and clone.cache_info()["limit_bytes"] == lazy.cache_info()["limit_bytes"]
    assert_same(first, next(iter(clone.train_batches(0))))


def test_graph_store_gather_reads_only_raw_rows_and_equals_eager(data, monkeypatch):
    """With a graph store, batches after a trajectory's first read come from plain row reads at the offsets
    in the gather tables (no h5py, no whole-trajectory read), with or without a cache, bit for bit."""
    eager = TaskSet(TrajectoryFile(data["train"]), num_anchors=10)
    for cache_mb in (0.0, 0.3):
        lazy = LazyTaskSet(data["train"], cache_mb=cache_mb, num_anchors=10, graph_store=True)
        for a, b in zip(eager.train_batches(0, seed=6), lazy.train_batches(0, seed=6), strict=True):
            assert_same(a, b, f"cache_mb={cache_mb} epoch=0")  # first reads (or the store's build) fill the tables
        with h5py.File(data["train"]) as f:
            want = [raw_layout(f[f"traj_{i:05d}/mesh_pos"]).pieces[0][0] for i in range(4)]
        assert lazy._mesh_at.tolist() == want and lazy._mask_of.tolist() == [0] * 4
        with monkeypatch.context() as m:
            for name in ("read", "read_positions", "read_positions_raw"):
                m.setattr(lazy.file, name, lambda *a, name=name: pytest.fail(f"{name} where row reads suffice"))
            m.setattr(lazy, "_entry", lambda *a: pytest.fail("a trajectory read where row reads suffice"))
            for a, b in zip(eager.train_batches(1, seed=6), lazy.train_batches(1, seed=6), strict=True):
                assert_same(a, b, f"cache_mb={cache_mb} epoch=1")
        # rows of a batch's tasks only: from each task's anchor to its last context frame
        b = next(iter(lazy.train_plan(0, seed=6)))
        lazy._gather_frames(list(b.traj_index), [list(b.anchors), b.context_steps])
        need = int(sum(ctx.max() + 1 - a for a, ctx in zip(b.anchors, b.context_steps, strict=True)))
        assert lazy._scratch.shape[0] >= need and lazy._scratch.shape[1] == 81 * 2
    test, want = LazyTaskSet(data["test"], cache_mb=0.0, graph_store=True), TaskSet(TrajectoryFile(data["test"]))
    for a, b in zip(want.test_batches(5, batch_size=2), test.test_batches(5, batch_size=2), strict=True):
        assert_same(a, b)


def test_graph_store_gather_detects_corrupt_and_truncated_positions(data, tmp_path):
    path = tmp_path / "copy.h5"
    path.write_bytes(data["train"].read_bytes())
    lazy = LazyTaskSet(path, cache_mb=0.0, num_anchors=10, graph_store=tmp_path / "store")
    row = 81 * 2 * 8
    fd = os.open(path, os.O_WRONLY)
    try:  # frame 12 of trajectory 2 turns NaN after the set validated it
        os.pwrite(fd, np.full(81 * 2, np.nan).tobytes(), int(lazy._mesh_at[2]) + 12 * row)
    finally:
        os.close(fd)
    with pytest.raises(DatasetError, match="trajectory 2: positions contain NaN or Inf"):
        lazy.make_batch([1, 2], [0, 9], np.array([[5], [12]]), id_space="train")
    lazy.make_batch([1, 2], [0, 9], np.array([[5], [11]]), id_space="train")  # frames it does not read are fine
    os.truncate(path, int(lazy._mesh_at[3]) + row)
    with pytest.raises(DatasetError, match="short read"):
        lazy.make_batch([3], [0], np.array([[40]]), id_space="train")


def test_target_steps_outside_the_trajectory_are_refused_eager_and_lazy(data, tmp_path):
    """Row reads at byte offsets would read past (or before) a trajectory's positions: frames outside [0, T]
    are refused in make_batch for both sets, and by the lazy gather itself (before, lazy returned other bytes
    for T + 30 and another frame than eager for -1)."""
    eager = TaskSet(TrajectoryFile(data["train"]), num_anchors=10)
    lazy = LazyTaskSet(data["train"], cache_mb=0.0, num_anchors=10, graph_store=tmp_path / "store")
    T = eager.num_steps
    for ts in (eager, lazy):
        assert ts.make_batch([0, 1], [0, 5], np.array([[3], [9]]), id_space="train", target_steps=[T]).num_tasks == 2
        for bad in ([T + 1], [T + 30], [-1]):
            with pytest.raises(ValueError, match="target_steps"):
                ts.make_batch([0, 1], [0, 5], np.array([[3], [9]]), id_space="train", target_steps=bad)
    with pytest.raises(IndexError, match="outside"):
        lazy._gather_frames([0, 1], [[0, 5], [np.array([3]), np.array([T + 30])]])


def test_row_gather_serves_trajectories_with_more_distinct_masks_than_topologies(data, tmp_path, monkeypatch):
    """The mask table is by value, not bounded by MAX_TOPOLOGIES (the tissue's grip column gives up to 19
    masks; before, trajectories beyond the 8th distinct mask were never entered and every batch holding one
    fell back to whole-trajectory reads). Here: 4 distinct masks against a topology table of 1."""
    import ltsgns_pyro.lazy_tasks as lazy_tasks

    path = tmp_path / "masks.h5"
    path.write_bytes(data["train"].read_bytes())
    with h5py.File(path, "r+") as f:
        for j in range(4):
            m = f[f"traj_{j:05d}/prescribed"][()]
            m[j] = not m[j]
            f[f"traj_{j:05d}/prescribed"][...] = m
    monkeypatch.setattr(lazy_tasks, "MAX_TOPOLOGIES", 1)
    eager = TaskSet(TrajectoryFile(path), num_anchors=10)
    lazy = LazyTaskSet(path, cache_mb=0.0, num_anchors=10, graph_store=tmp_path / "store")
    for a, b in zip(eager.train_batches(0, seed=6), lazy.train_batches(0, seed=6), strict=True):
        assert_same(a, b)
    assert lazy._mask_of.tolist() == [0, 1, 2, 3] and (lazy._mesh_at >= 0).all()
    want = list(eager.train_batches(1, seed=6))
    monkeypatch.setattr(TaskSet, "_gather_frames", lambda *a: pytest.fail("generic gather where row reads suffice"))
    for a, b in zip(want, lazy.train_batches(1, seed=6), strict=True):
        assert_same(a, b)
