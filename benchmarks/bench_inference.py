"""Benchmark: what posterior accuracy costs in time — SEMTRUX vs per-task Pyro SVI guides vs NUTS (docs/spec.md §6).

Three problems, each with an exact reference posterior, 8-dimensional latent per task:

(a) linear-Gaussian, 64 tasks (``--quick``: 16) — threshold ``moment_err`` (whitened mean + covariance error);
(b) bimodal (``y ~ N(z_1², σ²)`` plus linear observations of the rest), 16 tasks (``--quick``: 8) — threshold
    on the sliced Wasserstein distance ``swd`` to exact samples (a one-mode fit cannot reach it);
(c) banana (``y ~ N(z_2 + z_1², σ²)`` plus linear observations), 16 tasks (``--quick``: 8) — threshold on ``swd``.

Methods: SEMTRUX (``GMMGuide``, K = 3, default settings) and four SVI guides that respect the task plate
(one parameter set per task): ``AutoNormal`` (diagonal Gaussian), ``TaskMVN`` (full-covariance Gaussian),
``TaskFlow`` (planar normalising flow), ``GMMGradient`` (K = 3 mixture by gradient), all with
``ClippedAdam`` (16 vectorised ELBO particles; 6 per component for the mixture), and NUTS.

Fairness: every guide's learning rate and per-step decay are chosen on a grid on a separate *tuning*
problem of each kind (the same family and sizes with another seed, 100; never the evaluation tasks), by the
fewest steps to the threshold (ties and misses by the lowest error); all methods get a warm-up call before
timing; the evaluation budgets are geometric grids with the same ratio (1.15) for SEMTRUX iterations and SVI
steps, each method stops at the first evaluation that meets the threshold; NUTS keeps enough samples for the
threshold (its sampling error at 500 samples is well below it). Only training time counts (not the
evaluations). All methods run single-threaded in this process, SEMTRUX and SVI side by side in the same run.

Prints one line per problem ``problem=NAME semtrux_s=X best_svi_s=Y best_svi=NAME speedup=R nuts_s=Z``
and, last, the line for (a) ``semtrux_s=X best_svi_s=Y best_svi=NAME speedup=R nuts_s=Z``
(``inf`` = not reached within the budgets; ``nan`` = not run). CSV + PNG per problem in ``--out``.

``--quick`` (about 80 s of CPU time, 56 s without NUTS on a core of its own) keeps the protocol with fewer
tasks, a 2-point learning-rate grid (decay 0.995) tuned over at most 200 steps, SVI budgets up to 1000 steps
(the quick problems' guides that reach the threshold do so within 450 steps on (a); GMMGradient's swd on (c)
stalls at 0.103 from step 757 on) and SEMTRUX up to 60 iterations, and runs NUTS (500 kept samples) on (a) only:
its ~25 s of CPU time there is the budget; (b) and (c) print ``nuts_s=nan``.

Usage: ``python benchmarks/bench_inference.py [--quick] [--out runs/bench_inference]``
"""

from __future__ import annotations

import argparse
import itertools
import math
import time
from pathlib import Path
from typing import Any

import torch

from inference.compare import compare, plot_rows, time_to_threshold, write_csv
from inference.toy_models import ToyProblem, make_banana, make_bimodal, make_linear_gaussian

SVI = ("AutoNormal", "TaskMVN", "TaskFlow", "GMMGradient")
PARTICLES = {"AutoNormal": 16, "TaskMVN": 16, "TaskFlow": 16, "GMMGradient": 6}


def geometric(lo: float, hi: float, ratio: float = 1.15) -> list[int]:
    """Integer budgets lo, lo·r, lo·r², ... ≤ hi (distinct)."""
    out, x = [], float(lo)
    while x <= hi:
        if not out or round(x) > out[-1]:
            out.append(round(x))
        x *= ratio
    return out


