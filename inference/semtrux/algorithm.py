r"""One SEMTRUX iteration and the iteration loop, batched over [tasks, components] (docs/spec.md §6).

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

import warnings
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
from .penalty import PenaltyMemory
from .sample_selection import SampleBuffer, draw_fresh
from .stepsize import adapt_stepsize
from .stopping import StoppingRule, stopping_rule
from .weight_update import update_weights

__all__ = [
    "IterationInfo", "NonFiniteTargetError", "SemtruxState", "nonfinite_summary", "run_semtrux", "semtrux_step"
]


class NonFiniteTargetError(FloatingPointError):
    """The target returned non-finite values at SEMTRUX samples and ``nonfinite="raise"`` was set."""


@dataclass
class SemtruxState:
    """Per-task optimiser state: ``stepsize [B, K]``, ``last_reward [B, K]`` (NaN = none), ``step [B]``."""

    stepsize: Tensor
    last_reward: Tensor
    step: Tensor


@dataclass
class IterationInfo:
    r"""Diagnostics of one iteration: ``[B, K]`` the ε used, acceptance, log η, KL(new‖old), reward, ESS;
    ``[B]`` the number of fresh samples with a non-finite target value or gradient (``num_nonfinite``),
    of which NaN values (``num_nan``) and ``-inf`` values, the forbidden ones (``num_forbidden``), the
    number of fresh samples per task (``num_samples``) and ``elbo [B]``, the estimate
    :math:`\sum_k w_k\,\mathbb E_{\mathcal N_k}[\log\tilde p - \log q]` of the ELBO of the mixture the
    iteration started from (with ``nonfinite="penalize"`` the penalised log p̃; NaN where not finite) and that
    mixture's weights ``weights [B, K]``."""

    stepsize: Tensor
    accepted: Tensor
    log_eta: Tensor
    kl: Tensor
    reward: Tensor
    ess: Tensor
    num_nonfinite: Tensor | None = None
    num_nan: Tensor | None = None
    num_samples: int = 0
    num_forbidden: Tensor | None = None
    elbo: Tensor | None = None
    weights: Tensor | None = None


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


def nonfinite_summary(infos: list[IterationInfo], task_ids: Tensor, faults_only: bool = False) -> str | None:
    """A one-line account of the non-finite target values in ``infos`` (None if there were none).

    ``faults_only``: count only the samples that are not a forbidden region (NaN or ``+inf`` values,
    non-finite gradients at finite values), i.e. leave out the ``-inf`` values.
    """
    counted = [i for i in infos if i.num_nonfinite is not None and i.num_nan is not None]
    if faults_only:
        counted = [i for i in counted if i.num_forbidden is not None]
        bad = [i.num_nonfinite - i.num_forbidden for i in counted]  # type: ignore[operator]
    else:
        bad = [i.num_nonfinite for i in counted]
    if not counted or not any(bool(b.any()) for b in bad):  # type: ignore[union-attr]
        return None
    return _summary(torch.stack(bad), torch.stack([i.num_nan for i in counted]),  # type: ignore[misc]
                    counted[0].num_samples, task_ids)


def _summary(n_bad_it: Tensor, n_nan_it: Tensor, num_samples: int, task_ids: Tensor) -> str:
    """``n_bad_it, n_nan_it [iterations, B]`` counts of ``num_samples`` fresh samples per task."""
    n_bad, n_nan = n_bad_it.sum(0), n_nan_it.sum(0)
    total = num_samples * n_bad_it.shape[0] * len(task_ids)
    worst = torch.argsort(n_bad, descending=True)[: min(5, int((n_bad > 0).sum()))]
    msg = (f"{int(n_bad.sum())} of {total} target evaluations were not finite ({int(n_nan.sum())} NaN, "
           f"{int(n_bad.sum() - n_nan.sum())} ±inf or with a non-finite gradient) in {int((n_bad > 0).sum())} of "
           f"{len(task_ids)} tasks over {n_bad_it.shape[0]} iterations; most in tasks "
           f"{task_ids[worst].tolist()} ({n_bad[worst].tolist()} samples)")
    all_bad = (n_bad_it >= num_samples).any(0)
    if bool(all_bad.any()):
        msg += (f"; tasks {task_ids[all_bad][:5].tolist()} had no finite sample in some iteration (their "
                "mixtures could not move then)")
    return msg


