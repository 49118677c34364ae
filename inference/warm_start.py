r"""Warm starts for a task's mixture: from a library of Gaussians, chosen by the target, with a fall-back.

SEMTRUX from the prior spends its first iterations finding where the posterior is. When posteriors of
similar tasks are known (the training tasks' mixtures of a meta-learned model), a new task can start
from those that explain its data best:

1. :meth:`StartLibrary.from_gmm` — the library: the components of known mixtures, ``means [M, d]`` and
   covariance factors ``chol [M, d, d]`` (at most ``max_size``; every mixture's heaviest first).
2. :func:`library_start` — per task the ``K`` library components with the highest :math:`\log\tilde p` at
   their means (one target call of ``M`` points per task), as equal-weight components with their library
   covariance scaled by ``cov_scale`` or with a given covariance (e.g. the prior start's).
3. :func:`choose_start` — per task the candidate start (e.g. the prior start and the library start) with
   the higher ELBO estimate

   .. math::

       \hat L(q) = \sum_k w_k\,\frac{1}{N}\sum_{i=1}^N \big[\log\tilde p(z_{ki}) - \log q(z_{ki})\big],
       \qquad z_{ki} \sim \mathcal N_k,

   from ``N`` samples per component of every candidate in one target call (``K·N`` per candidate and
   task, from the per-task stream :data:`START_STREAM`, so the choice is deterministic under the seed
   and does not depend on the batch). A library that explains a task worse than the prior is not used
   for it: the task starts from the prior, bit for bit as without a library.

A better start need not stay ahead: narrow components far from the posterior move slowly under the KL
trust region, so a task can fall behind the prior start after a few iterations although it started
higher. :func:`run_from_starts` therefore *probes*: it runs every candidate start of a task side by
side for ``probe_iters`` SEMTRUX iterations (one target call for all of them, the same per-task random
numbers for each), keeps per task the run with the highest ELBO estimate over the last probe
iterations (the first candidate, the fall-back, on ties) and continues only that one. A task whose
prior start leads after the probe goes on exactly as from the prior start alone. The probe costs
``len(candidates)`` × the target evaluations of its iterations; beyond it "never lower than the prior
start" is what the tests and the benchmark measure, not a theorem.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .gmm import GMM, log_prob, sample_components
from .rng import task_normal
from .semtrux import IterationInfo, SemtruxConfig, SemtruxState, run_semtrux
from .semtrux.stopping import FixedCount, StoppingRule, stopping_rule
from .target import TargetDensity

__all__ = ["START_STREAM", "StartLibrary", "choose_start", "elbo_estimate", "library_start", "run_from_starts"]

#: stream id of the per-task random stream of :func:`elbo_estimate` (0: initialisation, 1: SEMTRUX samples)
START_STREAM = 2


@dataclass
class StartLibrary:
    """Gaussians to start components from: ``means [M, d]``, ``chol [M, d, d]`` (covariance factors)."""

    means: Tensor
    chol: Tensor

    def __post_init__(self) -> None:
        if self.means.dim() != 2 or self.chol.shape != (*self.means.shape, self.means.shape[-1]):
            raise ValueError(f"StartLibrary: means [M, d] and chol [M, d, d], got {list(self.means.shape)} and "
                             f"{list(self.chol.shape)}")
        if not (torch.isfinite(self.means).all() and torch.isfinite(self.chol).all()):
            raise ValueError("StartLibrary: means and chol must be finite")

    @property
    def size(self) -> int:
        return int(self.means.shape[0])

    @classmethod
    def from_gmm(cls, gmm: GMM, max_size: int | None = None) -> StartLibrary:
        """The components of the mixtures ``gmm``: every row's heaviest component, then every row's second
        heaviest, and so on, cut at ``max_size``; with more rows than ``max_size`` the heaviest component
        of ``max_size`` evenly spaced rows (deterministic: no random choice)."""
        B, K, d = gmm.means.shape
        rows = torch.arange(B)
        if max_size is not None and B > max_size:
            rows = torch.unique(torch.linspace(0, B - 1, max_size).round().long())
        order = torch.argsort(gmm.log_weights[rows], dim=1, descending=True, stable=True)  # [R, K]
        r = rows[:, None].expand_as(order).T.reshape(-1)  # rank-major: all rows' best, then all rows' second...
        k = order.T.reshape(-1)
        if max_size is not None:
            r, k = r[:max_size], k[:max_size]
        return cls(gmm.means[r, k].double().clone(), gmm.chol[r, k].double().clone())


def _values(target: TargetDensity, z: Tensor) -> Tensor:
    """``log p̃ [S, B]`` at ``z [S, B, d]``, non-finite values as ``-inf``."""
    log_p, _ = target.log_density_and_grad(z)
    return torch.where(torch.isfinite(log_p), log_p.to(torch.float64), -torch.inf)


def library_start(library: StartLibrary, target: TargetDensity, num_tasks: int, num_components: int,
                  cov_scale: float = 1.0, scale_tril: Tensor | None = None) -> GMM:
    """Per task the ``num_components`` library Gaussians with the highest ``log p̃`` at their means, equal
    weights; needs ``library.size >= num_components``.

    Covariances: the library's × ``cov_scale``, or ``scale_tril`` (``[B, K, d, d]``, e.g. the prior start's,
    so that only the means come from the library). A narrow library component far from a task's posterior
    moves slowly under the KL trust region; with the prior start's covariance the start keeps the prior
    start's room to move (on the linear-Gaussian tests it then leads the prior start at every iteration).
    """
    if library.size < num_components:
        raise ValueError(f"library_start: the library has {library.size} Gaussians, fewer than the "
                         f"{num_components} components of a start")
    if cov_scale <= 0:
        raise ValueError(f"library_start: cov_scale must be > 0, got {cov_scale}")
    M, d = library.means.shape
    values = _values(target, library.means[:, None, :].expand(M, num_tasks, d).contiguous())  # [M, B]
    best = torch.topk(values.T, num_components, dim=-1, sorted=True).indices  # [B, K], ties by position
    log_w = torch.full((num_tasks, num_components), -math.log(num_components), dtype=torch.float64)
    chol = math.sqrt(cov_scale) * library.chol[best] if scale_tril is None else scale_tril.double().expand(
        num_tasks, num_components, d, d).clone()
    return GMM(log_w, library.means[best], chol)


def elbo_estimate(candidates: Sequence[GMM], target: TargetDensity, samples_per_component: int, seed: int,
                  task_ids: Tensor) -> Tensor:
    """``[n, B]`` ELBO estimates of the ``n`` candidate mixtures (module docstring), in one target call."""
    if not candidates:
        raise ValueError("elbo_estimate: no candidates")
    B, K, d = candidates[0].means.shape
    N = samples_per_component
    zeros = torch.zeros(B, dtype=torch.long)
    eps = task_normal(seed, task_ids, zeros, START_STREAM, (K, N, d))  # common numbers for every candidate
    zs = [sample_components(g, eps).reshape(B, K * N, d).transpose(0, 1) for g in candidates]  # [K·N, B, d]
    values = _values(target, torch.cat(zs, dim=0)).split(K * N, dim=0)
    out = []
    for g, z, v in zip(candidates, zs, values, strict=True):
        delta = (v - log_prob(g, z)).view(K, N, B).mean(1)  # [K, B]
        out.append((g.log_weights.exp().T * delta).sum(0))
    return torch.nan_to_num(torch.stack(out), nan=-torch.inf)


def choose_start(candidates: Sequence[GMM], target: TargetDensity, samples_per_component: int, seed: int,
                 task_ids: Tensor) -> tuple[GMM, Tensor, Tensor]:
    """Per task the candidate with the highest ELBO estimate; ties go to the earlier candidate (put the
    fall-back first). Returns the chosen mixtures, the choice ``[B]`` and the estimates ``[n, B]``."""
    elbo = elbo_estimate(candidates, target, samples_per_component, seed, task_ids)
    choice = torch.argmax(elbo, dim=0)  # the first maximum: the fall-back wins ties and all -inf
    pick = [choice == i for i in range(len(candidates))]

    def select(field: str) -> Tensor:
        values = [getattr(g, field) for g in candidates]
        out = values[0].clone()
        for i in range(1, len(values)):
            m = pick[i].view(-1, *([1] * (out.dim() - 1)))
            out = torch.where(m, values[i], out)
        return out

    return GMM(select("log_weights"), select("means"), select("chol")), choice, elbo


class _Stacked:
    """``n`` copies of every task as one batch ``[S, n·B, d]``, evaluated as ``[n·S, B, d]`` by ``base``."""

    def __init__(self, base: TargetDensity, n: int) -> None:
        self.base, self.n = base, n

    @property
    def num_evals(self) -> int:
        return self.base.num_evals

    def log_density_and_grad(self, z: Tensor) -> tuple[Tensor, Tensor]:
        S, nB, d = z.shape
        B = nB // self.n
        zz = z.view(S, self.n, B, d).transpose(0, 1).reshape(self.n * S, B, d)
        log_p, grad = self.base.log_density_and_grad(zz)
        return (log_p.view(self.n, S, B).transpose(0, 1).reshape(S, nB),
                grad.view(self.n, S, B, d).transpose(0, 1).reshape(S, nB, d))


def _rows(info: IterationInfo, idx: Tensor, n: int) -> IterationInfo:
    """The rows ``idx`` of an iteration's per-task diagnostics over ``n`` stacked copies."""
    out = {}
    for name, value in vars(info).items():
        if isinstance(value, Tensor) and value.dim() >= 1 and value.shape[0] == n * idx.shape[0]:
            value = value[idx]
        out[name] = value
    return IterationInfo(**out)


