"""Test-time adaptation on a trained run: rollout MSE and ELBO against SEMTRUX iterations and CPU time, from
the prior start and from the training-posterior library start, and what a stopping rule on the ELBO saves.

For each context size C, the first ``--tasks`` test trajectories (``--context-type``) in one batch:

1. curves: after each iteration count of ``--grid`` (``--grid 300``: the reference point only) the rollout MSE
   of 16 posterior samples against the truth (``sample_rollout_mse``, the mean over tasks), the ELBO estimate
   (mean over tasks of the last iteration's) and the CPU time of inference so far (``time.process_time``,
   single thread; the metric evaluations are not counted), for ``start="prior"`` and ``start="library"`` of
   ``LTSGNSPredictor`` (the training guide's mixtures from the checkpoint, probed against the prior start
   for 5 iterations);
2. "converged": the first grid point whose rollout MSE is within 5 % of the prior start's at the last grid
   point (300 iterations), and its CPU time;
3. the stopping rule ``stop_rule="elbo"`` (``--stop-window``, relative tolerances ``--rel-tols``) with at most the
   last grid point of iterations, from both starts: iterations run, CPU time, rollout MSE over the 300-iteration
   MSE. ``--split val`` runs the same on validation trajectories, to choose the rule there.

Usage: ``python benchmarks/bench_adapt.py --run RUN --data DATA [--contexts 1,5,10] [--tasks 8]``.
Timings are CPU seconds of one thread; compare ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from inference.warm_start import library_start
from ltsgns_pyro.evaluate.posterior_problem import sample_rollout_mse
from ltsgns_pyro.evaluate.predictor import LTSGNSPredictor, fast_target, training_library
from ltsgns_pyro.train.components import load_tasks, semtrux_config
from ltsgns_pyro.train.evaluation import model_from_checkpoint
from ltsgns_pyro.train.loop import load_run

ROLLOUT_SAMPLES = 16


def rollout(model, batch, guide, ids) -> float:
    g = torch.Generator().manual_seed(0)
    z = guide.sample_latent(ROLLOUT_SAMPLES, ids, g)
    return float(sample_rollout_mse(model, batch, z).mean())


def curve(model, batch, pred: LTSGNSPredictor, grid: list[int], probe: int) -> list[dict]:
    """Rollout MSE, ELBO and CPU seconds after each grid count, continuing one run."""
    guide, ids = pred.guide, batch.task_ids.cpu()
    cpu = 0.0
    t0 = time.process_time()
    guide.reset_from_prior(ids)
    target = fast_target(model, batch, pred.sigma)
    done, rows, elbo, bad = 0, [], float("nan"), 0
    if pred.start == "library":
        prior = guide.gmm(ids)
        warm = library_start(pred.library, target, len(ids), prior.num_components, scale_tril=prior.chol)
        res, choice = guide.update_from_starts([prior, warm], target, ids, probe, probe)
        done, elbo = probe, float(res.infos[-1].elbo.mean())
        bad += int(res.num_nonfinite.sum()) if res.num_nonfinite is not None else 0
        rows_choice = choice.tolist()
    else:
        rows_choice = None
    cpu += time.process_time() - t0
    for t in grid:
        if t < done:
            continue
        t0 = time.process_time()
        if t > done:
            res = guide.update(num_iters=t - done, task_ids=ids, target=target)
            elbo = float(res.infos[-1].elbo.mean())
            bad += int(res.num_nonfinite.sum()) if res.num_nonfinite is not None else 0
            done = t
        cpu += time.process_time() - t0
        rows.append({"iters": t, "cpu_s": cpu, "rollout_mse": rollout(model, batch, guide, ids), "elbo": elbo,
                     "choice": rows_choice, "nonfinite": bad})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--contexts", default="10")
    ap.add_argument("--context-type", default="mesh", choices=["mesh", "pointcloud"])
    ap.add_argument("--tasks", type=int, default=8)
    ap.add_argument("--grid", default="0,5,10,15,20,30,40,50,75,100,150,200,300")
    ap.add_argument("--rel-tols", default="0.001,0.0003")
    ap.add_argument("--stop-window", type=int, default=20)
    ap.add_argument("--split", default="test", choices=["val", "test"], help="tune the stopping rule on val")
    ap.add_argument("--library-size", type=int, default=128)
    ap.add_argument("--out", default=None, help="JSON of all rows")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg, ck = load_run(args.run)
    e = cfg.eval
    sc = semtrux_config(e.semtrux_variant, cfg.train.num_components, cfg.model.z_dim, e.samples_per_component)
    tasks = load_tasks(Path(args.data), cfg, args.split, context=args.context_type, max_trajectories=args.tasks)
    model = model_from_checkpoint(tasks, cfg, ck)
    library = training_library(ck["guide"], args.library_size)
    grid = [int(x) for x in args.grid.split(",")]
    print(f"run {args.run} (step {ck['step']}), {len(tasks)} tasks ({args.split}, {args.context_type}), "
          f"K={sc.num_components} "
          f"N_c={sc.samples_per_component}, library {library.size} Gaussians; CPU s of one thread", flush=True)
    out = []
    for c in [int(x) for x in args.contexts.split(",")]:
        batch = next(tasks.test_batches(c, batch_size=len(tasks)))
        curves = {}
        for start in ("prior", "library"):
            pred = LTSGNSPredictor(model, len(tasks), sc, iters=grid[-1], sigma=e.sigma, seed=0, start=start,
                                   library=library)
            curves[start] = curve(model, batch, pred, grid, pred.probe_iters)
            for r in curves[start]:
                print(f"C={c} {start:7s} iters={r['iters']:4d} cpu_s={r['cpu_s']:7.2f} "
                      f"rollout_mse={r['rollout_mse']:.4g} elbo={r['elbo']:.4g} nonfinite_samples={r['nonfinite']}",
                      flush=True)
        ref = curves["prior"][-1]["rollout_mse"]
        summary = {"context": c, "mse_300_prior": ref}
        for start, rows in curves.items():
            conv = next((r for r in rows if r["rollout_mse"] <= 1.05 * ref), None)
            summary[start] = {"converged_iters": conv and conv["iters"], "converged_cpu_s": conv and conv["cpu_s"],
                              "cpu_300_s": rows[-1]["cpu_s"], "mse_300_rel": rows[-1]["rollout_mse"] / ref,
                              "choice": rows[-1]["choice"]}
            print(f"C={c} {start}: converged (within 5 % of the prior's 300-iteration MSE {ref:.4g}) at "
                  f"{summary[start]['converged_iters']} iterations, "
                  f"{summary[start]['converged_cpu_s']} CPU s; 300 iterations {rows[-1]['cpu_s']:.2f} s", flush=True)
        stops = []
        for rel in [float(x) for x in args.rel_tols.split(",")]:
            cfg_stop = replace(sc, stop_rule="elbo", stop_window=args.stop_window, stop_tol=0.0, stop_rel_tol=rel)
            for start in ("prior", "library"):
                pred = LTSGNSPredictor(model, len(tasks), cfg_stop, iters=grid[-1], sigma=e.sigma, seed=0,
                                       start=start, library=library)
                t0 = time.process_time()
                pred.infer(batch)
                cpu = time.process_time() - t0
                mse = rollout(model, batch, pred.guide, batch.task_ids.cpu())
                row = {"rel_tol": rel, "start": start, "iters": pred.last_result.num_iters, "cpu_s": cpu,
                       "rollout_mse": mse, "rel_mse": mse / ref}
                stops.append(row)
                print(f"C={c} stop elbo rel_tol={rel:g} {start:7s}: {row['iters']} iterations, {cpu:.2f} CPU s, "
                      f"rollout MSE {mse:.4g} = {mse / ref:.3f} x the prior's 300-iteration MSE", flush=True)
        out.append({"summary": summary, "curves": curves, "stops": stops})
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
