"""Benchmark: accuracy against time per task on a trained plate model — SEMTRUX, Pyro SVI and NUTS, beside MGN,
MGN(M) and the FEM (docs/spec.md §6–8).

On the first ``B`` test trajectories (one batch, so the task plate scales nothing), at each context size C
(default 5 and 10, mesh context), every inference method fits the B task posteriors of the trained model
through the Pyro model (:func:`ltsgns_pyro.evaluate.posterior_problem.task_posterior_model`, encoder cached)
with :func:`inference.compare`, evaluated on a geometric budget grid (ratio 1.15):

* SEMTRUX (``GMMGuide``, the run's test-time settings: variant, K, samples per component), 1…200 iterations;
* the per-task Pyro SVI guides of ``inference/`` — ``AutoNormal`` (diagonal Gaussian), ``TaskMVN`` (the
  per-task ``AutoMultivariateNormal``), ``TaskFlow`` (the per-task flow standing in for ``AutoIAFNormal``,
  whose joint flow over all tasks ignores the plate), ``GMMGradient`` (K = 3 mixture by gradient) — 1…2000
  steps with ``ClippedAdam``; learning rate and per-step decay chosen per guide on a grid on the
  VALIDATION split (first tasks, the last C), by the fewest steps to the validation rollout MSE that 100
  SEMTRUX iterations reach there (misses by the lowest error): the test tasks never choose a setting;
* NUTS on the first ``b`` test tasks (a joint chain over them; budgets = kept samples, as many warm-up steps).

Every method gets a warm-up call before timing and stops at the first evaluation that reaches the target
(below). Metrics per evaluation: rollout MSE (t = 0 excluded, averaged over 16 posterior samples:
the expected one-sample error, :func:`~ltsgns_pyro.evaluate.posterior_problem.sample_rollout_mse`), the
per-task ELBO (32 particles; NaN for NUTS), and, against a long NUTS run on the first ``b`` tasks, the whitened
moment error and the sliced Wasserstein distance (:func:`inference.posterior_accuracy`). Time per task =
inference wall time / B (NUTS: / b) + the prediction itself (encoder + one decoder pass, per task), so that
the single points are comparable: MGN and MGN(M) rollouts (read from ``--mgn`` / ``--mgn-m`` baseline runs,
or trained here briefly from the ``mgn-plate-tiny`` presets on the run's training split) and the FEM
(seconds to simulate one plate trajectory with its known material; its error is 0, drawn as a vertical line).

The target at each C is the rollout MSE that 100 SEMTRUX iterations reach; ``X_s_to_target`` is the time per
task of a method's first evaluation at or below it (``inf``: never within the budgets). NUTS is judged on its
``b`` tasks, against SEMTRUX's rollout MSE on the same tasks. All methods run single-threaded in one process.

Usage: ``python benchmarks/bench_accuracy_time.py [--quick] [--run RUN --data DIR] [--out DIR]``.
``--quick`` generates a small plate data set and trains a shortened ``plate-tiny`` model itself (a few minutes).
Writes ``accuracy_time.csv`` and ``accuracy_time.png`` (log-log) into ``--out``; one line per C, and last (the
last C): ``semtrux_s_to_target=X best_svi_s_to_target=Y best_svi=NAME speedup=R nuts_s=Z``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import statistics
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP threads distort timings on shared CPUs

import torch  # noqa: E402

from inference.compare import compare, write_csv  # noqa: E402
from inference.mcmc import nuts_posterior  # noqa: E402
from ltsgns_pyro.baselines import load_baseline, train_baseline  # noqa: E402
from ltsgns_pyro.baselines import preset as baseline_preset  # noqa: E402
from ltsgns_pyro.evaluate import BaselineTaskPredictor, evaluate  # noqa: E402
from ltsgns_pyro.evaluate.posterior_problem import (  # noqa: E402
    posterior_rollout_metrics,
    semtrux_options,
    task_posterior_model,
)
from ltsgns_pyro.families import family  # noqa: E402
from ltsgns_pyro.scenes import SimulationError  # noqa: E402
from ltsgns_pyro.train import preset, train  # noqa: E402
from ltsgns_pyro.train.components import load_tasks, semtrux_config  # noqa: E402
from ltsgns_pyro.train.evaluation import model_from_checkpoint  # noqa: E402
from ltsgns_pyro.train.loop import load_run  # noqa: E402

SVI = ("AutoNormal", "TaskMVN", "TaskFlow", "GMMGradient")
PARTICLES = {"AutoNormal": 16, "TaskMVN": 16, "TaskFlow": 16, "GMMGradient": 6}  # as bench_inference.py


@dataclass(frozen=True)
class Settings:
    """Sizes of one benchmark run (``--quick`` or full)."""

    test_tasks: int
    val_tasks: int
    nuts_tasks: int
    semtrux_max: int
    svi_max: int
    tune_max: int
    lrs: tuple[float, ...]
    decays: tuple[float, ...]
    nuts_reference: int  # kept samples of the long reference run (warm-up: the same number)
    nuts_budgets: tuple[int, ...]
    nuts_depth: int  # NUTS max_tree_depth (10 is Pyro's default; --quick caps the trees to stay short)
    eval_samples: int
    mgn_steps: int
    fem_runs: int
    ratio: float = 1.15  # of the geometric budget grids (SEMTRUX iterations and SVI steps alike)


QUICK = Settings(test_tasks=3, val_tasks=3, nuts_tasks=1, semtrux_max=200, svi_max=200, tune_max=50,
                 lrs=(0.03, 0.1), decays=(0.999,), nuts_reference=20, nuts_budgets=(5,), nuts_depth=4,
                 eval_samples=200, mgn_steps=30, fem_runs=2, ratio=1.3)
FULL = Settings(test_tasks=8, val_tasks=4, nuts_tasks=1, semtrux_max=200, svi_max=2000, tune_max=300,
                lrs=(0.03, 0.1, 0.3), decays=(0.999,), nuts_reference=200, nuts_budgets=(25, 50), nuts_depth=10,
                eval_samples=500,
                mgn_steps=300, fem_runs=3)
ELBO_PARTICLES = 32
ROLLOUT_SAMPLES = 16


def geometric(lo: float, hi: float, ratio: float = 1.15, include: tuple[int, ...] = ()) -> list[int]:
    """Distinct integer budgets lo, lo·r, lo·r², ... ≤ hi, plus ``include``."""
    out, x = set(include), float(lo)
    while x <= hi:
        out.add(round(x))
        x *= ratio
    return sorted(b for b in out if b <= hi)


def quick_run(out: Path) -> tuple[Path, Path]:
    """Generate a small plate data set and train a shortened ``plate-tiny`` model into ``out``."""
    from ltsgns_pyro.data.generate import generate_dataset

    data = out / "data"
    if not (data / "plate_test.h5").exists():
        generate_dataset("plate", data, sizes=(8, 3, 3), seed=0, workers=1, progress=False)
    cfg = preset("plate-tiny")
    cfg = replace(cfg, train=replace(cfg.train, epochs=2, batches_per_epoch=15, validate_every=2, val_iters=20))
    run = out / "run"
    if not (run / "best.pt").exists():
        t0 = time.perf_counter()
        res = train(cfg, data, run, seed=0, resume=True, progress=False, log=lambda s: None)
        print(f"trained plate-tiny (shortened: {res.steps} steps) in {time.perf_counter() - t0:.0f}s, "
              f"validation rollout MSE {res.best_val:.3g}", flush=True)
    return run, data


class Problem:
    """The first ``n`` trajectories of a split at context size C as a task-posterior problem."""

    def __init__(self, model: Any, cfg: Any, data: Path, split: str, n: int, c: int, subset: int = 0) -> None:
        tasks = load_tasks(data, cfg, split, context="mesh", max_trajectories=n)
        self.tasks = tasks
        self.batch = next(tasks.test_batches(c, batch_size=len(tasks)))
        self.fn, self.args, self.encoding = task_posterior_model(model, self.batch)
        self.metrics = posterior_rollout_metrics(model, self.batch, self.encoding, ROLLOUT_SAMPLES,
                                                 subset=range(subset) if subset else None)
        self.num_tasks = len(tasks)

    def compare(self, methods: list[str], budgets: list[int], **kw: Any) -> list[dict[str, Any]]:
        kw.setdefault("reference", None)
        return compare(self.fn, self.args, methods=methods, budgets=budgets, extra_metrics=self.metrics, **kw)


def prediction_s_per_task(model: Any, problem: Problem) -> float:
    """Encoder + one decoder/ProDMP pass for the batch, per task (median of 5, after a warm-up)."""
    batch = problem.batch
    z = torch.zeros(batch.num_tasks, model.config.z_dim, dtype=model.dtype)
    times = []
    with torch.no_grad():
        for _ in range(6):
            t0 = time.perf_counter()
            model.predict(batch, z, encoding=model.encode(batch))
            times.append(time.perf_counter() - t0)
    return statistics.median(times[1:]) / batch.num_tasks


def tune(val: Problem, sem_opts: dict, s: Settings) -> dict[str, dict]:
    """Per SVI guide, the (lr, decay) with the fewest steps to SEMTRUX-100's rollout MSE on the validation tasks."""
    target = val.compare(["SEMTRUX"], [100], method_options={"SEMTRUX": sem_opts}, elbo_particles=0,
                         warmup=False)[-1]["rollout_mse"]
    print(f"tuning on {val.num_tasks} validation tasks (C={val.batch.context_size}): target rollout MSE "
          f"{target:.3e} (SEMTRUX, 100 iterations)", flush=True)
    budgets = geometric(25, s.tune_max, 1.3)
    best = {}
    for guide in SVI:
        grid = [(lr / (3 if guide == "TaskFlow" else 1), dec) for lr, dec in itertools.product(s.lrs, s.decays)]
        labels = [f"{guide}@lr={lr:g},decay={dec:g}" for lr, dec in grid]
        opts = {lab: {"lr": lr, "lr_decay": dec, "num_particles": PARTICLES[guide]}
                for lab, (lr, dec) in zip(labels, grid, strict=True)}
        rows = val.compare(labels, budgets, method_options=opts, elbo_particles=0, warmup=False,
                           num_eval_samples=ROLLOUT_SAMPLES, stop_when=lambda r: r["rollout_mse"] <= target)

        def score(label: str, rows: list[dict] = rows) -> tuple[float, float]:
            mine = [r for r in rows if r["method"] == label and not r["error"]]
            if not mine:
                return (math.inf, math.inf)
            hit = [r["iterations"] for r in mine if r["rollout_mse"] <= target]
            return (hit[0] if hit else math.inf, min(r["rollout_mse"] for r in mine))

        chosen = min(labels, key=score)
        best[guide] = opts[chosen]
        print(f"  tuned {guide:>12s}: lr={opts[chosen]['lr']:g} decay={opts[chosen]['lr_decay']:g} "
              f"(steps to the target: {score(chosen)[0]}, best rollout MSE {score(chosen)[1]:.3e})", flush=True)
    return best


