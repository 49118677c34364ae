"""Scene state -> graph tensors (docs/spec.md §3).

Nodes are the mesh nodes followed by the kinematic nodes (plate: disk collider; tissue: gripper). Node
features: one-hot node type and the kinematic velocity (zero on mesh nodes). Edge families, each with its
own one-hot type, built only if the scene has them:

* ``mesh``: mesh–mesh, both directions; features are the mesh-space (rest frame) relative position
  ``x_dst - x_src`` and its norm;
* ``collider``: collider–collider along the collider's own triangles (plate disk);
* ``to_mesh`` / ``from_mesh``: kinematic node -> mesh node and back, for pairs closer than a radius
  (the family's, ``ltsgns_pyro.families``: 0.3 plate, 0.2 tissue, normalised coordinates) at the graph's
  frame, at most ``max_neighbors`` mesh nodes per kinematic node (the nearest).

Kinematic edges have no mesh space; their relative-position slot holds the world-space relative position.
Option ``world_edges``: append the world-space relative position and its norm to every edge.

A batch of graphs is one big graph with offset node indices (:func:`batch_graphs`); ``node_ptr`` and
``batch`` map nodes back to graphs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ltsgns_pyro.families import family
from ltsgns_pyro.scenes.mesh import edges_from_cells
from ltsgns_pyro.scenes.trajectory import Trajectory

NODE_TYPES = ("mesh", "collider")
EDGE_TYPES = ("mesh", "collider", "to_mesh", "from_mesh")


@dataclass(frozen=True)
class GraphSpec:
    """Which element types a task's graphs contain, and how they are connected (docs/spec.md §3).

    Feature widths depend only on the spec, so every graph of a task has the same layout.
    """

    dim: int
    has_collider: bool = True
    collider_edges: bool = True
    radius: float = 0.3
    max_neighbors: int = 100
    world_edges: bool = False

    @classmethod
    def for_task(cls, task: str, dim: int | None = None, world_edges: bool = False) -> GraphSpec:
        """The family's settings from the registry (``ltsgns_pyro.families``; plate: disk with its own edges,
        radius 0.3; tissue: gripper, radius 0.2). ``dim`` defaults to the family's and must match it."""
        fam = family(task)
        if dim is not None and dim != fam.dim:
            raise ValueError(f"GraphSpec.for_task: the {task!r} family is {fam.dim}D, got dim={dim}")
        g = fam.graph
        return cls(
            dim=fam.dim,
            has_collider=g.has_collider,
            collider_edges=g.collider_edges,
            radius=g.radius,
            max_neighbors=g.max_neighbors,
            world_edges=world_edges,
        )

    @property
    def node_types(self) -> tuple[str, ...]:
        return NODE_TYPES if self.has_collider else NODE_TYPES[:1]

    @property
    def edge_types(self) -> tuple[str, ...]:
        if not self.has_collider:
            return ("mesh",)
        return EDGE_TYPES if self.collider_edges else ("mesh", "to_mesh", "from_mesh")

    @property
    def node_dim(self) -> int:
        return len(self.node_types) + (self.dim if self.has_collider else 0)

    @property
    def edge_dim(self) -> int:
        return len(self.edge_types) + (self.dim + 1) * (2 if self.world_edges else 1)


