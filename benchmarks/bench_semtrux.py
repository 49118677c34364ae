"""Benchmark: where a SEMTRUX iteration spends its time, before and after (docs/spec.md §6).

Linear-Gaussian model, d = 8, K = 3, N_c = 40 samples per component, 64 tasks. Four paths, all from the
*same* state (the guide after a few warm-up iterations), timed alternately so machine load hits them alike:

* ``before``      -- ``eta_search="bisection"`` (the original 33-candidate search) with the target evaluated
  through the Pyro model (one vectorised ``poutine.condition`` + ``trace`` call and autograd per
  iteration), the original iteration's search and target path. Everything else is the current code (its Stein
  estimate, sampler and toy model are cheaper than the original's), so ``before`` is faster than the original
  iteration and the speed-up is understated.
* ``newton+pyro`` -- today's default search, target still through the Pyro model.
* ``bisect+fast`` -- the original search with the model's own log-density and closed-form gradient
  (``ToyProblem.target()``, a :class:`~inference.target.GradientTarget`: no trace, no autograd).
* ``new``         -- the default search with the model's fast target: what an iteration costs when the
  model offers one (LTS-GNS training and prediction always pass their fast path ``target=``).

The breakdown times (in CPU time) each stage of :func:`inference.semtrux.semtrux_step` separately: drawing the samples,
the target (log p̃ and its gradient), the Stein estimate, the trust-region η search + update, the weight
update. It checks that the paths give the same step (max |Δ| of means and Cholesky factors, identical
acceptance) and the same mixtures after a 30-iteration run, ``before`` against ``new``.

Times are medians of wall-clock time (``perf_counter``) and of the thread's CPU time (``thread_time``, less
sensitive to other processes on the same core). ``bisection_share`` is the η search's share of the
``before`` iteration; ``speedup_vs_before`` is ``before / new`` in wall time.

Usage: ``python benchmarks/bench_semtrux.py [--quick]``; last line
``ms_per_iter_64=X bisection_share=Y speedup_vs_before=Z`` (X for ``new``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from inference.guide import GMMGuide
from inference.semtrux import SemtruxConfig, SemtruxState, semtrux_step, stein_estimate, trust_region_update
from inference.semtrux.sample_selection import SampleBuffer, draw_fresh
from inference.semtrux.stepsize import adapt_stepsize
from inference.semtrux.weight_update import update_weights
from inference.target import PyroModelTarget
from inference.toy_models import make_linear_gaussian


def stages(gmm, state, target, config, ids) -> dict[str, float]:
    """CPU seconds (this thread) per stage of one iteration (the same computation as ``semtrux_step``)."""
    out: dict[str, float] = {}

    def timed(name: str, fn: Callable[[], object]) -> object:
        t0 = time.thread_time()
        res = fn()
        out[name] = time.thread_time() - t0
        return res

    with torch.no_grad():
        z = timed("sample", lambda: draw_fresh(gmm, config.samples_per_component, 0, ids, state.step))
        log_p, grad_p = timed("target", lambda: target.log_density_and_grad(z))
        samples = SampleBuffer(0).add(gmm, z, log_p, grad_p)
        est = timed("estimate", lambda: stein_estimate(gmm, samples))
        eps = adapt_stepsize(state.stepsize, est.reward, state.last_reward, config)
        timed("eta_search", lambda: trust_region_update(gmm, est.R, est.r, eps, config.bisection_steps,
                                                        config.max_log_eta, config.eta_search, config.newton_steps))
        timed("weights", lambda: update_weights(gmm.log_weights, est.reward, config.weight_stepsize,
                                                config.min_weight))
    return out


PATHS = ("before", "newton+pyro", "bisect+fast", "new")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (< 30 s)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    repeats = 15 if args.quick else 60
    prob = make_linear_gaussian(num_tasks=64, dim=8, num_obs=8, sigma=0.5, seed=0)
    ids = torch.arange(64)
    newton, bisection = SemtruxConfig(), SemtruxConfig(eta_search="bisection")
    guide = GMMGuide(prob.model, 64, config=newton, seed=0)
    guide.update(*prob.args, num_iters=5)  # a realistic mid-run state (not the prior)
    gmm = guide.gmm()
    state = SemtruxState(guide.stepsize.clone(), guide.last_reward.clone(), guide.step.clone())
    pyro_target, fast_target = PyroModelTarget(prob.model, prob.args), prob.target()
    paths = {"before": (bisection, pyro_target), "newton+pyro": (newton, pyro_target),
             "bisect+fast": (bisection, fast_target), "new": (newton, fast_target)}

    # same step from the same state
    with torch.no_grad():
        res = {k: semtrux_step(gmm, state, t, c, 0, ids) for k, (c, t) in paths.items()}

    def step_diff(a: str, b: str) -> str:
        (ga, _, ia), (gb, _, ib) = res[a], res[b]
        diff = max(float((ga.means - gb.means).abs().max()), float((ga.chol - gb.chol).abs().max()))
        return f"{diff:.2e} (identical acceptance: {bool(torch.equal(ia.accepted, ib.accepted))})"

    wall: dict[str, list[float]] = {k: [] for k in paths}
    cpu: dict[str, list[float]] = {k: [] for k in paths}
    stage_times: dict[str, dict[str, list[float]]] = {k: {} for k in paths}
    for cfg, target in paths.values():  # warm-up
        stages(gmm, state, target, cfg, ids)
    for _ in range(repeats):
        for name, (cfg, target) in paths.items():
            t0, c0 = time.perf_counter(), time.thread_time()
            with torch.no_grad():
                semtrux_step(gmm, state, target, cfg, 0, ids)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.thread_time() - c0)
            for stage, sec in stages(gmm, state, target, cfg, ids).items():
                stage_times[name].setdefault(stage, []).append(sec)

    # 30 iterations from the prior, before and new: final moments agree?
    finals = {}
    for name in ("before", "new"):
        cfg, target = paths[name]
        g = GMMGuide(prob.model, 64, config=cfg, seed=0)
        g.update(num_iters=30, target=target, task_ids=ids)
        finals[name] = g.moments()
    run_diff = max(float((a - b).abs().max()) for a, b in zip(finals["new"], finals["before"], strict=True))

    med = {k: 1e3 * statistics.median(v) for k, v in wall.items()}
    med_cpu = {k: 1e3 * statistics.median(v) for k, v in cpu.items()}
    print("SEMTRUX iteration, linear-Gaussian d=8, K=3, N_c=40, 64 tasks, single thread; "
          f"median of {repeats} alternating repeats [ms]")
    print("  " + f"{'stage [CPU]':>14s}" + "".join(f"{k:>13s}" for k in paths))
    for stage in stage_times["new"]:
        print("  " + f"{stage:>14s}" + "".join(f"{1e3 * statistics.median(stage_times[k][stage]):13.2f}"
                                               for k in paths))
    print("  " + f"{'iteration':>14s}" + "".join(f"{med[k]:13.2f}" for k in paths) + "   (wall)")
    print("  " + f"{'(CPU time)':>14s}" + "".join(f"{med_cpu[k]:13.2f}" for k in paths))
    print("  " + f"{'vs before':>14s}" + "".join(f"{med['before'] / med[k]:12.2f}x" for k in paths) + "   (wall)")
    print("  " + f"{'(CPU time)':>14s}" + "".join(f"{med_cpu['before'] / med_cpu[k]:12.2f}x" for k in paths))

    def share(name: str) -> float:
        return statistics.median(stage_times[name]["eta_search"]) / statistics.median(
            [sum(x) for x in zip(*stage_times[name].values(), strict=True)])

    print("  η-search share of the iteration: " + ", ".join(f"{k} {share(k):.2f}" for k in paths))
    print(f"  same step from the same state, max |Δ| means/chol: newton vs bisection (Pyro path) "
          f"{step_diff('newton+pyro', 'before')}; fast vs Pyro target (newton) {step_diff('new', 'newton+pyro')}; "
          f"new vs before {step_diff('new', 'before')}")
    print(f"  after 30 iterations from the prior, new vs before: max |Δ| of mixture mean/cov = {run_diff:.2e}")
    print(f"  per task-iteration: {med['new'] / 64:.3f} ms (new) vs {med['before'] / 64:.3f} ms (before); "
          f"Pyro model path with the new search: ms_per_iter_64={med['newton+pyro']:.2f} "
          f"speedup_vs_before={med['before'] / med['newton+pyro']:.2f}")
    print(f"ms_per_iter_64={med['new']:.2f} bisection_share={share('before'):.2f} "
          f"speedup_vs_before={med['before'] / med['new']:.2f}")


if __name__ == "__main__":
    main()