def first_time(rows: list[dict], label: str, key: str, target: float) -> float:
    hits = [r["s_per_task"] for r in rows if r["method"] == label and not r["error"] and r[key] <= target]
    return hits[0] if hits else math.inf


def report(rows: list[dict], key: str, goal: float) -> None:
    """One line for the method of ``rows``: time to the target and its last evaluation."""
    last = rows[-1]
    if last["error"]:
        print(f"  {last['method']:>12s} FAILED: {last['error']}", flush=True)
        return
    print(f"  {last['method']:>12s} to target {first_time(rows, last['method'], key, goal):9.4f}"
          f" s/task | last: {last['iterations']:5d} it, {last['s_per_task']:8.4f} s/task, rollout MSE "
          f"{last['rollout_mse']:.3e}, ELBO {last['elbo']:10.1f}, moment_err {last['moment_err']:.3f}, "
          f"swd {last['swd']:.3f}", flush=True)


def run_context(model: Any, cfg: Any, data: Path, c: int, tuned: dict[str, dict], sem_opts: dict,
                s: Settings) -> tuple[list[dict], dict[str, Any]]:
    test = Problem(model, cfg, data, "test", s.test_tasks, c, subset=s.nuts_tasks)
    sub = Problem(model, cfg, data, "test", s.nuts_tasks, c, subset=s.nuts_tasks)
    pred_s = prediction_s_per_task(model, test)
    t0 = time.perf_counter()
    ref = nuts_posterior(sub.fn, sub.args, {}, "z", num_samples=s.nuts_reference, seed=123,
                        max_tree_depth=s.nuts_depth).samples
    print(f"C={c}: reference NUTS ({s.nuts_reference} + {s.nuts_reference} warm-up, {s.nuts_tasks} task(s)) "
          f"in {time.perf_counter() - t0:.0f}s", flush=True)
    common = dict(reference=ref, reference_tasks=range(s.nuts_tasks), num_eval_samples=s.eval_samples,
                  elbo_particles=ELBO_PARTICLES)

    def timed(new: list[dict], problem: Problem) -> list[dict]:
        for r in new:
            r["s_per_task"] = r["wall_s"] / problem.num_tasks + pred_s
            r["context_size"] = c
        return new

    rows = timed(test.compare(["SEMTRUX"], geometric(1, s.semtrux_max, s.ratio, include=(100, s.semtrux_max)),
                              method_options={"SEMTRUX": sem_opts}, **common), test)
    at100 = next(r for r in rows if r["iterations"] == 100)
    target, target_subset = at100["rollout_mse"], at100["rollout_mse_subset"]
    report(rows, "rollout_mse", target)
    for guide in SVI:
        new = timed(test.compare([guide], geometric(1, s.svi_max, s.ratio, include=(s.svi_max,)),
                                 method_options={guide: tuned[guide]},
                                 stop_when=lambda r: r["rollout_mse"] <= target, **common), test)
        report(new, "rollout_mse", target)
        rows += new
    nuts_opts = {"seed": 0, "max_tree_depth": s.nuts_depth}
    nuts = timed(sub.compare(["NUTS"], list(s.nuts_budgets), method_options={"NUTS": nuts_opts}, reference=ref,
                             num_eval_samples=s.eval_samples, elbo_particles=0), sub)
    report(nuts, "rollout_mse_subset", target_subset)
    rows += nuts
    sem_s = first_time(rows, "SEMTRUX", "rollout_mse", target)
    svi = sorted((first_time(rows, g, "rollout_mse", target), g) for g in SVI)
    summary = {"C": c, "target": target, "semtrux_s": sem_s, "best_svi_s": svi[0][0],
               "best_svi": svi[0][1] if math.isfinite(svi[0][0]) else "none",
               "nuts_s": first_time(nuts, "NUTS", "rollout_mse_subset", target_subset), "prediction_s": pred_s,
               "nuts_tasks": sub.num_tasks}
    summary["speedup"] = summary["best_svi_s"] / sem_s if math.isfinite(sem_s) else math.nan
    print(f"C={c} target_rollout_mse={target:.4g} {line(summary)}", flush=True)
    return rows, summary


