"""Benchmark: time of a full-trajectory prediction, LTS-GNS vs an MGN rollout, beside the FEM simulator.

For each task (plate: 50 steps, tissue: 100 steps), in one run on the same machine and the same batch of
``B`` simulated trajectories (normalised coordinates), with the paper's network sizes (untrained weights;
MGN's normalisers filled with the batch's statistics so its rollout moves like a trained one):

* FEM: seconds of the ground-truth simulator per trajectory (``generate_plate`` / ``generate_tissue``).
* LTS-GNS: the whole trajectory (all T+1 frames) from one decoder pass + one ProDMP evaluation, the
  encoder output cached as after inference (``ltsgns``), and with the encoder run too (``+enc``).
* MGN: ``T`` autoregressive steps, each rebuilding the graph from the predicted positions with torch ops
  (:func:`ltsgns_pyro.baselines.rollout`).

Times are per trajectory (batch time / B), the median of ``--repeats`` runs, under ``torch.no_grad``.
Usage: ``python benchmarks/bench_rollout.py [--quick] [--batch B] [--repeats R] [--threads N] [--device D]``.
Last line (the tissue task): ``ltsgns_s=A mgn_s=B mgn_over_ltsgns=R fem_over_ltsgns=Q mgn_over_ltsgns_with_encoder=W``
(``W``: MGN over LTS-GNS with the encoder pass included).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP threads distort timings on shared CPUs

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ltsgns_pyro.baselines import MeshStepModel, MGNConfig, TrajectoryTensors, rollout  # noqa: E402
from ltsgns_pyro.data.hdf5 import Normalization  # noqa: E402
from ltsgns_pyro.families import family  # noqa: E402
from ltsgns_pyro.graph import AnchorGraphBuilder  # noqa: E402
from ltsgns_pyro.model import LTSGNS, ModelConfig  # noqa: E402
from ltsgns_pyro.scenes import SimulationError  # noqa: E402
from ltsgns_pyro.tasks import TaskSet  # noqa: E402


def simulate(task: str, count: int) -> tuple[list, float]:
    """``count`` trajectories and the FEM seconds per trajectory (rejected draws skipped, not timed)."""
    trajs, times, seed = [], [], 0
    while len(trajs) < count:
        t0 = time.perf_counter()
        try:
            tr = family(task).generator(seed=1000 + seed, nu="discrete")
        except SimulationError:
            seed += 1
            continue
        times.append(time.perf_counter() - t0)
        trajs.append(tr)
        seed += 1
    norm = Normalization.fit(trajs)
    return [norm.normalize(t) for t in trajs], float(np.mean(times))


def timed(fn, repeats: int, device: str) -> tuple[float, object]:
    """Median seconds of ``repeats`` calls and the last call's result."""
    out, result = [], None
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        result = fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        out.append(time.perf_counter() - t0)
    return statistics.median(out), result


@torch.no_grad()
def bench_task(task: str, batch: int, repeats: int, device: str) -> dict[str, float]:
    trajs, fem_s = simulate(task, batch)
    torch.manual_seed(0)
    tr0 = trajs[0]
    steps = tr0.num_steps
    # LTS-GNS (paper sizes: 5 blocks x 2 repeats; the family preset gives decoder 128 plate / 256 tissue)
    tasks = TaskSet(trajs, AnchorGraphBuilder.for_task(task, tr0.dim))
    lts = LTSGNS(tasks.graphs.spec, ModelConfig.for_family(task)).to(device).eval()
    tb = tasks.make_batch(range(batch), [0] * batch, np.zeros((batch, 0), dtype=np.int64)).to(device)
    z = torch.zeros(batch, lts.config.z_dim, device=device)
    frames = torch.arange(steps + 1, device=device)
    enc = lts.encode(tb)
    lts_s, lts_pred = timed(lambda: lts.predict(tb, z, steps=frames, encoding=enc), repeats, device)
    lts_enc_s, _ = timed(lambda: lts.predict(tb, z, steps=frames), repeats, device)
    # MGN (paper sizes: 5 blocks x 1 repeat), normalisers filled from the batch's one-step pairs
    mgn = MeshStepModel.for_task(task, tr0.dim, tr0.edges, tr0.collider_faces, MGNConfig()).to(device)
    data = TrajectoryTensors.from_trajectories(trajs, device=device)
    mgn.train()
    for b in range(batch):
        k = torch.arange(steps, device=device)
        mgn.loss(data.state(torch.full_like(k, b), k), data.mesh_pos[b, 1:])
    mgn.eval()
    mgn_s, pred = timed(lambda: rollout(mgn, data), repeats, device)
    assert pred.shape == lts_pred.shape == data.mesh_pos.shape and torch.isfinite(pred).all()
    lts_s, lts_enc_s, mgn_s = lts_s / batch, lts_enc_s / batch, mgn_s / batch
    row = dict(steps=steps, fem_s=fem_s, ltsgns_s=lts_s, ltsgns_enc_s=lts_enc_s, mgn_s=mgn_s)
    print(
        f"{task:7s} T={steps:3d} B={batch:2d} | FEM {fem_s:8.4f} s | LTS-GNS {lts_s * 1e3:8.3f} ms "
        f"(+enc {lts_enc_s * 1e3:8.3f} ms) | MGN {mgn_s * 1e3:9.2f} ms | MGN/LTS-GNS {mgn_s / lts_s:7.1f}x "
        f"(+enc {mgn_s / lts_enc_s:6.1f}x) | FEM/LTS-GNS {fem_s / lts_s:9.0f}x | FEM/MGN {fem_s / mgn_s:7.1f}x",
        flush=True,
    )
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="B = 2, 2 repeats (about a minute)")
    ap.add_argument("--batch", type=int, default=None, help="trajectories per batch (default 8, quick 2)")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats, median reported (default 5)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: steadier on a shared CPU)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    batch = args.batch or (2 if args.quick else 8)
    repeats = args.repeats or (2 if args.quick else 5)
    print(f"device={args.device} threads={args.threads} batch={batch} repeats={repeats} (times per trajectory)")
    rows = {task: bench_task(task, batch, repeats, args.device) for task in ("plate", "tissue")}
    r = rows["tissue"]
    print(
        f"ltsgns_s={r['ltsgns_s']:.5f} mgn_s={r['mgn_s']:.4f} mgn_over_ltsgns={r['mgn_s'] / r['ltsgns_s']:.1f} "
        f"fem_over_ltsgns={r['fem_s'] / r['ltsgns_s']:.0f} "
        f"mgn_over_ltsgns_with_encoder={r['mgn_s'] / r['ltsgns_enc_s']:.1f}"
    )


if __name__ == "__main__":
    main()
