"""Torch-native batched graph builder (docs/spec.md §3): it and ``build_graph`` (the builder with B = 1) equal an
independent brute-force reference per graph, also on moved positions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from fakes import fake_plate

from ltsgns_pyro.graph import BatchGraphBuilder, GraphSpec, build_graph, radius_pairs, unbatch_graphs
from ltsgns_pyro.scenes.mesh import edges_from_cells


def brute_force_graph(spec, rest, now, edges, coll, vel, collider_faces):
    """docs/spec.md §3 spelled out with Python loops: (edge_index [2, E], edge_features [E, F], node_features)."""
    types = list(spec.edge_types)
    n, m = len(rest), len(coll)

    def feat(kind, rel, world):
        row = [1.0 if t == kind else 0.0 for t in types] + list(rel) + [float(np.linalg.norm(rel))]
        if spec.world_edges:
            row += list(world) + [float(np.linalg.norm(world))]
        return row

    pairs, rows = [], []
    directed = [(int(a), int(b)) for a, b in edges] + [(int(b), int(a)) for a, b in edges]
    for s_, d_ in directed:
        pairs.append((s_, d_))
        rows.append(feat("mesh", rest[d_] - rest[s_], now[d_] - now[s_]))
    ce = edges_from_cells(np.asarray(collider_faces))
    for s_, d_ in [(int(a), int(b)) for a, b in ce] + [(int(b), int(a)) for a, b in ce]:
        pairs.append((n + s_, n + d_))
        rows.append(feat("collider", coll[d_] - coll[s_], coll[d_] - coll[s_]))
    near = []
    for c in range(m):
        dist = [float(np.linalg.norm(now[j] - coll[c])) for j in range(n)]
        order = sorted(range(n), key=lambda j: dist[j])[: spec.max_neighbors]
        near += [(c, j) for j in order if dist[j] < spec.radius]
    for c, j in near:
        pairs.append((n + c, j))
        rows.append(feat("to_mesh", now[j] - coll[c], now[j] - coll[c]))
    for c, j in near:
        pairs.append((j, n + c))
        rows.append(feat("from_mesh", coll[c] - now[j], coll[c] - now[j]))
    nodes = [[1.0, 0.0, 0.0, 0.0] for _ in range(n)] + [[0.0, 1.0, *vel[c]] for c in range(m)]
    return torch.tensor(pairs).T, torch.tensor(rows, dtype=torch.float64), torch.tensor(nodes, dtype=torch.float64)


def _states(trajs, frame, jitter=0.0, seed=0):
    rng = np.random.default_rng(seed)
    now = np.stack([t.mesh_pos[frame] for t in trajs])
    now = now + jitter * rng.normal(size=now.shape)
    rest = np.stack([t.mesh_pos[0] for t in trajs])
    coll = np.stack([t.collider_pos[frame] for t in trajs])
    vel = np.stack([t.collider_pos[frame + 1] - t.collider_pos[frame] for t in trajs])
    return rest, now, coll, vel


@pytest.mark.parametrize("world_edges", [False, True])
@pytest.mark.parametrize("jitter", [0.0, 0.05])
def test_batched_torch_builder_equals_build_graph(world_edges, jitter):
    trajs = [fake_plate(s) for s in range(3)]
    spec = GraphSpec(dim=2, radius=0.3, world_edges=world_edges)
    rest, now, coll, vel = _states(trajs, 6, jitter)  # jitter: "predicted" positions off the recorded path
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    g = BatchGraphBuilder(spec, trajs[0].edges, trajs[0].collider_faces)(t(rest), t(now), t(coll), t(vel))
    assert g.num_graphs == 3
    parts = unbatch_graphs(g)
    radius_edges = 0
    for b, tr in enumerate(trajs):
        index, efeat, nfeat = brute_force_graph(spec, rest[b], now[b], tr.edges, coll[b], vel[b], tr.collider_faces)
        one = build_graph(spec, rest[b], now[b], tr.edges, coll[b], vel[b], tr.collider_faces, dtype=torch.float64)
        for got in (parts[b], one):
            torch.testing.assert_close(got.edge_index, index, rtol=0, atol=0)
            torch.testing.assert_close(got.edge_features, efeat, rtol=0, atol=1e-12)
            torch.testing.assert_close(got.node_features, nfeat, rtol=0, atol=0)
            assert got.node_type.tolist() == [0] * len(rest[b]) + [1] * len(coll[b])
        radius_edges += int((efeat[:, 2] == 1).sum())
    assert radius_edges > 0  # the state really has collider-mesh edges


def test_radius_pairs_match_brute_force_and_cap():
    gen = torch.Generator().manual_seed(0)
    mesh, coll = torch.rand(2, 30, 3, generator=gen), torch.rand(2, 4, 3, generator=gen)
    gi, ci, mi = radius_pairs(coll, mesh, radius=0.4, max_neighbors=100)
    d = torch.cdist(coll, mesh)
    want = {(b, c, j) for b, c, j in (d < 0.4).nonzero().tolist()}
    assert set(zip(gi.tolist(), ci.tolist(), mi.tolist(), strict=True)) == want
    gi, ci, mi = radius_pairs(coll, mesh, radius=10.0, max_neighbors=5)
    assert gi.numel() == 2 * 4 * 5
    # the kept ones are the 5 nearest of each kinematic node
    for b in range(2):
        for c in range(4):
            sel = (gi == b) & (ci == c)
            assert set(mi[sel].tolist()) == set(d[b, c].argsort()[:5].tolist())


def test_builder_errors_name_the_problem():
    tr = fake_plate(0)
    spec = GraphSpec(dim=2)
    builder = BatchGraphBuilder(spec, tr.edges, tr.collider_faces)
    x = torch.as_tensor(tr.mesh_pos[:2])
    c = torch.as_tensor(tr.collider_pos[:2])
    with pytest.raises(ValueError, match="must both be"):
        builder(x, x[:, :-1], c, c)
    with pytest.raises(ValueError, match="no collider positions"):
        builder(x, x)
    with pytest.raises(ValueError, match="collider positions/velocity must be"):
        builder(x, x, c[:1], c[:1])


def test_radius_pairs_order_ties_by_mesh_index():
    """Equal distances (a kinematic node midway between mesh nodes) come in mesh-index order, the rest by distance."""
    mesh = torch.tensor([[[1.0, 0.0], [-1.0, 0.0], [0.0, 0.5], [0.0, -1.0], [0.0, 3.0]]], dtype=torch.float64)
    coll = torch.zeros(1, 1, 2, dtype=torch.float64)
    gi, ci, mi = radius_pairs(coll, mesh, radius=2.0, max_neighbors=100)
    assert mi.tolist() == [2, 0, 1, 3] and gi.tolist() == ci.tolist() == [0, 0, 0, 0]
    assert radius_pairs(coll, mesh, radius=2.0, max_neighbors=2)[2].tolist() == [2, 0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_at_equals_batch_graphs_of_single_builds(dtype):
    """AnchorGraphBuilder.batch_at (one vectorised pass, graph-major edges) == batch_graphs of per-graph builds."""
    from ltsgns_pyro.graph import AnchorGraphBuilder, batch_graphs

    trajs = [fake_plate(s, steps=12) for s in range(4)]
    trajs = [trajs[0]] + [dataclasses.replace(t, edges=trajs[0].edges.copy()) for t in trajs[1:]]  # equal, not same
    builder = AnchorGraphBuilder(GraphSpec(dim=2, radius=0.3))
    anchors = [0, 5, 12, 7]
    got = builder.batch_at(trajs, anchors, dtype)
    want = batch_graphs([builder(t, a, dtype) for t, a in zip(trajs, anchors, strict=True)])
    for name in ("node_features", "edge_index", "edge_features", "node_type", "node_ptr", "num_mesh_nodes"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and torch.equal(a, b), name
    assert int((want.edge_features[:, 2] == 1).sum()) > 0  # radius edges present
    other = dataclasses.replace(trajs[1], edges=trajs[1].edges[:-1])  # another topology: graph by graph
    mixed = builder.batch_at([trajs[0], other], [3, 3], dtype)
    ref = batch_graphs([builder(trajs[0], 3, dtype), builder(other, 3, dtype)])
    assert torch.equal(mixed.edge_index, ref.edge_index) and torch.equal(mixed.edge_features, ref.edge_features)
    with pytest.raises(ValueError, match="anchors"):
        builder.batch_at(trajs[:1], [13])