def semtrux_step(
    gmm: GMM,
    state: SemtruxState,
    target: TargetDensity,
    config: SemtruxConfig,
    seed: int,
    task_ids: Tensor,
    buffer: SampleBuffer | None = None,
    memory: PenaltyMemory | None = None,
) -> tuple[GMM, SemtruxState, IterationInfo]:
    """One SEMTRUX iteration for the tasks ``task_ids`` (rows of ``gmm`` and ``state``).

    ``memory``: the forbidden samples of past iterations for ``nonfinite="penalize"`` (:mod:`.penalty`;
    default: the fresh samples only).

    Raises:
        NonFiniteTargetError: with ``config.nonfinite == "raise"``, if any sample's target value or
            gradient is not finite.
    """
    buffer = buffer if buffer is not None else SampleBuffer(0)
    with _threads(config.algebra_threads):
        z = draw_fresh(gmm, config.samples_per_component, seed, task_ids, state.step)
    log_p, grad_p = target.log_density_and_grad(z)
    with _threads(config.algebra_threads):
        log_p, grad_p = log_p.to(torch.float64), grad_p.to(torch.float64)
        nonfinite = ~(torch.isfinite(log_p) & torch.isfinite(grad_p).all(-1))  # [S, B]
        num_nonfinite, num_nan = nonfinite.sum(0), torch.isnan(log_p).sum(0)
        num_forbidden = torch.isneginf(log_p).sum(0)
        if config.nonfinite == "raise" and bool(num_nonfinite.any()):
            raise NonFiniteTargetError(
                "SEMTRUX: " + _summary(num_nonfinite[None], num_nan[None], z.shape[0], task_ids)
                + " (nonfinite='raise'; "
                "'warn' drops such samples, 'penalize' pushes the mixture out of a forbidden region)"
            )
        samples = buffer.add(gmm, z, log_p, grad_p)
        penalty, penalty_samples = None, None
        if config.nonfinite == "penalize":
            memory = memory if memory is not None else PenaltyMemory(0)
            penalty_samples = memory.add(gmm, z, ~torch.isfinite(log_p))
            if penalty_samples is not None:  # else no stored sample is forbidden: the penalty terms are zero
                penalty = config.nonfinite_penalty
        est = stein_estimate(gmm, samples, penalty, penalty_samples)
        stepsize = adapt_stepsize(state.stepsize, est.reward, state.last_reward, config)
        tr = trust_region_update(gmm, est.R, est.r, stepsize, config.bisection_steps, config.max_log_eta,
                                 config.eta_search, config.newton_steps)
        log_w = gmm.log_weights
        weights = log_w.exp()
        elbo = (weights * est.reward).sum(-1)
        if config.update_weights and gmm.num_components > 1:
            log_w = update_weights(log_w, est.reward, config.weight_stepsize, config.min_weight)
    new_gmm = GMM(log_w, tr.means, tr.chol)
    new_state = SemtruxState(
        stepsize=stepsize,
        last_reward=torch.where(torch.isfinite(est.reward), est.reward, state.last_reward),
        step=state.step + 1,
    )
    info = IterationInfo(stepsize, tr.accepted, tr.log_eta, tr.kl, est.reward, est.ess, num_nonfinite, num_nan,
                         z.shape[0], num_forbidden, elbo, weights)
    return new_gmm, new_state, info


def run_semtrux(
    gmm: GMM,
    state: SemtruxState,
    target: TargetDensity,
    config: SemtruxConfig,
    num_iters: int,
    seed: int,
    task_ids: Tensor,
    buffer: SampleBuffer | None = None,
    stopping: StoppingRule | None = None,
) -> tuple[GMM, SemtruxState, list[IterationInfo]]:
    """At most ``num_iters`` iterations. ``buffer`` (default: a fresh one) carries the reused samples; pass one
    started from stored per-task history to continue it, and read ``buffer.history`` afterwards.
    ``stopping`` (default: ``config.stop_rule``, :mod:`.stopping`) ends the run early when it says so
    after an iteration; the iterations run are ``len(infos)``.

    With ``config.nonfinite == "warn"`` a single ``RuntimeWarning`` summarises the non-finite target
    values of the call; with ``"penalize"`` one summarises those that are not ``-inf`` (counts per task
    are in every :class:`IterationInfo`).
    """
    buffer = buffer if buffer is not None else SampleBuffer(config.reuse_iterations)
    memory = PenaltyMemory(config.penalty_memory)
    stop = stopping if stopping is not None else stopping_rule(config)
    infos: list[IterationInfo] = []
    with torch.no_grad():
        for _ in range(num_iters):
            gmm, state, info = semtrux_step(gmm, state, target, config, seed, task_ids, buffer, memory)
            infos.append(info)
            if stop(infos):
                break
    if config.nonfinite == "warn":
        msg = nonfinite_summary(infos, task_ids)
        if msg is not None:
            warnings.warn(f"SEMTRUX: {msg}; these samples were dropped from the estimates (nonfinite='warn'): "
                          "a forbidden region is then ignored -- use nonfinite='penalize' to move the mixture "
                          "out of it, or 'raise'", RuntimeWarning, stacklevel=3)
    elif config.nonfinite == "penalize":
        msg = nonfinite_summary(infos, task_ids, faults_only=True)
        if msg is not None:
            warnings.warn(f"SEMTRUX: not counting -inf values (forbidden regions), {msg}; NaN, +inf and "
                          "non-finite gradients are a fault of the target, not a constraint: NaN and +inf values "
                          "were penalised like a forbidden region, finite values with a non-finite gradient "
                          "dropped (nonfinite='penalize'; 'raise' stops at the first)", RuntimeWarning, stacklevel=3)
    return gmm, state, infos