@dataclass
class Graph:
    """Graph tensors (one graph or a batch of graphs concatenated with index offsets).

    Attributes:
        node_features: ``[N, spec.node_dim]``.
        edge_index: ``[2, E]`` long, row 0 source, row 1 destination.
        edge_features: ``[E, spec.edge_dim]``.
        node_type: ``[N]`` long, index into ``spec.node_types``.
        node_ptr: ``[G+1]`` long, nodes of graph g are ``node_ptr[g]:node_ptr[g+1]``.
        num_mesh_nodes: ``[G]`` long, the first ``num_mesh_nodes[g]`` nodes of each graph are mesh nodes.
    """

    node_features: torch.Tensor
    edge_index: torch.Tensor
    edge_features: torch.Tensor
    node_type: torch.Tensor
    node_ptr: torch.Tensor
    num_mesh_nodes: torch.Tensor

    @property
    def num_graphs(self) -> int:
        return int(self.node_ptr.numel()) - 1

    @property
    def mesh_mask(self) -> torch.Tensor:
        """``[N]`` bool, True on mesh nodes."""
        return self.node_type == 0

    @property
    def batch(self) -> torch.Tensor:
        """``[N]`` long, graph id of every node."""
        counts = self.node_ptr[1:] - self.node_ptr[:-1]
        return torch.repeat_interleave(torch.arange(self.num_graphs, device=counts.device), counts)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Graph:
        """Move to a device; float tensors optionally to ``dtype``."""
        f = dict(device=device, dtype=dtype)
        return Graph(
            self.node_features.to(**f),
            self.edge_index.to(device),
            self.edge_features.to(**f),
            self.node_type.to(device),
            self.node_ptr.to(device),
            self.num_mesh_nodes.to(device),
        )


def _edge_features(rel: torch.Tensor, type_id: int, spec: GraphSpec, world: torch.Tensor | None) -> torch.Tensor:
    onehot = rel.new_zeros(rel.shape[0], len(spec.edge_types))
    onehot[:, type_id] = 1.0
    parts = [onehot, rel, rel.norm(dim=1, keepdim=True)]
    if spec.world_edges:
        parts += [world, world.norm(dim=1, keepdim=True)]
    return torch.cat(parts, dim=1)


def build_graph(
    spec: GraphSpec,
    mesh_rest: np.ndarray | torch.Tensor,
    mesh_now: np.ndarray | torch.Tensor,
    edges: np.ndarray | torch.Tensor,
    collider_now: np.ndarray | torch.Tensor | None = None,
    collider_vel: np.ndarray | torch.Tensor | None = None,
    collider_faces: np.ndarray | None = None,
    dtype: torch.dtype = torch.float32,
) -> Graph:
    """One graph at a frame (docs/spec.md §3). Positions in normalised coordinates.

    Args:
        mesh_rest: ``[N, D]`` rest (frame-0) mesh positions: mesh-space edge features.
        mesh_now: ``[N, D]`` mesh positions at the graph's frame (world-space and radius edges).
        edges: ``[E, 2]`` undirected mesh edges.
        collider_now, collider_vel: ``[M, D]`` kinematic positions and per-frame velocity at the frame.
        collider_faces: triangles over the collider nodes (for collider–collider edges).
    """
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    rest, now = t(mesh_rest), t(mesh_now)
    if rest.shape != now.shape or rest.ndim != 2 or rest.shape[1] != spec.dim:
        raise ValueError(
            f"build_graph: mesh_rest {tuple(rest.shape)} and mesh_now {tuple(now.shape)} must both be [N, {spec.dim}]"
        )
    if not (torch.isfinite(rest).all() and torch.isfinite(now).all()):
        raise ValueError("build_graph: mesh positions contain NaN or Inf")
    n = rest.shape[0]
    e = torch.as_tensor(np.asarray(edges), dtype=torch.long)
    if e.numel() and (e.min() < 0 or e.max() >= n):
        raise ValueError(f"build_graph: edges index nodes outside [0, {n})")
    c = cv = None
    if spec.has_collider:
        if collider_now is None or collider_vel is None:
            raise ValueError("build_graph: the spec has a collider but no collider positions/velocity were given")
        c, cv = t(collider_now), t(collider_vel)
        if c.ndim != 2 or c.shape[1] != spec.dim or cv.shape != c.shape:
            raise ValueError(f"build_graph: collider positions/velocity must be [M, {spec.dim}], got {tuple(c.shape)}")
        if not (torch.isfinite(c).all() and torch.isfinite(cv).all()):
            raise ValueError("build_graph: collider positions contain NaN or Inf")
        c, cv = c.unsqueeze(0), cv.unsqueeze(0)
    # one code path: the batched builder with B = 1, in float64, cast at the end
    g = BatchGraphBuilder(spec, e, collider_faces)(rest.unsqueeze(0), now.unsqueeze(0), c, cv)
    return Graph(
        node_features=g.node_features.to(dtype),
        edge_index=g.edge_index,
        edge_features=g.edge_features.to(dtype),
        node_type=g.node_type,
        node_ptr=g.node_ptr,
        num_mesh_nodes=g.num_mesh_nodes,
    )


