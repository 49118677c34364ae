"""Benchmark of ``ltsgns_pyro.nn`` (draft): ProDMP accuracy and the MPN's split first edge layer.

(i)  ProDMP max abs error against a float64 RK4 integration of the same ODE, tau in [0.3, 3.3].
(ii) MPN forward+backward ms per graph with the split first edge layer vs. the concat form, measured
     interleaved in one run, on synthetic plate-size (81 mesh + 57 collider nodes) and tissue-size
     (361 mesh nodes + 1 gripper node) graph batches.

Usage: ``python benchmarks/bench_nn.py [--quick] [--batch 32] [--latent 128] [--repeats 7]``.
Last line: ``prodmp_max_err=E plate_split_speedup=X tissue_split_speedup=Y plate_ms_per_graph=Z``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from ltsgns_pyro.nn import MessagePassingNetwork, ProDMP, rk4_prodmp


def grid_mesh(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n x n`` node grid on [-1, 1]^2 with one diagonal per quad -> positions [n^2, 2], edges [2, M] (undirected)."""
    xs = torch.linspace(-1, 1, n)
    pos = torch.stack(torch.meshgrid(xs, xs, indexing="xy"), -1).reshape(-1, 2)
    idx = torch.arange(n * n).reshape(n, n)
    pairs = [
        (idx[:, :-1], idx[:, 1:]),  # horizontal
        (idx[:-1, :], idx[1:, :]),  # vertical
        (idx[:-1, :-1], idx[1:, 1:]),  # diagonal
    ]
    edges = torch.cat([torch.stack([a.reshape(-1), b.reshape(-1)]) for a, b in pairs], 1)
    return pos, edges