def problems(quick: bool) -> dict[str, dict[str, Any]]:
    """Evaluation and tuning problems, threshold key and value per problem.

    Every problem has a tuning twin: the same family and sizes, another seed (100), never the evaluation tasks.
    ``--quick`` uses fewer tasks: 16 / 8 / 8 (tuning twins 8), the full run 64 / 16 / 16 (tuning twins 16); d = 8
    throughout (at d = 4 the banana's curved coordinates weigh more in the sliced distance and no method reaches
    the threshold within the quick budgets).
    """
    n_lin, n_nl, n_tune = (16, 8, 8) if quick else (64, 16, 16)
    return {
        "linear_gaussian": {
            "eval": make_linear_gaussian(num_tasks=n_lin, dim=8, num_obs=8, sigma=0.5, seed=0),
            "tune": make_linear_gaussian(num_tasks=n_tune, dim=8, num_obs=8, sigma=0.5, seed=100),
            "key": "moment_err", "threshold": 0.35},
        "bimodal": {
            "eval": make_bimodal(num_tasks=n_nl, dim=8, sigma_sq=0.3, y_sq=1.0, seed=0),
            "tune": make_bimodal(num_tasks=n_tune, dim=8, sigma_sq=0.3, y_sq=1.0, seed=100),
            "key": "swd", "threshold": 0.10},
        "banana": {
            "eval": make_banana(num_tasks=n_nl, dim=8, seed=0),
            "tune": make_banana(num_tasks=n_tune, dim=8, seed=100),
            "key": "swd", "threshold": 0.10},
    }


def tune(prob: ToyProblem, key: str, threshold: float, quick: bool, n_eval: int) -> dict[str, dict]:
    """Per guide, the (lr, decay) with the fewest steps to the threshold on the tuning problem (ties and misses:
    the lowest error). Once a setting has reached the threshold in n steps, later settings run at most n steps:
    they cannot need fewer, so the choice is the one the full grid would make."""
    lrs = [0.03, 0.1] if quick else [0.01, 0.03, 0.1, 0.3]
    decays = [0.995] if quick else [1.0, 0.995]
    budgets = geometric(25, 200 if quick else 800, 1.3)
    best: dict[str, dict] = {}
    for guide in SVI:
        grid = [(lr / (3 if guide == "TaskFlow" else 1), dec) for lr, dec in itertools.product(lrs, decays)]
        labels = [f"{guide}@lr={lr:g},decay={dec:g}" for lr, dec in grid]
        opts = {lab: {"lr": lr, "lr_decay": dec, "num_particles": PARTICLES[guide]}
                for lab, (lr, dec) in zip(labels, grid, strict=True)}
        rows: list[dict] = []
        cap = math.inf
        for label in labels:
            mine = compare(prob.model, prob.args, methods=[label], budgets=[b for b in budgets if b <= cap],
                           reference=prob, num_eval_samples=n_eval, elbo_particles=0, method_options=opts,
                           warmup=False, stop_when=lambda r: r[key] <= threshold)
            rows += mine
            hit = [r["iterations"] for r in mine if not r["error"] and r[key] <= threshold]
            cap = min(cap, hit[0]) if hit else cap

        def score(label: str, rows: list[dict] = rows) -> tuple[float, float]:
            mine = [r for r in rows if r["method"] == label and not r["error"]]
            if not mine:
                return (math.inf, math.inf)
            hit = [r["iterations"] for r in mine if r[key] <= threshold]
            return (hit[0] if hit else math.inf, min(r[key] for r in mine))

        chosen = min(labels, key=score)
        best[guide] = opts[chosen]
        print(f"  tuned {guide:>12s}: lr={opts[chosen]['lr']:g} decay={opts[chosen]['lr_decay']:g} "
              f"(steps to threshold on the tuning problem: {score(chosen)[0]}, best {key}={score(chosen)[1]:.3f})",
              flush=True)
    return best


