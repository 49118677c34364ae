"""Benchmark: what posterior accuracy costs in time — SEMTRUX vs Pyro SVI guides vs NUTS (SPEC §6).

(a) linear-Gaussian model, d = 8, 64 tasks (exact posterior): every method runs through
    ``inference.compare`` with the same accuracy metric (``moment_err``: whitened mean error + whitened
    covariance error, from the same number of posterior samples per task) and the same threshold; SVI
    learning rates are tuned over a grid (best time to threshold per guide is reported).
(b) bimodal nonlinear model (``y ~ N(z_1², σ²)`` plus linear observations of the other dims): reports,
    per method, the fraction of tasks where both modes of z_1 hold ≥ 20 % of the mass, and the
    sliced-Wasserstein distance to exact samples.

All methods run single-threaded in this process (``torch.set_num_threads(1)``), so wall times are
comparable within one run. Writes CSV + PNG per problem to ``--out``. The last line is
``semtrux_s=X best_svi_s=Y best_svi=NAME speedup=R nuts_s=Z`` for problem (a) (``inf`` = not reached).

Usage: ``python benchmarks/bench_inference.py [--quick] [--out runs/bench_inference]``
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch

from inference.compare import compare, plot_rows, time_to_threshold, write_csv
from inference.toy_models import make_bimodal, make_linear_gaussian

SVI = ("AutoNormal", "AutoMultivariateNormal", "AutoIAFNormal", "GMMGradient")


def run_linear_gaussian(quick: bool, out: Path, threshold: float) -> dict[str, tuple[float, int] | None]:
    prob = make_linear_gaussian(num_tasks=64, dim=8, num_obs=8, sigma=0.5, seed=0)
    n_eval = 1000 if quick else 2000
    semtrux_budgets = [5, 10, 12, 15, 20, 30] if quick else [2, 4, 6, 8, 10, 12, 15, 20, 25, 30, 40, 60]
    if quick:
        # --quick keeps every guide in the run but spends its budget on the guide that reaches the
        # threshold in the full run (GMMGradient at lr 0.005), so the quick line has a finite ratio too.
        svi_budgets = {"AutoNormal": [200], "AutoMultivariateNormal": [200], "AutoIAFNormal": [50],
                       "GMMGradient": [400, 800, 1200, 1600, 2000, 2400]}
        lrs = {"AutoNormal": [0.02], "AutoMultivariateNormal": [0.02], "AutoIAFNormal": [0.001],
               "GMMGradient": [0.005]}
    else:
        full = [25, 50, 100, 200, 400, 800, 1600, 3200]
        svi_budgets = {g: full for g in SVI}
        svi_budgets["AutoIAFNormal"] = [25, 50, 100, 200, 400, 800]
        lrs = {g: [0.005, 0.01, 0.02, 0.05] for g in SVI}
        lrs["AutoIAFNormal"] = [0.0005, 0.001, 0.005]
    rows = compare(prob.model, prob.args, methods=["SEMTRUX", "SEMTRUX_FIXED"], budgets=semtrux_budgets,
                   reference=prob, num_eval_samples=n_eval, elbo_particles=0,
                   method_options={"SEMTRUX_FIXED": {"initial_stepsize": 0.1}})
    for guide in SVI:
        labels = [f"{guide}@lr={lr:g}" for lr in lrs[guide]]
        opts = {lab: {"lr": lr, "num_particles": 4} for lab, lr in zip(labels, lrs[guide], strict=True)}
        rows += compare(prob.model, prob.args, methods=labels, budgets=svi_budgets[guide], reference=prob,
                        num_eval_samples=n_eval, elbo_particles=0, method_options=opts)
    nuts_budgets = [40] if quick else [100, 300, 600]
    rows += compare(prob.model, prob.args, methods=["NUTS"], budgets=nuts_budgets, reference=prob,
                    num_eval_samples=n_eval, elbo_particles=0, method_options={"NUTS": {"seed": 0}})
    write_csv(rows, out / "linear_gaussian.csv")
    plot_rows(rows, out / "linear_gaussian.png", "moment_err", threshold,
              "(a) linear-Gaussian, d=8, 64 tasks: moment error vs time")
    hits = time_to_threshold(rows, threshold, "moment_err")
    print(f"(a) linear-Gaussian d=8, 64 tasks; threshold moment_err <= {threshold}")
    for label, hit in hits.items():
        best = min(r["moment_err"] for r in rows if r["method"] == label)
        msg = f"wall={hit[0]:8.3f}s evals={hit[1]:>10d}" if hit else "not reached" + " " * 19
        print(f"  {label:>30s}  {msg}  best moment_err={best:.3f}")
    return hits


def mode_metrics(z: torch.Tensor) -> dict[str, float]:
    pos = (z[..., 0] > 0).double().mean(0)
    return {"both_modes": float(((pos > 0.2) & (pos < 0.8)).double().mean()),
            "min_mode_mass": float(torch.minimum(pos, 1 - pos).mean())}


def run_bimodal(quick: bool, out: Path) -> None:
    prob = make_bimodal(num_tasks=16, dim=8, sigma_sq=0.3, y_sq=1.0, seed=0)
    n_eval = 1000 if quick else 2000
    budgets_it = [20, 40] if quick else [10, 30, 60, 120, 200]
    rows = compare(prob.model, prob.args, methods=["SEMTRUX"], budgets=budgets_it, reference=prob,
                   num_eval_samples=n_eval, elbo_particles=0, extra_metrics=mode_metrics)
    opts = {g: {"lr": 0.02, "num_particles": 4} for g in SVI}
    opts["AutoIAFNormal"]["lr"] = 0.001
    for guide in SVI:
        budgets = ([100, 300] if quick else [200, 800, 2000]) if guide != "AutoIAFNormal" else \
            ([100] if quick else [200, 800])
        rows += compare(prob.model, prob.args, methods=[guide], budgets=budgets, reference=prob,
                        num_eval_samples=n_eval, elbo_particles=0, extra_metrics=mode_metrics,
                        method_options=opts)
    write_csv(rows, out / "bimodal.csv")
    plot_rows(rows, out / "bimodal.png", "swd", None, "(b) bimodal: sliced W2 vs time")
    print("(b) bimodal z_1 (y = z_1^2 + noise), 16 tasks: final row per method")
    for label in dict.fromkeys(r["method"] for r in rows):
        r = [x for x in rows if x["method"] == label][-1]
        print(f"  {label:>30s}  wall={r['wall_s']:8.3f}s swd={r['swd']:.3f} tasks with both modes="
              f"{r['both_modes']:.2f} mean minority-mode mass={r['min_mode_mass']:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small budgets (< 60 s)")
    parser.add_argument("--out", default="runs/bench_inference")
    parser.add_argument("--threshold", type=float, default=0.35, help="moment_err threshold for (a)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    hits = run_linear_gaussian(args.quick, out, args.threshold)
    run_bimodal(args.quick, out)
    print(f"total benchmark time {time.perf_counter() - t0:.1f}s; CSV and PNG in {out}")

    def secs(label_prefix: str) -> tuple[float, str]:
        cands = [(h[0], lab) for lab, h in hits.items() if lab.split("@")[0] == label_prefix and h]
        return min(cands) if cands else (math.inf, label_prefix)

    semtrux_s = secs("SEMTRUX")[0]
    best_svi_s, best_svi = min(secs(g) for g in SVI)
    nuts_s = secs("NUTS")[0]
    speedup = best_svi_s / semtrux_s if math.isfinite(semtrux_s) else math.nan
    print(f"semtrux_s={semtrux_s:.3f} best_svi_s={best_svi_s:.3f} best_svi={best_svi.split('@')[0]} "
          f"speedup={speedup:.1f} nuts_s={nuts_s:.3f}")


if __name__ == "__main__":
    main()