def batch_graphs(graphs: Sequence[Graph]) -> Graph:
    """Concatenate graphs into one, offsetting node indices."""
    if not graphs:
        raise ValueError("batch_graphs: no graphs given")
    sizes = torch.tensor([g.node_type.numel() for g in graphs])
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), sizes.cumsum(0)])
    return Graph(
        node_features=torch.cat([g.node_features for g in graphs]),
        edge_index=torch.cat([g.edge_index + o for g, o in zip(graphs, offsets[:-1], strict=True)], 1),
        edge_features=torch.cat([g.edge_features for g in graphs]),
        node_type=torch.cat([g.node_type for g in graphs]),
        node_ptr=offsets,
        num_mesh_nodes=torch.cat([g.num_mesh_nodes for g in graphs]),
    )


def unbatch_graphs(graph: Graph) -> list[Graph]:
    """Split a batched graph back into its graphs (inverse of :func:`batch_graphs`)."""
    out = []
    src_graph = graph.batch[graph.edge_index[0]]
    for g in range(graph.num_graphs):
        a, b = int(graph.node_ptr[g]), int(graph.node_ptr[g + 1])
        sel = src_graph == g
        out.append(
            Graph(
                node_features=graph.node_features[a:b],
                edge_index=graph.edge_index[:, sel] - a,
                edge_features=graph.edge_features[sel],
                node_type=graph.node_type[a:b],
                node_ptr=torch.tensor([0, b - a]),
                num_mesh_nodes=graph.num_mesh_nodes[g : g + 1],
            )
        )
    return out


def split_graphs(graph: Graph, copy: bool = True) -> list[Graph]:
    """The graphs of a batch whose edges are grouped graph by graph (:func:`batch_graphs`' order, or
    ``BatchGraphBuilder(..., graph_major=True)``); ``batch_graphs(split_graphs(g))`` equals ``g`` bit for bit.

    ``copy=False`` gives views into one fresh copy of the batch's tensors (cheap; the pieces keep that copy
    alive together), ``copy=True`` independent tensors per graph (for a cache that evicts graphs one by one).
    Batches in another edge order go through :func:`unbatch_graphs`.
    """
    b = graph.num_graphs
    edge_graph = graph.batch[graph.edge_index[0]]
    if edge_graph.numel() and bool((edge_graph[1:] < edge_graph[:-1]).any()):
        return unbatch_graphs(graph)
    edges = torch.bincount(edge_graph, minlength=b).tolist()
    nodes = (graph.node_ptr[1:] - graph.node_ptr[:-1]).tolist()
    local = graph.edge_index - graph.node_ptr[:-1][edge_graph]  # a fresh tensor
    fresh = (lambda t: t) if copy else torch.clone  # with copy, every piece is cloned below
    parts = zip(
        fresh(graph.node_features).split(nodes),
        local.split(edges, 1),
        fresh(graph.edge_features).split(edges),
        fresh(graph.node_type).split(nodes),
        fresh(graph.num_mesh_nodes).split(1),
        strict=True,
    )
    out = []
    for nf, ei, ef, nt, nm in parts:
        if copy:
            nf, ei, ef, nt, nm = nf.clone(), ei.clone(), ef.clone(), nt.clone(), nm.clone()
        out.append(Graph(nf, ei, ef, nt, torch.tensor([0, nt.numel()]), nm))
    return out


