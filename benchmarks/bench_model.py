"""Benchmark of the LTS-GNS model on simulated plate and tissue graphs (issue: the generative model).

Measured side by side in one run:

1. ProDMP max abs error against a float64 RK4 integration of the same ODE (τ spread over [0.3, 3.3]), for
   the default phase basis and the time-basis option (``prodmp_max_err`` is the larger of the two).
2. MPN forward+backward ms per graph with the split first edge layer vs the concatenation form (same
   weights), on a batch of plate graphs and a batch of tissue graphs built from simulated trajectories.
3. S = 32 target-density evaluations (log p̃ and ∇_z log p̃, one z per task each) on one plate task batch,
   reusing the encoder result (``model.target``) vs re-running the encoder for every evaluation
   (``cache_speedup``); also all S samples in one vectorised call, as inference runs it.

Usage: ``python benchmarks/bench_model.py [--quick] [--samples 32] [--threads N]``.
Last line: ``prodmp_max_err=E concat_speedup=X cache_speedup=Y plate_ms_per_graph=Z``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP threads distort timings on shared CPUs

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ltsgns_pyro.data.hdf5 import Normalization  # noqa: E402
from ltsgns_pyro.graph import AnchorGraphBuilder, batch_graphs  # noqa: E402
from ltsgns_pyro.model import LTSGNS, ModelConfig  # noqa: E402
from ltsgns_pyro.nn import MessagePassingNetwork, ProDMP, dense, rk4_prodmp  # noqa: E402
from ltsgns_pyro.scenes import generate_plate, generate_tissue  # noqa: E402
from ltsgns_pyro.tasks import TaskSet  # noqa: E402


def prodmp_error(num_systems: int, num_steps: int) -> float:
    f64 = torch.float64
    errors = []
    for basis in ("phase", "time"):
        torch.manual_seed(0)
        p = ProDMP(basis=basis, tau_min=ModelConfig().tau_min)
        w = 3 * torch.randn(num_systems, p.num_basis, dtype=f64)
        g, y0, dy0 = (torch.randn(num_systems, dtype=f64) for _ in range(3))
        tau = torch.linspace(0.3, 3.3, num_systems, dtype=f64)
        times, ref = rk4_prodmp(p, w, g, tau, y0, dy0, num_steps=num_steps)
        errors.append((p.positions(w, g, tau, y0, times, dy0) - ref).abs().max().item())
        print(
            f"ProDMP ({basis} basis) vs RK4: {num_systems} systems, {num_steps} RK4 steps, "
            f"max abs error {errors[-1]:.2e} (trajectory range {ref.abs().max().item():.1f})"
        )
    return max(errors)


def normalized(trajs):
    norm = Normalization.fit(trajs)
    return [norm.normalize(t) for t in trajs]


def time_fwd_bwd(model, graph, split: bool) -> float:
    model.split_first_layer = split
    model.zero_grad(set_to_none=True)
    t0 = time.perf_counter()
    h = model(graph.node_features, graph.edge_features, graph.edge_index)
    h.square().mean().backward()
    return time.perf_counter() - t0


def mpn_split_vs_concat(name: str, graphs, repeats: int) -> tuple[float, float]:
    g = batch_graphs(graphs)
    torch.manual_seed(0)
    mpn = MessagePassingNetwork(g.node_features.shape[1], g.edge_features.shape[1], latent=128, repeats=2)
    for split in (True, False):
        time_fwd_bwd(mpn, g, split)
    ts = {True: [], False: []}
    for _ in range(repeats):
        for split in (True, False):  # interleaved, so drifts in machine load hit both alike
            ts[split].append(time_fwd_bwd(mpn, g, split))
    n = len(graphs)
    split_ms, concat_ms = (1e3 * statistics.median(ts[s]) / n for s in (True, False))
    print(
        f"MPN {name}: {n} graphs, {g.node_features.shape[0] / n:.0f} nodes and {g.edge_index.shape[1] / n:.0f} "
        f"directed edges per graph: split {split_ms:.2f} ms/graph, concat {concat_ms:.2f} ms/graph, "
        f"speedup {concat_ms / split_ms:.2f}x"
    )
    return split_ms, concat_ms


def cache_speedup(trajs, samples: int, context: int) -> float:
    """S target evaluations (one z per task each) with and without reusing the encoder, plus one
    vectorised call of all S samples; returns re-encoded / reused for the per-sample loop."""
    ts = TaskSet(trajs, AnchorGraphBuilder.for_task("plate", 2))
    batch = next(ts.test_batches(context, batch_size=len(trajs)))
    torch.manual_seed(0)
    model = LTSGNS(ts.graphs.spec, ModelConfig())
    prior = model.prior()
    zs = torch.randn(samples, batch.num_tasks, 8, requires_grad=True)

    def run(mode: str) -> float:
        t0 = time.perf_counter()
        f = model.target(batch) if mode != "re-encoded" else None
        if mode == "vectorised":
            lp = f(zs)
            (grad,) = torch.autograd.grad(lp.sum(), zs)
        else:
            for i in range(samples):
                z = zs[i]
                if f is not None:
                    lp = f(z)
                else:  # what the target does, the encoder included every time
                    with torch.no_grad():
                        enc = model.encode(batch)
                    with dense.frozen_weights():
                        lp = prior.log_prob(z) + model.log_likelihood(batch, z, enc)
                (grad,) = torch.autograd.grad(lp.sum(), z)
        assert torch.isfinite(grad).all()
        return time.perf_counter() - t0

    modes = ("re-encoded", "reused", "vectorised")
    for m in modes:
        run(m)  # warm-up
    t = {m: [] for m in modes}
    for _ in range(3):
        for m in modes:  # interleaved
            t[m].append(run(m))
    t = {m: statistics.median(v) for m, v in t.items()}
    print(
        f"{samples} target evaluations (log p̃ + ∇z) of {batch.num_tasks} plate tasks, C={context}: "
        f"one z per call re-encoding every call {t['re-encoded']:.3f} s, reusing the encoder {t['reused']:.3f} s "
        f"({t['re-encoded'] / t['reused']:.2f}x); all {samples} in one vectorised call {t['vectorised']:.3f} s "
        f"({t['re-encoded'] / t['vectorised']:.2f}x)"
    )
    return t["re-encoded"] / t["reused"]


def main() -> None:
    ap = argparse.ArgumentParser(description="LTS-GNS model benchmark")
    ap.add_argument("--quick", action="store_true", help="fewer graphs and repeats (< 60 s)")
    ap.add_argument("--samples", type=int, default=32, help="z samples per task (S)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    err = prodmp_error(16 if args.quick else 64, 2000 if args.quick else 4000)
    n_plate = 4 if args.quick else 8
    plates = normalized([generate_plate(s) for s in range(n_plate)])
    tissue = normalized([generate_tissue(0)])
    repeats = 3 if args.quick else 7
    pb = AnchorGraphBuilder.for_task("plate", 2)
    tb = AnchorGraphBuilder.for_task("tissue", 3)
    plate_graphs = [pb(t, a) for t in plates for a in np.linspace(0, 49, 32 // n_plate).astype(int)]
    tissue_graphs = [tb(tissue[0], int(a)) for a in np.linspace(0, 99, 8 if args.quick else 16).astype(int)]
    p_split, p_concat = mpn_split_vs_concat("plate", plate_graphs, repeats)
    t_split, t_concat = mpn_split_vs_concat("tissue", tissue_graphs, repeats)
    cache = cache_speedup(plates, args.samples, context=10)
    print(f"tissue split/concat speedup {t_concat / t_split:.2f}x")
    print(
        f"prodmp_max_err={err:.2e} concat_speedup={p_concat / p_split:.2f} cache_speedup={cache:.2f} "
        f"plate_ms_per_graph={p_split:.2f}"
    )


if __name__ == "__main__":
    main()