def point_rows(cfg: Any, data: Path, args: argparse.Namespace, s: Settings, contexts: list[int]) -> list[dict]:
    """MGN and MGN(M) rollouts and the FEM as single points (the same for every C)."""
    test = load_tasks(data, cfg, "test", context="mesh", max_trajectories=s.test_tasks)
    out = []
    for method, run in (("mgn", args.mgn), ("mgn-m", args.mgn_m)):
        if run:
            trained = load_baseline(run)
            how = f"read from {run}"
        else:
            train_set = load_tasks(data, cfg, "train")
            bc = replace(baseline_preset(f"{method}-plate-tiny"), num_steps=s.mgn_steps)
            t0 = time.perf_counter()
            trained = train_baseline(bc, train_set.trajectories)
            how = f"trained here: {method}-plate-tiny, {s.mgn_steps} steps, {time.perf_counter() - t0:.0f}s"
        pred = BaselineTaskPredictor(trained, test)
        for _ in range(2):  # the first call warms up; the second is timed
            res = evaluate([pred], test, [contexts[0]], batch_size=len(test))
        row = res.rows[0]
        print(f"  {method:>12s} rollout {row['prediction_s_per_task']:.4f} s/task, rollout MSE "
              f"{row['rollout_mse']:.3e} ({how})", flush=True)
        out.append({"method": method.upper().replace("-M", "(M)"), "s_per_task": row["prediction_s_per_task"],
                    "rollout_mse": row["rollout_mse"], "error": ""})
    times, seed = [], 0
    while len(times) < s.fem_runs:
        t0 = time.perf_counter()
        try:
            family("plate").generator(seed=5000 + seed, nu="discrete")
            times.append(time.perf_counter() - t0)
        except SimulationError:  # a rejected draw is not timed
            pass
        seed += 1
    fem_s = statistics.median(times)
    print(f"  {'FEM':>12s} {fem_s:.4f} s per trajectory (ground truth: error 0)", flush=True)
    out.append({"method": "FEM", "s_per_task": fem_s, "rollout_mse": 0.0, "error": ""})
    return [{**r, "context_size": c} for c in contexts for r in out]