def mesh_node_index(graph: Graph) -> torch.Tensor:
    """``[G, N_mesh]`` indices of the mesh nodes of every graph (all graphs must have equal mesh size)."""
    n = graph.num_mesh_nodes
    if (n != n[0]).any():
        raise ValueError(f"mesh_node_index: graphs have different mesh node counts {n.unique().tolist()}")
    return graph.node_ptr[:-1].unsqueeze(1) + torch.arange(int(n[0]), device=n.device)


class AnchorGraphBuilder:
    """Builds the anchor graph of a trajectory at a frame (docs/spec.md §3); the factory ``TaskSet`` is given.

    The kinematic velocity node feature is the per-frame displacement times ``T`` (velocity per unit
    trajectory time, so its scale does not depend on the number of recorded steps).
    """

    def __init__(self, spec: GraphSpec) -> None:
        self.spec = spec

    @classmethod
    def for_task(cls, task: str, dim: int | None = None, world_edges: bool = False) -> AnchorGraphBuilder:
        return cls(GraphSpec.for_task(task, dim, world_edges=world_edges))

    def __call__(self, traj: Trajectory, anchor: int, dtype: torch.dtype = torch.float32) -> Graph:
        if not 0 <= anchor <= traj.num_steps:
            raise ValueError(f"AnchorGraphBuilder: anchor {anchor} outside [0, {traj.num_steps}]")
        nxt = min(anchor + 1, traj.num_steps)
        vel = (traj.collider_pos[nxt] - traj.collider_pos[nxt - 1]) * traj.num_steps
        has = self.spec.has_collider
        return build_graph(
            self.spec,
            traj.mesh_pos[0],
            traj.mesh_pos[anchor],
            traj.edges,
            traj.collider_pos[anchor] if has else None,
            vel if has else None,
            traj.collider_faces,
            dtype=dtype,
        )

    def batch(self, graphs: Sequence[Graph]) -> Graph:
        return batch_graphs(graphs)

    def batch_at(
        self, trajs: Sequence[Trajectory], anchors: Sequence[int], dtype: torch.dtype = torch.float32
    ) -> Graph:
        """``batch_graphs([self(tr, a, dtype) for tr, a in zip(trajs, anchors)])``, bit for bit, in one pass.

        When the trajectories share their mesh and collider topology (``edges``, ``collider_faces``: the same
        arrays or equal ones) the B graphs are built by one :class:`BatchGraphBuilder` call (float64, edges in
        graph-major order, cast to ``dtype`` at the end, as :func:`build_graph` does), about 4x cheaper than B
        separate builds; otherwise, or for a subclass that builds its graphs differently, graph by graph.
        """
        anchors = [int(a) for a in anchors]
        if len(trajs) != len(anchors) or not trajs:
            raise ValueError(f"AnchorGraphBuilder.batch_at: {len(trajs)} trajectories and {len(anchors)} anchors")
        first = trajs[0]
        same = type(self).__call__ is AnchorGraphBuilder.__call__ and all(
            _same_array(tr.edges, first.edges)
            and _same_array(tr.collider_faces, first.collider_faces)
            and tr.mesh_pos.shape[1:] == first.mesh_pos.shape[1:]
            and tr.collider_pos.shape[1:] == first.collider_pos.shape[1:]
            and tr.num_steps == first.num_steps
            for tr in trajs
        )
        if not same:
            return batch_graphs([self(tr, a, dtype) for tr, a in zip(trajs, anchors, strict=True)])
        steps = first.num_steps
        if min(anchors) < 0 or max(anchors) > steps:
            raise ValueError(f"AnchorGraphBuilder: anchors {anchors} outside [0, {steps}]")
        rest = np.stack([tr.mesh_pos[0] for tr in trajs])
        now = np.stack([tr.mesh_pos[a] for tr, a in zip(trajs, anchors, strict=True)])
        f64 = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))  # noqa: E731
        c = cv = None
        if self.spec.has_collider:
            nxt = [min(a + 1, steps) for a in anchors]
            c = np.stack([tr.collider_pos[a] for tr, a in zip(trajs, anchors, strict=True)])
            after = np.stack([tr.collider_pos[k] for tr, k in zip(trajs, nxt, strict=True)])
            before = np.stack([tr.collider_pos[k - 1] for tr, k in zip(trajs, nxt, strict=True)])
            c, cv = f64(c), f64((after - before) * steps)
        g = self._builder(first.edges, first.collider_faces)(f64(rest), f64(now), c, cv, graph_major=True)
        g.node_features, g.edge_features = g.node_features.to(dtype), g.edge_features.to(dtype)
        return g

    def _builder(self, edges: np.ndarray, collider_faces: np.ndarray) -> BatchGraphBuilder:
        """The batched builder of one topology (the last few kept: a task set has one topology)."""
        cache = self.__dict__.setdefault("_builders", [])
        for e, cf, builder in cache:
            if _same_array(e, edges) and _same_array(cf, collider_faces):
                return builder
        builder = BatchGraphBuilder(self.spec, edges, collider_faces)
        cache.insert(0, (edges, collider_faces, builder))
        del cache[4:]
        return builder


