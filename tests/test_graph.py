"""Graph construction (docs/spec.md §3): features, declared element types only, batching, invariances."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fakes import fake_plate

from ltsgns_pyro.graph import AnchorGraphBuilder, GraphSpec, batch_graphs, build_graph, unbatch_graphs


def test_plate_graph_layout():
    tr = fake_plate(0)
    builder = AnchorGraphBuilder.for_task("plate", 2)
    g = builder(tr, 3)
    n, m = tr.mesh_pos.shape[1], tr.collider_pos.shape[1]
    assert g.node_features.shape == (n + m, builder.spec.node_dim) == (n + m, 4)
    assert g.edge_features.shape[1] == builder.spec.edge_dim == 4 + 3
    types = g.edge_features[:, :4].argmax(1)
    # mesh edges both directions
    assert (types == 0).sum() == 2 * len(tr.edges)
    # collider edges along the disk triangles (12 unique edges of the 7-node disk)
    assert (types == 1).sum() == 24
    # radius edges: every pair within 0.3 at frame 3, both directions, and nothing else
    d = np.linalg.norm(tr.collider_pos[3][:, None] - tr.mesh_pos[3][None], axis=-1)
    assert (types == 2).sum() == (types == 3).sum() == (d < 0.3).sum() > 0
    src, dst = g.edge_index
    to_mesh = types == 2
    assert (src[to_mesh] >= n).all() and (dst[to_mesh] < n).all()
    # mesh-space features use the rest frame; kinematic velocity appears on collider nodes only
    mesh_e = types == 0
    rel = tr.mesh_pos[0][dst[mesh_e]] - tr.mesh_pos[0][src[mesh_e]]
    np.testing.assert_allclose(g.edge_features[mesh_e, 4:6].numpy(), rel, atol=1e-6)
    np.testing.assert_allclose(g.edge_features[mesh_e, 6].numpy(), np.linalg.norm(rel, axis=1), atol=1e-6)
    vel = (tr.collider_pos[4] - tr.collider_pos[3]) * tr.num_steps
    np.testing.assert_allclose(g.node_features[n:, 2:].numpy(), vel, atol=1e-6)
    assert (g.node_features[:n, 2:] == 0).all()


def test_max_neighbors_caps_radius_edges():
    tr = fake_plate(1)
    spec = GraphSpec(dim=2, radius=10.0, max_neighbors=3)
    g = AnchorGraphBuilder(spec)(tr, 0)
    types = g.edge_features[:, :4].argmax(1)
    assert (types == 2).sum() == 3 * tr.collider_pos.shape[1]


def test_no_collider_means_no_collider_elements():
    tr = fake_plate(2)
    spec = GraphSpec(dim=2, has_collider=False)
    g = build_graph(spec, tr.mesh_pos[0], tr.mesh_pos[0], tr.edges)
    assert spec.node_types == ("mesh",) and spec.edge_types == ("mesh",)
    assert g.node_features.shape == (tr.mesh_pos.shape[1], 1)
    assert g.edge_features.shape == (2 * len(tr.edges), 1 + 3)


def test_world_edges_option_and_translation_invariance():
    tr = fake_plate(3)
    spec = GraphSpec(dim=2, world_edges=True)
    shift = np.array([0.05, -0.03])
    g1 = build_graph(
        spec, tr.mesh_pos[0], tr.mesh_pos[5], tr.edges, tr.collider_pos[5], np.ones((7, 2)), tr.collider_faces
    )
    g2 = build_graph(
        spec,
        tr.mesh_pos[0] + shift,
        tr.mesh_pos[5] + shift,
        tr.edges,
        tr.collider_pos[5] + shift,
        np.ones((7, 2)),
        tr.collider_faces,
    )
    assert g1.edge_features.shape[1] == 4 + 6
    torch.testing.assert_close(g1.edge_features, g2.edge_features, atol=1e-6, rtol=0)
    torch.testing.assert_close(g1.edge_index, g2.edge_index)


def test_batch_and_unbatch_round_trip():
    builder = AnchorGraphBuilder.for_task("plate", 2)
    graphs = [builder(fake_plate(s), s) for s in range(3)]
    b = batch_graphs(graphs)
    assert b.num_graphs == 3 and b.node_ptr.tolist()[-1] == sum(g.node_type.numel() for g in graphs)
    assert (b.batch[b.edge_index[0]] == b.batch[b.edge_index[1]]).all()  # no edges across graphs
    for g, h in zip(graphs, unbatch_graphs(b), strict=True):
        torch.testing.assert_close(g.edge_index, h.edge_index)
        torch.testing.assert_close(g.edge_features, h.edge_features)
        torch.testing.assert_close(g.node_features, h.node_features)


def test_bad_input_is_named():
    tr = fake_plate(0)
    spec = GraphSpec(dim=2)
    with pytest.raises(ValueError, match="must both be"):
        build_graph(spec, tr.mesh_pos[0], tr.mesh_pos[0][:-1], tr.edges, tr.collider_pos[0], tr.collider_pos[0])
    with pytest.raises(ValueError, match="NaN"):
        build_graph(spec, tr.mesh_pos[0], tr.mesh_pos[0] * np.nan, tr.edges, tr.collider_pos[0], tr.collider_pos[0])
    with pytest.raises(ValueError, match="no collider positions"):
        build_graph(spec, tr.mesh_pos[0], tr.mesh_pos[0], tr.edges)
    with pytest.raises(ValueError, match="anchor 99 outside"):
        AnchorGraphBuilder(spec)(tr, 99)