def plot(rows: list[dict], summaries: list[dict], path: Path) -> None:
    """One log-log figure: rollout MSE, swd, moment error and ELBO against time per task, one column per C."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("rollout_mse", "rollout MSE"), ("swd", "sliced W2 vs NUTS (whitened)"),
            ("moment_err", "moment error vs NUTS (whitened)"), ("elbo", "ELBO per task")]
    fig, axes = plt.subplots(len(keys), len(summaries), figsize=(6.2 * len(summaries), 3.3 * len(keys)),
                             squeeze=False)
    methods = ["SEMTRUX", *SVI, "NUTS"]
    colors = dict(zip(methods, plt.get_cmap("tab10").colors, strict=False))
    for j, summ in enumerate(summaries):
        c = summ["C"]
        mine = [r for r in rows if r["context_size"] == c]
        for i, (key, name) in enumerate(keys):
            ax = axes[i][j]
            for m in methods:
                pts = [(r["s_per_task"], r[key]) for r in mine if r["method"] == m and not r["error"]
                       and math.isfinite(r.get(key, math.nan))]
                if pts:
                    label = f"NUTS (its {summ['nuts_tasks']} task(s))" if m == "NUTS" else m
                    ax.plot(*zip(*pts, strict=True), marker="o", ms=2.5, lw=1.2, color=colors[m], label=label)
            if key == "rollout_mse":
                ax.axhline(summ["target"], color="k", ls="--", lw=0.8, label="target (SEMTRUX, 100 it)")
                for r, mk in zip([r for r in mine if r["method"] in ("MGN", "MGN(M)")], "s^", strict=False):
                    ax.plot(r["s_per_task"], r["rollout_mse"], mk, color="k", ms=7, label=r["method"])
                for r in mine:
                    if r["method"] == "FEM":
                        ax.axvline(r["s_per_task"], color="grey", ls=":", lw=1.2, label="FEM (error 0)")
            ax.set_xscale("log")
            if key != "elbo":
                ax.set_yscale("log")
            ax.set_xlabel("wall time per task [s] (inference + prediction)")
            ax.set_ylabel(name)
            ax.set_title(f"C = {c}: {name}")
            ax.grid(True, which="both", alpha=0.3)
            if i == 0:
                ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def fmt(x: float) -> str:
    return f"{x:.4g}" if math.isfinite(x) else ("inf" if x > 0 else "nan")


def line(summ: dict[str, Any]) -> str:
    return (f"semtrux_s_to_target={fmt(summ['semtrux_s'])} best_svi_s_to_target={fmt(summ['best_svi_s'])} "
            f"best_svi={summ['best_svi']} speedup={fmt(summ['speedup'])} nuts_s={fmt(summ['nuts_s'])}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="generate data, train plate-tiny briefly, small budgets")
    ap.add_argument("--run", default="/work/runs/plate-cpu", help="a trained LTS-GNS run (ltsgns evaluate-compatible)")
    ap.add_argument("--data", default="/work/data/plate", help="the run's data folder")
    ap.add_argument("--mgn", default=None, help="an MGN baseline run (default: train mgn-plate-tiny briefly)")
    ap.add_argument("--mgn-m", default=None, help="an MGN(M) baseline run (default: train mgn-m-plate-tiny briefly)")
    ap.add_argument("--contexts", default="5,10")
    ap.add_argument("--out", default="runs/bench_accuracy_time")
    ap.add_argument("--svi-max", type=int, default=None, help="override the SVI step budget (default 2000; quick 200)")
    ap.add_argument("--svi-options", default=None,
                    help="JSON of the tuned SVI options per guide (as printed after tuning): skips the tuning")
    args = ap.parse_args()
    warnings.filterwarnings("ignore", message=".*was not registered in the param store.*")
    torch.set_num_threads(1)
    s = QUICK if args.quick else FULL
    if args.svi_max:
        s = replace(s, svi_max=args.svi_max)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    run, data = quick_run(out) if args.quick else (Path(args.run), Path(args.data))
    cfg, ck = load_run(run)
    contexts = [int(x) for x in args.contexts.split(",")]
    model = model_from_checkpoint(load_tasks(data, cfg, "test", max_trajectories=1), cfg, ck)
    e = cfg.eval
    sem_opts = semtrux_options(semtrux_config(e.semtrux_variant, cfg.train.num_components, cfg.model.z_dim,
                                              e.samples_per_component))
    print(f"model {run} (step {ck['step']}), data {data}; {s.test_tasks} test tasks, NUTS on {s.nuts_tasks}; "
          f"SEMTRUX {e.semtrux_variant} K={cfg.train.num_components} N_c={e.samples_per_component}; single "
          f"thread, machine shared (timings noisy; compare ratios)", flush=True)
    if args.svi_options:
        tuned = json.loads(args.svi_options)
        missing = [g for g in SVI if g not in tuned]
        if missing:
            raise SystemExit(f"--svi-options: no options for {missing}")
    else:
        tuned = tune(Problem(model, cfg, data, "val", s.val_tasks, contexts[-1]), sem_opts, s)
    print(f"svi options: {json.dumps(tuned)}", flush=True)
    rows, summaries = [], []
    for c in contexts:
        r, summ = run_context(model, cfg, data, c, tuned, sem_opts, s)
        rows += r
        summaries.append(summ)
        write_csv(rows, out / "accuracy_time.csv")  # what is done so far survives an interrupted run
    print("single points:", flush=True)
    rows += point_rows(cfg, data, args, s, contexts)
    write_csv(rows, out / "accuracy_time.csv")
    plot(rows, summaries, out / "accuracy_time.png")
    print(f"total {time.perf_counter() - t_start:.0f}s; CSV and PNG in {out}")
    for summ in summaries:
        print(f"C={summ['C']} target_rollout_mse={summ['target']:.4g} {line(summ)}")
    print(line(summaries[-1]))


if __name__ == "__main__":
    main()
