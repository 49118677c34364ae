"""Benchmark: where a SEMTRUX iteration spends its time, Newton vs bisection η search (SPEC §6).

Linear-Gaussian model, d = 8, K = 3, N_c = 40 samples per component, 64 tasks, evaluated through the
Pyro model (one vectorised ``poutine.condition`` + ``trace`` call per iteration). Both step-size searches
start every timed iteration from the *same* state (the guide after a few warm-up iterations) and are
timed alternately, so machine load hits both alike; medians over the repeats are reported. The
breakdown times each stage of :func:`inference.semtrux.semtrux_step` separately: drawing the samples,
the target (log p̃ and its gradient), the Stein estimate, the trust-region η search + update, the weight
update. It also checks that both searches give the same step (max |Δ| of means and Cholesky factors,
identical acceptance) and a 30-iteration run.

``speedup_vs_before`` compares the full iteration with ``eta_search="newton"`` (default) against
``eta_search="bisection"`` (the original 33-candidate search), all other code equal.
``bisection_share`` is the share of the η search in the iteration with the original search. The same
comparison with the model's log-density as a plain torch function (a fast path, no Pyro trace) is printed
too: there the target costs less and the η search's share, and so the speed-up, is larger.

Usage: ``python benchmarks/bench_semtrux.py [--quick]``; last line
``ms_per_iter_64=X bisection_share=Y speedup_vs_before=Z`` (X for the Newton search).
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
from inference.target import CallableTarget, PyroModelTarget
from inference.toy_models import make_linear_gaussian


def stages(gmm, state, target, config, ids) -> dict[str, float]:
    """Seconds per stage of one iteration (the same computation as ``semtrux_step``)."""
    out: dict[str, float] = {}

    def timed(name: str, fn: Callable[[], object]) -> object:
        t0 = time.perf_counter()
        res = fn()
        out[name] = time.perf_counter() - t0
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


def fast_linear_gaussian(A: torch.Tensor, y: torch.Tensor, sigma: float) -> CallableTarget:
    """The same log p̃ as a plain torch function (the model's fast path, no Pyro trace)."""

    def log_p(z: torch.Tensor) -> torch.Tensor:  # z [S, B, d] -> [S, B]
        resid = y - (A @ z.unsqueeze(-1)).squeeze(-1)
        return -0.5 * (z * z).sum(-1) - 0.5 * (resid * resid).sum(-1) / sigma**2

    return CallableTarget(log_p)


def time_iterations(gmm, state, target, configs, ids, repeats) -> dict[str, float]:
    """Median ms per iteration for each config, timed alternately from the same state."""
    times: dict[str, list[float]] = {k: [] for k in configs}
    with torch.no_grad():
        for _ in range(repeats):
            for name, cfg in configs.items():
                t0 = time.perf_counter()
                semtrux_step(gmm, state, target, cfg, 0, ids)
                times[name].append(time.perf_counter() - t0)
    return {k: 1e3 * statistics.median(v) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (< 30 s)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    repeats = 15 if args.quick else 60
    prob = make_linear_gaussian(num_tasks=64, dim=8, num_obs=8, sigma=0.5, seed=0)
    ids = torch.arange(64)
    configs = {"newton": SemtruxConfig(), "bisection": SemtruxConfig(eta_search="bisection")}
    guide = GMMGuide(prob.model, 64, config=configs["newton"], seed=0)
    guide.update(*prob.args, num_iters=5)  # a realistic mid-run state (not the prior)
    gmm = guide.gmm()
    state = SemtruxState(guide.stepsize.clone(), guide.last_reward.clone(), guide.step.clone())
    target = PyroModelTarget(prob.model, prob.args)

    # same step from the same state
    with torch.no_grad():
        res = {k: semtrux_step(gmm, state, target, c, 0, ids) for k, c in configs.items()}
    (g_new, _, i_new), (g_old, _, i_old) = res["newton"], res["bisection"]
    step_diff = max(float((g_new.means - g_old.means).abs().max()), float((g_new.chol - g_old.chol).abs().max()))
    same_accept = bool(torch.equal(i_new.accepted, i_old.accepted))

    iter_times: dict[str, list[float]] = {k: [] for k in configs}
    stage_times: dict[str, dict[str, list[float]]] = {k: {} for k in configs}
    for cfg in configs.values():  # warm-up
        stages(gmm, state, target, cfg, ids)
    for _ in range(repeats):
        for name, cfg in configs.items():
            t0 = time.perf_counter()
            with torch.no_grad():
                semtrux_step(gmm, state, target, cfg, 0, ids)
            iter_times[name].append(time.perf_counter() - t0)
            for stage, sec in stages(gmm, state, target, cfg, ids).items():
                stage_times[name].setdefault(stage, []).append(sec)

    # 30 iterations with each search from the prior: final moments agree?
    finals = {}
    for name, cfg in configs.items():
        g = GMMGuide(prob.model, 64, config=cfg, seed=0)
        g.update(*prob.args, num_iters=30)
        finals[name] = g.moments()
    run_diff = max(float((a - b).abs().max()) for a, b in zip(finals["newton"], finals["bisection"], strict=True))

    med = {k: 1e3 * statistics.median(v) for k, v in iter_times.items()}
    print("SEMTRUX iteration, linear-Gaussian d=8, K=3, N_c=40, 64 tasks (Pyro model path), single thread; "
          f"median of {repeats} alternating repeats [ms]")
    print(f"  {'stage':>12s} {'bisection':>10s} {'newton':>10s}")
    for stage in stage_times["newton"]:
        old = 1e3 * statistics.median(stage_times["bisection"][stage])
        new = 1e3 * statistics.median(stage_times["newton"][stage])
        print(f"  {stage:>12s} {old:10.2f} {new:10.2f}")
    print(f"  {'iteration':>12s} {med['bisection']:10.2f} {med['newton']:10.2f}")
    old_share = statistics.median(stage_times["bisection"]["eta_search"]) / statistics.median(
        [sum(x) for x in zip(*stage_times["bisection"].values(), strict=True)])
    new_share = statistics.median(stage_times["newton"]["eta_search"]) / statistics.median(
        [sum(x) for x in zip(*stage_times["newton"].values(), strict=True)])
    print(f"  η-search share of the iteration: bisection {old_share:.2f}, newton {new_share:.2f}")
    print(f"  same step from the same state: max |Δ| means/chol = {step_diff:.2e}, identical acceptance: "
          f"{same_accept}; after 30 iterations max |Δ| of mixture mean/cov = {run_diff:.2e}")
    print(f"  per task-iteration: {med['newton'] / 64:.3f} ms (newton) vs {med['bisection'] / 64:.3f} ms (bisection)")
    A, y, sigma, _ = prob.args
    fast = time_iterations(gmm, state, fast_linear_gaussian(A, y, sigma), configs, ids, repeats)
    print(f"  fast path (plain torch target, no Pyro trace): {fast['bisection']:.2f} ms (bisection) vs "
          f"{fast['newton']:.2f} ms (newton) per iteration: {fast['bisection'] / fast['newton']:.2f}x")
    print(f"ms_per_iter_64={med['newton']:.2f} bisection_share={old_share:.2f} "
          f"speedup_vs_before={med['bisection'] / med['newton']:.2f}")


if __name__ == "__main__":
    main()