def run_problem(name: str, spec: dict, tuned: dict[str, dict], quick: bool, out: Path, n_eval: int,
                extra: Any = None) -> dict[str, float | str]:
    prob, key, threshold = spec["eval"], spec["key"], spec["threshold"]
    stop = (lambda r: r[key] <= threshold)  # noqa: E731
    sem_budgets = geometric(2, 60 if quick else 200)
    svi_budgets = geometric(20, 1000 if quick else 3000)
    rows = compare(prob.model, prob.args, methods=["SEMTRUX"], budgets=sem_budgets, reference=prob,
                   num_eval_samples=n_eval, elbo_particles=0, stop_when=stop, extra_metrics=extra)
    for guide in SVI:
        rows += compare(prob.model, prob.args, methods=[guide], budgets=svi_budgets, reference=prob,
                        num_eval_samples=n_eval, elbo_particles=0, method_options={guide: tuned[guide]},
                        stop_when=stop, extra_metrics=extra)
    # NUTS (one chain over all tasks' latents) needs ~500 kept samples for the threshold: ~25 s CPU on the 16-task
    # linear problem, so --quick runs it there only (the headline line) and leaves it out of the non-Gaussian
    # problems (nuts_s=nan); the full run has it on every problem
    if quick:
        nuts_budgets = [500] if name == "linear_gaussian" else []
    else:
        nuts_budgets = [300, 600] if name == "linear_gaussian" else [500]
    if nuts_budgets:
        rows += compare(prob.model, prob.args, methods=["NUTS"], budgets=nuts_budgets, reference=prob,
                        num_eval_samples=n_eval, elbo_particles=0, method_options={"NUTS": {"seed": 0}},
                        extra_metrics=extra)
    write_csv(rows, out / f"{name}.csv")
    plot_rows(rows, out / f"{name}.png", key, threshold, f"{name}: {key} vs training time")
    hits = time_to_threshold(rows, threshold, key)
    print(f"({name}) {prob.mean.shape[0]} tasks, d={prob.mean.shape[1]}; threshold {key} <= {threshold}")
    for label, hit in hits.items():
        mine = [r for r in rows if r["method"] == label]
        if mine and mine[-1]["error"]:
            print(f"  {label:>12s}  FAILED: {mine[-1]['error']}")
            continue
        best = min(r[key] for r in mine)
        msg = f"wall={hit[0]:8.3f}s evals={hit[1]:>10d}" if hit else "not reached" + " " * 19
        last = mine[-1]
        more = "".join(f" {k}={last[k]:.3f}" for k in ("both_modes", "min_mode_mass") if k in last)
        print(f"  {label:>12s}  {msg}  best {key}={best:.3f} after {last['iterations']} steps{more}")
    sem = hits.get("SEMTRUX")
    svi = [(hits[g][0], g) for g in SVI if hits.get(g)]
    best_svi_s, best_svi = min(svi) if svi else (math.inf, "none")
    semtrux_s = sem[0] if sem else math.inf
    nuts_s = (hits["NUTS"][0] if hits.get("NUTS") else math.inf) if "NUTS" in hits else math.nan
    speedup = best_svi_s / semtrux_s if math.isfinite(semtrux_s) else math.nan
    return {"semtrux_s": semtrux_s, "best_svi_s": best_svi_s, "best_svi": best_svi, "speedup": speedup,
            "nuts_s": nuts_s}


def mode_metrics(z: torch.Tensor) -> dict[str, float]:
    pos = (z[..., 0] > 0).double().mean(0)
    return {"both_modes": float(((pos > 0.2) & (pos < 0.8)).double().mean()),
            "min_mode_mass": float(torch.minimum(pos, 1 - pos).mean())}


def fmt(r: dict) -> str:
    return (f"semtrux_s={r['semtrux_s']:.3f} best_svi_s={r['best_svi_s']:.3f} best_svi={r['best_svi']} "
            f"speedup={r['speedup']:.1f} nuts_s={r['nuts_s']:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="fewer tasks, smaller grids and budgets, NUTS on the linear problem only (~80 s CPU)")
    parser.add_argument("--out", default="runs/bench_inference")
    parser.add_argument("--only", default=None, help="comma-separated problems (default: all)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0, c0 = time.perf_counter(), time.process_time()
    n_eval = 1000 if args.quick else 2000
    specs = problems(args.quick)
    names = list(specs) if args.only is None else args.only.split(",")
    tuned: dict[str, dict[str, dict]] = {}
    for name in names:
        spec = specs[name]
        print(f"tuning on the {name} tuning problem (seed 100, not the evaluation tasks)", flush=True)
        tuned[name] = tune(spec["tune"], spec["key"], spec["threshold"], args.quick, min(n_eval, 1000))
    results = {}
    for name in names:
        results[name] = run_problem(name, specs[name], tuned[name], args.quick, out, n_eval,
                                    mode_metrics if name == "bimodal" else None)
    print(f"total benchmark time {time.perf_counter() - t0:.1f}s wall, {time.process_time() - c0:.1f}s CPU; "
          f"CSV and PNG in {out}")
    for name, r in results.items():
        print(f"problem={name} {fmt(r)}")
    print(fmt(results.get("linear_gaussian", next(iter(results.values())))))


if __name__ == "__main__":
    main()