def run_from_starts(
    candidates: Sequence[GMM],
    target: TargetDensity,
    config: SemtruxConfig,
    num_iters: int,
    seed: int,
    task_ids: Tensor,
    probe_iters: int = 10,
    score_iters: int = 3,
    stopping: StoppingRule | None = None,
) -> tuple[GMM, SemtruxState, list[IterationInfo], Tensor]:
    """At most ``num_iters`` SEMTRUX iterations per task from the best of ``candidates`` (module docstring).

    The first ``probe_iters`` iterations run all candidates of a task; the one with the highest mean ELBO
    estimate over the last ``score_iters`` of them continues (ties and non-finite estimates: the earlier
    candidate, so put the fall-back first). The stopping rule (default ``config.stop_rule``) sees the
    chosen run's diagnostics from the first iteration on. Sample reuse, if configured, restarts after the
    probe. Returns the mixtures, their SEMTRUX state, the diagnostics of the chosen runs and the choice ``[B]``.
    """
    if not candidates:
        raise ValueError("run_from_starts: no candidates")
    n = len(candidates)
    B, K = candidates[0].means.shape[:2]
    rule = stopping if stopping is not None else stopping_rule(config)
    probe = min(probe_iters, num_iters) if n > 1 else 0
    f64 = torch.float64
    state = SemtruxState(torch.full((n * B, K), config.initial_stepsize, dtype=f64),
                         torch.full((n * B, K), float("nan"), dtype=f64), torch.zeros(n * B, dtype=torch.long))
    gmm = GMM(torch.cat([g.log_weights for g in candidates]), torch.cat([g.means for g in candidates]),
              torch.cat([g.chol for g in candidates]))
    choice = torch.zeros(B, dtype=torch.long)
    infos: list[IterationInfo] = []
    if probe > 0:
        gmm, state, probed = run_semtrux(gmm, state, _Stacked(target, n), config, probe, seed, task_ids.repeat(n),
                                         stopping=FixedCount())
        recent = [i.elbo for i in probed[-max(1, min(score_iters, probe)):] if i.elbo is not None]
        score = torch.stack(recent).mean(0).view(n, B) if recent else torch.zeros(n, B, dtype=torch.float64)
        choice = torch.argmax(torch.nan_to_num(score, nan=-torch.inf), dim=0)
        idx = choice * B + torch.arange(B)
        infos = [_rows(i, idx, n) for i in probed]
    else:
        idx = torch.arange(B)
    gmm = GMM(gmm.log_weights[idx], gmm.means[idx], gmm.chol[idx])
    state = SemtruxState(state.stepsize[idx], state.last_reward[idx], state.step[idx])
    if num_iters > probe and not rule(infos):
        done = list(infos)

        def stop(more: Sequence[IterationInfo]) -> bool:
            return rule(done + list(more))

        gmm, state, more = run_semtrux(gmm, state, target, config, num_iters - probe, seed, task_ids, stopping=stop)
        infos += more
    return gmm, state, infos, choice
