"""Benchmark of meta-training and test-time inference (issue: meta-training, evaluation and the main job).

Measured side by side in one run, on simulated trajectories and the paper-sized models (untrained: speed only):

1. θ-step throughput on plate tasks (plate-paper model, batch cost 60): ms per graph for one training step
   (SEMTRUX update + forward/backward + Adam), the share of SEMTRUX in it, and the Pyro-native θ step
   (``Trace_ELBO(num_particles=32, vectorize_particles=True)`` on the σ-rescaled model) against the manual
   one on the same batches.
2. Test-time inference per task for 1 / 10 / 100 SEMTRUX iterations (plate, C = 10, mesh context).
3. One target evaluation (log p̃ and ∇_z for K·N_c = 120 samples per task) with point-cloud context against
   mesh context at the same C (plate C = 10; without ``--quick`` also C = 1 and 30; tissue C = 10),
   interleaved rounds, with the Chamfer of ``likelihood.py`` (``ltsgns_pyro.nearest``: on the CPU the
   compiled search) with z from the prior and with posterior-like z (concentrated, spread 0.01), beside the
   torch searches (the previous code: sample-mean candidates, blocked dense) and, without ``--quick``, the
   dense reference formula; a line per case ``TASK_CC: pointcloud_target_s=.. mesh_target_s=..
   pointcloud_over_mesh=.. pointcloud_posterior_over_mesh=..``.
4. A learned full tissue trajectory against the FEM simulator for the same trajectory, single thread both,
   each after a warm-up: prediction alone (anchor graph + encoder + decoder + ProDMP), and prediction + 100
   SEMTRUX iterations (tissue-paper model; ``--quick`` times 10 iterations and scales by 10), and the prediction
   with bfloat16 matrix products (``torch.autocast``; a line ``learned_bf16_vs_fem=``, not in the last line: an
   option that changes the predictions), and the fp32 prediction with BLAS layers and the plain torch ops
   (``set_linear_backend("blas")``, ``set_fused_backend("torch")``: the kernels before ``nn/dense.py`` and
   ``nn/fused.py``; line ``learned_blas_vs_fem=``), all three interleaved. Ratios of CPU time
   (``time.process_time``: a shared core does not inflate it), wall times beside them.

Usage: ``python benchmarks/bench_train.py [--quick] [--threads N]``. Last line:
``train_ms_per_graph=X semtrux_share=Y infer100_s_per_task=Z learned_vs_fem=R learned_with_inference_vs_fem=Q``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import replace

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from inference import CallableTarget  # noqa: E402
from ltsgns_pyro import likelihood, nearest  # noqa: E402
from ltsgns_pyro.data.hdf5 import Normalization  # noqa: E402
from ltsgns_pyro.graph import AnchorGraphBuilder  # noqa: E402
from ltsgns_pyro.nn import dense, fused  # noqa: E402
from ltsgns_pyro.scenes import generate_plate, generate_tissue  # noqa: E402
from ltsgns_pyro.scenes.tissue import _settled as tissue_settled  # noqa: E402
from ltsgns_pyro.tasks import TaskSet  # noqa: E402
from ltsgns_pyro.train import preset  # noqa: E402
from ltsgns_pyro.train.components import build_model, semtrux_config  # noqa: E402
from ltsgns_pyro.train.loop import epoch_batches, make_guide, make_predictor  # noqa: E402
from ltsgns_pyro.train.step import theta_step  # noqa: E402


def tasks_of(trajs, task: str, context: str = "mesh") -> TaskSet:
    norm = Normalization.fit(trajs)
    trajs = [norm.normalize(t) for t in trajs]
    return TaskSet(trajs, AnchorGraphBuilder.for_task(task, trajs[0].dim), context=context)


def bench_theta_step(plate: TaskSet, steps: int) -> tuple[float, float, float]:
    cfg = preset("plate-paper")
    out = {}
    shares = []
    for mode in ("manual", "svi"):
        torch.manual_seed(0)
        model = build_model(plate, cfg)
        guide = make_guide(model, plate.num_train_tasks, cfg, 0)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
        tc = replace(cfg.train, theta_step=mode)
        per_graph = []
        for i, batch in enumerate(epoch_batches(plate, cfg, 0, 0)):
            if i > steps:
                break
            s = theta_step(model, guide, opt, batch, tc, 0, i)
            if i:  # the first step warms up
                per_graph.append(1e3 * s.step_s / s.batch_size)
                if mode == "manual":
                    shares.append(s.semtrux_s / s.step_s)
        out[mode] = statistics.median(per_graph)
    share = statistics.median(shares)
    print(
        f"θ step (plate-paper model, batch cost 60, {steps} steps): manual {out['manual']:.1f} ms/graph "
        f"(SEMTRUX share {share:.2f}), Pyro Trace_ELBO {out['svi']:.1f} ms/graph, "
        f"svi/manual {out['svi'] / out['manual']:.2f}"
    )
    return out["manual"], share, out["svi"]


def bench_inference(plate: TaskSet, iters: list[int], num_tasks: int) -> dict[int, float]:
    cfg = preset("plate-paper")
    torch.manual_seed(0)
    model = build_model(plate, cfg)
    for p in model.parameters():
        p.requires_grad_(False)
    batch = next(plate.test_batches(10, batch_size=num_tasks))
    out = {}
    for n in iters:
        pred = make_predictor(model, len(plate), cfg, 0, iters=n)
        out[n] = pred.infer(batch) / batch.num_tasks
        print(f"test-time inference, {n:>3d} SEMTRUX iterations, C = 10: {out[n]:.3f} s/task ({batch.num_tasks} tasks)")
    return out


def dense_chamfer(pred, cloud, mask=None):
    d2 = (pred.unsqueeze(-2) - cloud.unsqueeze(-3)).square().sum(-1)
    return d2.amin(-1).mean(-1) + d2.amin(-2).mean(-1)


def _timed(fn) -> tuple[float, float]:
    """``(wall_s, cpu_s)`` of one call; CPU time (``time.process_time``) is robust to other jobs on a shared core."""
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def bench_pointcloud(trajs, num_tasks: int, repeats: int, dense: bool, task: str = "plate", C: int = 10) -> float:
    """One target evaluation (log p̃ and ∇_z) with mesh and point-cloud context, interleaved; CPU-time ratio."""
    cfg = preset(f"{task}-paper")
    mesh = tasks_of(trajs, task, "mesh")
    pc = tasks_of(trajs, task, "pointcloud")
    torch.manual_seed(0)
    model = build_model(mesh, cfg)
    for p in model.parameters():
        p.requires_grad_(False)
    sc = semtrux_config("SEMTRUX", 3, 8, 40)
    S = sc.num_components * sc.samples_per_component
    z = torch.randn(S, num_tasks, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    # posterior-like samples: z concentrated around one point (the sample-mean candidate search certifies them)
    z_post = z[:1] + 0.01 * torch.randn(z.shape, dtype=z.dtype, generator=torch.Generator().manual_seed(1))
    variants = {"mesh": (mesh, None, z), "pointcloud": (pc, None, z), "pointcloud_post": (pc, None, z_post),
                "torch": (pc, "torch", z), "torch_post": (pc, "torch", z_post)}
    if dense:
        variants["dense"] = (pc, dense_chamfer, z)
    targets = {name: CallableTarget(model.target(next(ts.test_batches(C, batch_size=num_tasks)), 0.01))
               for name, (ts, _, _) in variants.items()}
    glob = likelihood.chamfer_log_factor.__globals__
    real = glob["chamfer_distance"]
    applies = [(g_, g_["compiled_applies"]) for g_ in (glob, vars(nearest))]
    wall: dict[str, list[float]] = {name: [] for name in variants}
    cpu: dict[str, list[float]] = {name: [] for name in variants}
    try:
        for rep in range(repeats + 1):  # round 0 warms up; rounds alternate the variants
            for name, (_, chamfer, zz) in variants.items():
                glob["chamfer_distance"] = real if chamfer in (None, "torch") else chamfer
                for g_, fn in applies:  # "torch": the torch searches (sample-mean candidates, blocked dense)
                    g_["compiled_applies"] = (lambda _p: False) if chamfer == "torch" else fn
                w, c = _timed(lambda: targets[name].log_density_and_grad(zz))  # noqa: B023
                if rep:
                    wall[name].append(w)
                    cpu[name].append(c)
    finally:
        glob["chamfer_distance"] = real
        for g_, fn in applies:
            g_["compiled_applies"] = fn
    med = {name: statistics.median(v) for name, v in cpu.items()}
    medw = {name: statistics.median(v) for name, v in wall.items()}
    msg = (
        f"one target evaluation (log p and grad), {task}, C = {C}, {num_tasks} tasks x {S} samples, median of "
        f"{repeats} interleaved rounds, CPU s (wall s): mesh {med['mesh']:.3f} ({medw['mesh']:.3f}), point cloud "
        f"{med['pointcloud']:.3f} ({medw['pointcloud']:.3f}); point cloud / mesh {med['pointcloud'] / med['mesh']:.2f} "
        f"(wall {medw['pointcloud'] / medw['mesh']:.2f}); point cloud with posterior-like z (spread 0.01) "
        f"{med['pointcloud_post']:.3f} (/ mesh {med['pointcloud_post'] / med['mesh']:.2f}); with the torch searches "
        f"(the previous code) {med['torch']:.3f} / {med['torch_post']:.3f} (/ mesh {med['torch'] / med['mesh']:.2f} / "
        f"{med['torch_post'] / med['mesh']:.2f})"
    )
    if dense:
        msg += f", dense reference Chamfer {med['dense']:.3f} (/ mesh {med['dense'] / med['mesh']:.2f})"
    print(msg)
    ratio = med["pointcloud"] / med["mesh"]
    print(f"{task}_C{C}: pointcloud_target_s={med['pointcloud']:.4f} mesh_target_s={med['mesh']:.4f} "
          f"pointcloud_over_mesh={ratio:.2f} pointcloud_posterior_over_mesh={med['pointcloud_post'] / med['mesh']:.2f}")
    return ratio


def bench_fem(quick: bool) -> tuple[float, float]:
    """Learned full tissue trajectory vs the FEM simulator for the same trajectory (single thread both).

    FEM: ``generate_tissue`` at its default sub-steps with BLAS limited to one thread (as data generation runs),
    after a warm-up run of 2 steps. Learned: anchor graph + encoder + decoder + ProDMP for all 101 frames (one
    z), after a warm-up call, median of repeated calls. Ratios use CPU time (``time.process_time``), which a
    shared core does not inflate; wall times are printed beside them.
    """
    out = []
    with threadpool_limits(limits=1, user_api="blas"):
        generate_tissue(11, num_steps=2)  # warm-up
        tissue_settled.clear()  # time the whole trajectory, its settle included (the warm-up cached it)
        fem_w, fem_c = _timed(lambda: out.append(generate_tissue(11)))
        second = out[0] if quick else generate_tissue(12)  # the task set's normalisation needs two trajectories
    ts = tasks_of([out[0], second], "tissue")
    cfg = preset("tissue-paper")
    torch.manual_seed(0)
    model = build_model(ts, cfg)
    for p in model.parameters():
        p.requires_grad_(False)
    z = torch.zeros(1, 8)

    def learned() -> None:
        ts._graphs.clear()  # the anchor graph is part of the prediction
        batch = ts.make_batch([0], [0], np.zeros((1, 0), dtype=np.int64), "test")
        with torch.inference_mode():
            model.predict(batch, z)

    def learned_bf16() -> None:  # the same prediction with bfloat16 matrix products (torch.autocast)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            learned()

    def learned_plain() -> None:  # the same fp32 prediction with BLAS layers and unfused torch ops (before)
        lb, fb = dense.linear_backend(), fused.fused_backend()
        dense.set_linear_backend("blas")
        fused.set_fused_backend("torch")
        try:
            learned()
        finally:
            dense.set_linear_backend(lb)
            fused.set_fused_backend(fb)

    learned()
    learned_bf16()
    learned_plain()
    runs, runs16, runs_plain = [], [], []
    for _ in range(5 if quick else 15):  # interleaved
        runs.append(_timed(learned))
        runs16.append(_timed(learned_bf16))
        runs_plain.append(_timed(learned_plain))
    pred_w = statistics.median(r[0] for r in runs)
    pred_c = statistics.median(r[1] for r in runs)
    pred16_c = statistics.median(r[1] for r in runs16)
    plain_c = statistics.median(r[1] for r in runs_plain)
    batch = next(ts.test_batches(10, batch_size=1))
    n = 10 if quick else 100
    pred = make_predictor(model, len(ts), replace(cfg, eval=replace(cfg.eval, samples_per_component=40)), 0, iters=n)
    pred.infer(batch)  # warm-up
    inf_w, inf_c = _timed(lambda: pred.infer(batch))
    inf_w, inf_c = inf_w * (100 / n), inf_c * (100 / n)
    print(
        f"tissue trajectory ({ts.num_steps} steps, {batch.anchor_pos.shape[1]} nodes), CPU s (wall s): FEM "
        f"{fem_c:.2f} ({fem_w:.2f}), learned prediction {1e3 * pred_c:.1f} ms ({1e3 * pred_w:.1f} ms): "
        f"{fem_c / pred_c:.0f}x (wall {fem_w / pred_w:.0f}x); prediction + 100 SEMTRUX iterations "
        f"{inf_c + pred_c:.2f} s: {fem_c / (inf_c + pred_c):.2f}x" + (" [10 iterations timed, x10]" if quick else "")
    )
    print(f"learned prediction with bfloat16 autocast {1e3 * pred16_c:.1f} ms CPU: {fem_c / pred16_c:.0f}x the FEM "
          f"(fp32 {fem_c / pred_c:.0f}x); an option, not the default: it changes the predictions")
    print(f"learned prediction with BLAS layers and unfused torch ops (set_linear_backend('blas'), "
          f"set_fused_backend('torch'): the kernels before) {1e3 * plain_c:.1f} ms CPU: {fem_c / plain_c:.0f}x "
          f"the FEM; "
          f"default kernels {plain_c / pred_c:.2f}x faster")
    print(f"learned_bf16_vs_fem={fem_c / pred16_c:.1f} learned_blas_vs_fem={fem_c / plain_c:.1f}")
    return fem_c / pred_c, fem_c / (inf_c + pred_c)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps and repeats (about a minute)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    n_traj = 3 if args.quick else 8
    trajs = [generate_plate(s) for s in range(n_traj)]
    plate = tasks_of(trajs, "plate")
    ms, share, _ = bench_theta_step(plate, 3 if args.quick else 10)
    inf = bench_inference(plate, [1, 10] if args.quick else [1, 10, 100], 2 if args.quick else 8)
    infer100 = inf[100] if 100 in inf else 10 * inf[10]
    if args.quick:
        print(f"infer100 estimated as 10 x the 10-iteration time: {infer100:.3f} s/task")
    for C in (10,) if args.quick else (1, 10, 30):
        bench_pointcloud(trajs, 2 if args.quick else 8, 3 if args.quick else 5, dense=not args.quick, C=C)
    with threadpool_limits(limits=1, user_api="blas"):
        tissue = [generate_tissue(s) for s in (11, 12)]
    bench_pointcloud(tissue, 2, 3 if args.quick else 5, dense=False, task="tissue", C=10)
    lv, lvi = bench_fem(args.quick)
    print(f"machine: {os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}, load {os.getloadavg()[0]:.1f}")
    print(
        f"train_ms_per_graph={ms:.2f} semtrux_share={share:.3f} infer100_s_per_task={infer100:.3f} "
        f"learned_vs_fem={lv:.1f} learned_with_inference_vs_fem={lvi:.3f}"
    )


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