def disk_collider(center: tuple[float, float], radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """57-node disk (centre + rings of 8/16/32) with spoke and ring edges -> positions, undirected edges."""
    pts, rings, start = [torch.tensor(center)], [], 1
    for k, n in enumerate((8, 16, 32), start=1):
        ang = torch.arange(n) * 2 * math.pi / n
        pts.append(torch.tensor(center) + radius * k / 3 * torch.stack([ang.cos(), ang.sin()], -1))
        rings.append(torch.arange(start, start + n))
        start += n
    pos = torch.cat([pts[0][None], *pts[1:]])
    edges = [torch.stack([torch.zeros(8, dtype=torch.long), rings[0]])]  # spokes
    for r in rings:
        edges.append(torch.stack([r, r.roll(-1)]))  # ring edges
    for inner, outer in zip(rings[:-1], rings[1:], strict=True):
        # each outer node to the inner nodes at its angle (two per outer node on even positions)
        j = torch.arange(outer.numel())
        edges.append(torch.stack([outer, inner[j // 2]]))
        edges.append(torch.stack([outer[::2], inner[(j[::2] // 2 - 1) % inner.numel()]]))
    return pos, torch.cat(edges, 1)


def radius_edges(a: torch.Tensor, b: torch.Tensor, r: float, max_nb: int = 100) -> torch.Tensor:
    """Directed edges ``b -> a`` for pairs within radius ``r`` (at most ``max_nb`` per ``a`` node) [2, M]."""
    d = torch.cdist(a, b)
    d = torch.where(d < r, d, torch.inf)
    k = min(max_nb, b.shape[0])
    val, nb = d.topk(k, dim=1, largest=False)
    ai, slot = torch.nonzero(val.isfinite(), as_tuple=True)
    return torch.stack([nb[ai, slot], ai])


def plate_graph(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Synthetic plate-size graph: 81 mesh + 57 collider nodes, mesh/collider/contact edges."""
    g = torch.Generator().manual_seed(seed)
    mpos, medges = grid_mesh(9)
    radius = 0.15 + 0.45 * float(torch.rand((), generator=g)) * 0.25
    cx = float(torch.rand((), generator=g)) * 1.6 - 0.8
    cpos, cedges = disk_collider((cx, 1.0 + radius * 0.7), radius)
    contact = radius_edges(mpos, cpos, 0.3)  # collider -> mesh
    n_m = mpos.shape[0]
    und = [medges, cedges + n_m]
    edge_index = torch.cat(
        [torch.cat([e, e.flip(0)], 1) for e in und] + [contact + torch.tensor([[n_m], [0]]),
                                                       contact.flip(0) + torch.tensor([[0], [n_m]])], 1
    )
    n_types = [medges.shape[1] * 2, cedges.shape[1] * 2, contact.shape[1] * 2]
    etype = torch.repeat_interleave(torch.arange(3), torch.tensor(n_types))
    pos = torch.cat([mpos, cpos])
    rel = pos[edge_index[0]] - pos[edge_index[1]]
    edge_feat = torch.cat([torch.nn.functional.one_hot(etype, 3).float(), rel, rel.norm(dim=-1, keepdim=True)], 1)
    ntype = torch.cat([torch.zeros(n_m, dtype=torch.long), torch.ones(cpos.shape[0], dtype=torch.long)])
    vel = torch.zeros(pos.shape[0], 2)
    vel[n_m:, 1] = -0.02
    node_feat = torch.cat([torch.nn.functional.one_hot(ntype, 2).float(), vel], 1)
    return node_feat, edge_feat, edge_index


def tissue_graph(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Synthetic tissue-size graph: 19 x 19 = 361 mesh nodes (3D) + 1 gripper node with contact edges."""
    g = torch.Generator().manual_seed(seed)
    mpos2, medges = grid_mesh(19)
    mpos = torch.cat([mpos2, 0.01 * torch.randn(mpos2.shape[0], 1, generator=g)], 1)
    n_m = mpos.shape[0]
    grip = mpos[n_m - 19 + int(torch.randint(19, (), generator=g))][None] + 0.01
    contact = radius_edges(mpos, grip, 0.2)
    edge_index = torch.cat(
        [medges, medges.flip(0), contact + torch.tensor([[n_m], [0]]), contact.flip(0) + torch.tensor([[0], [n_m]])], 1
    )
    etype = torch.repeat_interleave(torch.arange(2), torch.tensor([2 * medges.shape[1], 2 * contact.shape[1]]))
    pos = torch.cat([mpos, grip])
    rel = pos[edge_index[0]] - pos[edge_index[1]]
    edge_feat = torch.cat([torch.nn.functional.one_hot(etype, 2).float(), rel, rel.norm(dim=-1, keepdim=True)], 1)
    ntype = torch.cat([torch.zeros(n_m, dtype=torch.long), torch.ones(1, dtype=torch.long)])
    vel = torch.zeros(pos.shape[0], 3)
    vel[n_m:] = torch.tensor([0.01, 0.0, 0.005])
    node_feat = torch.cat([torch.nn.functional.one_hot(ntype, 2).float(), vel], 1)
    return node_feat, edge_feat, edge_index


def batch_graphs(graphs: list[tuple[torch.Tensor, ...]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Concatenate graphs with node-index offsets."""
    offsets = torch.tensor([0] + [g[0].shape[0] for g in graphs]).cumsum(0)
    x = torch.cat([g[0] for g in graphs])
    ea = torch.cat([g[1] for g in graphs])
    ei = torch.cat([g[2] + off for g, off in zip(graphs, offsets, strict=False)], 1)
    return x, ea, ei


def time_fwd_bwd(model: MessagePassingNetwork, inputs: tuple[torch.Tensor, ...], split: bool) -> float:
    """One forward+backward in seconds."""
    model.split_first_layer = split
    model.zero_grad(set_to_none=True)
    t0 = time.perf_counter()
    h = model(*inputs)
    h.square().mean().backward()
    return time.perf_counter() - t0


def bench_mpn(name: str, graphs: list, latent: int, repeats: int) -> tuple[float, float]:
    """Interleaved split/concat timings -> (ms per graph split, ms per graph concat)."""
    inputs = batch_graphs(graphs)
    torch.manual_seed(0)
    model = MessagePassingNetwork(inputs[0].shape[1], inputs[1].shape[1], latent=latent)
    for split in (True, False, True, False):  # warm-up
        time_fwd_bwd(model, inputs, split)
    ts: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(repeats):
        for split in (True, False):
            ts[split].append(time_fwd_bwd(model, inputs, split))
    n = len(graphs)
    split_ms = 1e3 * statistics.median(ts[True]) / n
    concat_ms = 1e3 * statistics.median(ts[False]) / n
    print(
        f"{name}: {n} graphs, {inputs[0].shape[0]} nodes, {inputs[2].shape[1]} directed edges "
        f"({inputs[2].shape[1] / n:.0f}/graph), H={latent}: fwd+bwd split {split_ms:.3f} ms/graph, "
        f"concat {concat_ms:.3f} ms/graph, speedup {concat_ms / split_ms:.2f}x"
    )
    return split_ms, concat_ms


def bench_prodmp(num_systems: int, num_steps: int) -> float:
    """Max abs error of ProDMP vs RK4 over random w, g, y0, dy0 and tau spread over [0.3, 3.3]."""
    torch.manual_seed(0)
    p = ProDMP()
    f64 = torch.float64
    w = torch.randn(num_systems, p.num_basis, dtype=f64)
    g, y0, dy0 = (torch.randn(num_systems, dtype=f64) for _ in range(3))
    tau = torch.linspace(0.3, 3.3, num_systems, dtype=f64)
    times, ref = rk4_prodmp(p, w, g, tau, y0, dy0, num_steps=num_steps)
    err = (p.positions(w, g, tau, y0, times, dy0) - ref).abs().max().item()
    print(f"ProDMP vs RK4 ({num_systems} systems, {num_steps} steps): max abs error {err:.2e} "
          f"(trajectory max |y| {ref.abs().max().item():.2f})")
    return err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and RK4 steps")
    ap.add_argument("--batch", type=int, default=32, help="graphs per batch")
    ap.add_argument("--latent", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=7, help="timed forward+backward passes per mode")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    repeats = 3 if args.quick else args.repeats
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    err = bench_prodmp(16 if args.quick else 64, 2000 if args.quick else 4000)
    plate = bench_mpn("plate", [plate_graph(i) for i in range(args.batch)], args.latent, repeats)
    tissue = bench_mpn("tissue", [tissue_graph(i) for i in range(args.batch)], args.latent, repeats)
    print(
        f"prodmp_max_err={err:.2e} plate_split_speedup={plate[1] / plate[0]:.2f} "
        f"tissue_split_speedup={tissue[1] / tissue[0]:.2f} plate_ms_per_graph={plate[0]:.3f}"
    )


if __name__ == "__main__":
    main()
