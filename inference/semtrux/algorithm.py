r"""One SEMTRUX iteration and the iteration loop, batched over [tasks, components] (SPEC §6).

Order within an iteration (a loop over *iterations* only, never over tasks):

1. :func:`~.sample_selection.draw_fresh` — ``N_c`` samples per component from the per-task stream,
   one batched target evaluation ``log p̃, ∇ log p̃`` for all ``K·N_c`` samples of all tasks;
   optional reuse of buffered samples (:class:`~.sample_selection.SampleBuffer`).
2. + 3. :func:`~.ng_estimation.stein_estimate` — δ with the mixture q, Stein estimates ``R, r``, rewards.
5. :func:`~.stepsize.adapt_stepsize` — ε from the reward improvement (or fixed).
4. :func:`~.component_update.trust_region_update` — KL-bounded natural-parameter step.
6. :func:`~.weight_update.update_weights` — log-weights from the rewards.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import Tensor

from ..gmm import GMM
from ..target import TargetDensity
from .component_update import trust_region_update
from .config import SemtruxConfig
from .ng_estimation import stein_estimate
from .sample_selection import SampleBuffer, draw_fresh
from .stepsize import adapt_stepsize
from .weight_update import update_weights

__all__ = ["IterationInfo", "SemtruxState", "run_semtrux", "semtrux_step"]


@dataclass
class SemtruxState:
    """Per-task optimiser state: ``stepsize [B, K]``, ``last_reward [B, K]`` (NaN = none), ``step [B]``."""

    stepsize: Tensor
    last_reward: Tensor
    step: Tensor


@dataclass
class IterationInfo:
    """Diagnostics of one iteration, all ``[B, K]``: the ε used, acceptance, log η, KL(new‖old), reward, ESS."""

    stepsize: Tensor
    accepted: Tensor
    log_eta: Tensor
    kl: Tensor
    reward: Tensor
    ess: Tensor


@contextmanager
def _threads(n: int | None) -> Iterator[None]:
    previous = torch.get_num_threads()
    if n is not None and n != previous:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != previous:
            torch.set_num_threads(previous)


def semtrux_step(
    gmm: GMM,
    state: SemtruxState,
    target: TargetDensity,
    config: SemtruxConfig,
    seed: int,
    task_ids: Tensor,
    buffer: SampleBuffer | None = None,
) -> tuple[GMM, SemtruxState, IterationInfo]:
    """One SEMTRUX iteration for the tasks ``task_ids`` (rows of ``gmm`` and ``state``)."""
    buffer = buffer if buffer is not None else SampleBuffer(0)
    with _threads(config.algebra_threads):
        z = draw_fresh(gmm, config.samples_per_component, seed, task_ids, state.step)
    log_p, grad_p = target.log_density_and_grad(z)
    with _threads(config.algebra_threads):
        samples = buffer.add(gmm, z, log_p.to(torch.float64), grad_p.to(torch.float64))
        est = stein_estimate(gmm, samples)
        stepsize = adapt_stepsize(state.stepsize, est.reward, state.last_reward, config)
        tr = trust_region_update(gmm, est.R, est.r, stepsize, config.bisection_steps, config.max_log_eta)
        log_w = gmm.log_weights
        if config.update_weights and gmm.num_components > 1:
            log_w = update_weights(log_w, est.reward, config.weight_stepsize, config.min_weight)
    new_gmm = GMM(log_w, tr.means, tr.chol)
    new_state = SemtruxState(
        stepsize=stepsize,
        last_reward=torch.where(torch.isfinite(est.reward), est.reward, state.last_reward),
        step=state.step + 1,
    )
    info = IterationInfo(stepsize, tr.accepted, tr.log_eta, tr.kl, est.reward, est.ess)
    return new_gmm, new_state, info


def run_semtrux(
    gmm: GMM,
    state: SemtruxState,
    target: TargetDensity,
    config: SemtruxConfig,
    num_iters: int,
    seed: int,
    task_ids: Tensor,
) -> tuple[GMM, SemtruxState, list[IterationInfo]]:
    """``num_iters`` iterations; the sample buffer (for reuse) lives only within this call."""
    buffer = SampleBuffer(config.reuse_iterations)
    infos: list[IterationInfo] = []
    with torch.no_grad():
        for _ in range(num_iters):
            gmm, state, info = semtrux_step(gmm, state, target, config, seed, task_ids, buffer)
            infos.append(info)
    return gmm, state, infos