def _same_array(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Identical or equal arrays (identity first: task sets share one topology array between trajectories)."""
    if a is b:
        return True
    if a is None or b is None:
        return False
    return a.shape == b.shape and np.array_equal(a, b)


# ---- torch-native batched builder (docs/spec.md §3; for MGN rollouts on predicted positions) -----------------------


def radius_pairs(
    collider_now: torch.Tensor, mesh_now: torch.Tensor, radius: float, max_neighbors: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Kinematic -> mesh pairs closer than ``radius``, at most ``max_neighbors`` nearest per kinematic node.

    Args:
        collider_now: ``[B, M, D]`` kinematic positions; mesh_now: ``[B, N, D]`` mesh positions.
    Returns:
        ``(graph, collider, mesh)`` long ``[P]`` each, ordered by graph, kinematic node, then distance
        (equal distances by mesh index): the order :func:`build_graph` uses within one graph. Torch ops only:
        ``cdist``, then a sort of the pairs inside the radius only (a few per kinematic node), not a
        ``topk`` over all mesh nodes.
    """
    b, m, n = collider_now.shape[0], collider_now.shape[1], mesh_now.shape[1]
    dist = torch.cdist(collider_now, mesh_now).reshape(b * m, n)
    row, mesh = (dist < radius).nonzero(as_tuple=True)  # row-major: row, then mesh index
    order = torch.sort(dist[row, mesh], stable=True).indices
    order = order[torch.sort(row[order], stable=True).indices]  # by row, then distance, then mesh index
    row, mesh = row[order], mesh[order]
    if row.numel():
        counts = torch.bincount(row, minlength=b * m)
        if int(counts.max()) > max_neighbors:  # keep the max_neighbors nearest of each kinematic node
            start = torch.cumsum(counts, 0) - counts
            keep = torch.arange(row.numel(), device=row.device) - start[row] < max_neighbors
            row, mesh = row[keep], mesh[keep]
    return torch.div(row, m, rounding_mode="floor"), row % m, mesh


def _graph_major(
    edge_index: torch.Tensor, edge_features: torch.Tensor, b: int, mesh: int, coll: int, pair_graph: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reorder family-major edges (``b·mesh`` mesh, ``b·coll`` collider, then the radius pairs twice, ordered by
    graph ``pair_graph``) graph by graph, keeping the family order inside every graph."""
    dev = edge_index.device
    pairs = torch.bincount(pair_graph, minlength=b)  # radius pairs per graph
    start = torch.cumsum(mesh + coll + 2 * pairs, 0) - (mesh + coll + 2 * pairs)  # first edge of every graph
    first_pair = torch.cumsum(pairs, 0) - pairs
    to_mesh = start[pair_graph] + mesh + coll + torch.arange(pair_graph.numel(), device=dev) - first_pair[pair_graph]
    dest = torch.cat([
        (start.unsqueeze(1) + torch.arange(mesh, device=dev)).reshape(-1),
        (start.unsqueeze(1) + mesh + torch.arange(coll, device=dev)).reshape(-1),
        to_mesh,
        to_mesh + pairs[pair_graph],
    ])
    return (
        torch.empty_like(edge_index).index_copy_(1, dest, edge_index),
        torch.empty_like(edge_features).index_copy_(0, dest, edge_features),
    )


class BatchGraphBuilder:
    """Batched graphs of one mesh topology built with torch ops only (no NumPy round trip), docs/spec.md §3.

    :func:`build_graph` is this builder with ``B = 1`` (both tested against an independent brute-force
    reference: ``tests/test_graph_torch.py``); it builds ``B`` states at once and on any positions: the rest frame and
    the mesh and collider edge index are fixed at construction, the world-space features and the
    kinematic↔mesh radius edges are recomputed on every call from the current (e.g. predicted)
    positions, on their device and in their dtype. Used by the MGN rollouts (``ltsgns_pyro.baselines``).
    Edges are grouped by family over the whole batch (mesh, collider, to_mesh, from_mesh), so
    :func:`unbatch_graphs` recovers every graph with :func:`build_graph`'s edge order.

    Args:
        spec: the task's :class:`GraphSpec`.
        edges: ``[E, 2]`` undirected mesh edges (shared by every graph of the batch).
        collider_faces: triangles over the collider nodes (collider–collider edges), or None.
    """

    def __init__(
        self, spec: GraphSpec, edges: np.ndarray | torch.Tensor, collider_faces: np.ndarray | torch.Tensor | None = None
    ) -> None:
        self.spec = spec
        e = torch.as_tensor(np.asarray(edges), dtype=torch.long)
        if e.ndim != 2 or e.shape[1] != 2:
            raise ValueError(f"BatchGraphBuilder: edges must be [E, 2], got {tuple(e.shape)}")
        self.mesh_src = torch.cat([e[:, 0], e[:, 1]])
        self.mesh_dst = torch.cat([e[:, 1], e[:, 0]])
        self.num_mesh_hint = int(e.max()) + 1 if e.numel() else 0
        cs = cd = torch.zeros(0, dtype=torch.long)
        if spec.has_collider and spec.collider_edges and collider_faces is not None and len(collider_faces):
            ce = torch.as_tensor(edges_from_cells(np.asarray(collider_faces)), dtype=torch.long)
            cs, cd = torch.cat([ce[:, 0], ce[:, 1]]), torch.cat([ce[:, 1], ce[:, 0]])
        self.coll_src, self.coll_dst = cs, cd
        self._index_on: dict[torch.device, tuple[torch.Tensor, ...]] = {}

    def _index(self, device: torch.device) -> tuple[torch.Tensor, ...]:
        """The fixed edge index tensors on ``device`` (copied once per device, not once per step)."""
        if device not in self._index_on:
            self._index_on[device] = tuple(
                t.to(device) for t in (self.mesh_src, self.mesh_dst, self.coll_src, self.coll_dst)
            )
        return self._index_on[device]

    def __call__(
        self,
        mesh_rest: torch.Tensor,
        mesh_now: torch.Tensor,
        collider_now: torch.Tensor | None = None,
        collider_vel: torch.Tensor | None = None,
        graph_major: bool = False,
    ) -> Graph:
        """Batched :class:`Graph` of ``B`` states: graph ``b`` holds nodes ``b·(N+M) .. (b+1)·(N+M) − 1``.

        Args:
            mesh_rest: ``[B, N, D]`` rest (frame-0) mesh positions (mesh-space features).
            mesh_now: ``[B, N, D]`` current mesh positions (world-space features, radius edges).
            collider_now, collider_vel: ``[B, M, D]`` kinematic positions and velocity feature.
            graph_major: order the edges graph by graph (each graph's mesh, collider, to_mesh, from_mesh
                edges), the order of :func:`batch_graphs` over per-graph :func:`build_graph` s, instead of
                family by family over the whole batch.
        """
        spec = self.spec
        if mesh_now.ndim != 3 or mesh_rest.shape != mesh_now.shape or mesh_now.shape[2] != spec.dim:
            raise ValueError(
                f"BatchGraphBuilder: mesh_rest {tuple(mesh_rest.shape)} and mesh_now {tuple(mesh_now.shape)} "
                f"must both be [B, N, {spec.dim}]"
            )
        b, n, d = mesh_now.shape
        if n < self.num_mesh_hint:
            raise ValueError(f"BatchGraphBuilder: edges index {self.num_mesh_hint} mesh nodes, positions hold {n}")
        dev, dt = mesh_now.device, mesh_now.dtype
        m = 0
        if spec.has_collider:
            if collider_now is None or collider_vel is None:
                raise ValueError("BatchGraphBuilder: the spec has a collider but no collider positions/velocity")
            if collider_now.ndim != 3 or collider_now.shape[::2] != (b, d) or collider_vel.shape != collider_now.shape:
                raise ValueError(
                    f"BatchGraphBuilder: collider positions/velocity must be [{b}, M, {d}], "
                    f"got {tuple(collider_now.shape)} / {tuple(collider_vel.shape)}"
                )
            m = collider_now.shape[1]
        per = n + m
        off = (torch.arange(b, device=dev) * per).unsqueeze(1)  # [B, 1]
        src, dst, cs, cd = self._index(dev)
        rest, now = mesh_rest.to(dt), mesh_now
        index = [torch.stack([(src + off).reshape(-1), (dst + off).reshape(-1)])]
        feats = [_edge_features(
                (rest[:, dst] - rest[:, src]).reshape(-1, d), 0, spec, (now[:, dst] - now[:, src]).reshape(-1, d)
            )]
        node_type = torch.zeros(b, n, dtype=torch.long, device=dev)
        vel = now.new_zeros(b, n, d)
        if spec.has_collider:
            c = collider_now.to(dt)
            types = spec.edge_types
            if cs.numel():
                rel = (c[:, cd] - c[:, cs]).reshape(-1, d)
                index.append(torch.stack([(cs + off + n).reshape(-1), (cd + off + n).reshape(-1)]))
                feats.append(_edge_features(rel, types.index("collider"), spec, rel))
            gi, ci, mi = radius_pairs(c, now, spec.radius, spec.max_neighbors)
            rel = now[gi, mi] - c[gi, ci]
            cg, mg = gi * per + n + ci, gi * per + mi
            index += [torch.stack([cg, mg]), torch.stack([mg, cg])]
            feats += [
                _edge_features(rel, types.index("to_mesh"), spec, rel),
                _edge_features(-rel, types.index("from_mesh"), spec, -rel),
            ]
            node_type = torch.cat([node_type, torch.ones(b, m, dtype=torch.long, device=dev)], 1)
            vel = torch.cat([vel, collider_vel.to(dt)], 1)
        onehot = torch.nn.functional.one_hot(node_type, len(spec.node_types)).to(dt)
        node_features = torch.cat([onehot, vel], 2) if spec.has_collider else onehot
        edge_index, edge_features = torch.cat(index, 1), torch.cat(feats, 0)
        if graph_major and spec.has_collider and b > 1:
            edge_index, edge_features = _graph_major(edge_index, edge_features, b, src.numel(), cs.numel(), gi)
        return Graph(
            node_features=node_features.reshape(b * per, -1),
            edge_index=edge_index,
            edge_features=edge_features,
            node_type=node_type.reshape(-1),
            node_ptr=torch.arange(b + 1, device=dev) * per,
            num_mesh_nodes=torch.full((b,), n, dtype=torch.long, device=dev),
        )
