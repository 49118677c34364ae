r"""Step 4 of SEMTRUX: the KL trust-region component update (docs/spec.md §6), batched over [tasks, components].

With the quadratic reward model :math:`\delta(z)\approx -\tfrac12 z^\top R z + r^\top z` (which already
contains :math:`-\log q`), maximising :math:`\mathbb E_{q'}[\delta]` subject to
:math:`\mathrm{KL}(q'\|q)\le\varepsilon` gives :math:`q' \propto q\,\exp(\delta/\eta)`, i.e. in natural
parameters

.. math::

    \Lambda'(\eta) = \Lambda + R/\eta, \qquad h'(\eta) = \Lambda\mu + r/\eta, \qquad
    \mu' = \Lambda'^{-1} h', \qquad \eta \ge 1.

:math:`\eta = 1` is the full natural-gradient (Newton) step — for a Gaussian target and exact estimates
it lands on the target — and a larger :math:`\eta` is a smaller step (:math:`\eta\to\infty` keeps the component).
The smallest feasible :math:`\eta` is found from the closed-form KL by Newton steps on :math:`\log\eta`
(:mod:`.eta_search`; one candidate built per component) or, selectable, by the original vectorised
bisection on :math:`\log\eta\in[0,\log\eta_{max}]` (33 candidates per component);
a candidate is feasible when :math:`\Lambda'` is positive definite (``torch.linalg.cholesky_ex`` info 0),
the resulting covariance :math:`L'L'^\top` factorises too (a numerical guard against near-singular
steps that an unbounded ε would allow), every number is finite and
:math:`\mathrm{KL}(\mathcal N'\|\mathcal N)\le\varepsilon`. If :math:`\eta=1` is
feasible it is taken; if not even :math:`\eta_{max}` is, the component is kept bit-identical.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from ..gmm import GMM, gaussian_kl, precision_to_chol
from .eta_search import closed_form_candidate, eta_problem, newton_log_eta

__all__ = ["TrustRegionResult", "trust_region_update"]


@dataclass
class TrustRegionResult:
    """New components and per-component diagnostics ``[B, K]``."""

    means: Tensor
    chol: Tensor
    accepted: Tensor
    log_eta: Tensor
    kl: Tensor


def _candidate(
    prec: Tensor, h: Tensor, R: Tensor, r: Tensor, old: GMM, eps: Tensor, log_eta: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    inv_eta = torch.exp(-log_eta)
    new_prec = prec + R * inv_eta[..., None, None]
    new_prec = 0.5 * (new_prec + new_prec.transpose(-1, -2))
    new_h = h + r * inv_eta[..., None]
    L, info = precision_to_chol(new_prec)
    mean = (L @ (L.transpose(-1, -2) @ new_h.unsqueeze(-1))).squeeze(-1)
    kl = gaussian_kl(mean, L, old.means, old.chol)
    finite = torch.isfinite(kl) & torch.isfinite(mean).all(-1) & torch.isfinite(L).all(-1).all(-1)
    # numerical guard: the new covariance L L^T must itself factorise (rules out near-singular steps)
    cov_info = torch.linalg.cholesky_ex(torch.where(finite[..., None, None], L @ L.transpose(-1, -2), prec))[1]
    feasible = (info == 0) & (cov_info == 0) & finite & (kl <= eps)
    return mean, L, kl, feasible


def trust_region_update(
    gmm: GMM,
    R: Tensor,
    r: Tensor,
    eps: Tensor,
    bisection_steps: int = 30,
    max_log_eta: float = 35.0,
    search: Literal["newton", "bisection"] = "newton",
    newton_steps: int = 12,
) -> TrustRegionResult:
    """Update every component within its KL bound ``eps [B, K]``; infeasible ones stay unchanged.

    ``search="newton"`` finds log η from the closed-form KL (:mod:`.eta_search`) and builds the one
    candidate from the same eigendecomposition (one Cholesky factorisation per component); components
    where that candidate fails (round-off at the boundary of feasibility) are redone by the bisection.
    ``search="bisection"`` is the original bisection on log η
    (``bisection_steps`` candidates per component).
    """
    if search not in ("newton", "bisection"):
        raise ValueError(f"search must be 'newton' or 'bisection', got {search!r}")
    R = torch.nan_to_num(R, nan=torch.inf)  # a NaN estimate must make every candidate infeasible
    r = torch.nan_to_num(r, nan=torch.inf)
    if search == "bisection":
        return _bisection(gmm, R, r, eps, bisection_steps, max_log_eta)
    problem = eta_problem(gmm.chol, R, r, gmm.means)
    log_eta, full_ok, hi_ok = newton_log_eta(problem, eps, max_log_eta, newton_steps)
    mean, L, kl, ok = closed_form_candidate(problem, gmm.means, log_eta)
    ok = ok & (kl <= eps)
    accepted = ok & (full_ok | hi_ok)
    redo = problem.valid & (full_ok | hi_ok) & ~ok
    if bool(redo.any()):  # round-off at the boundary of feasibility: these components take the bisection
        ref = _bisection(gmm, R, r, eps, bisection_steps, max_log_eta)
        return _result(gmm, torch.where(redo[..., None], ref.means, mean),
                       torch.where(redo[..., None, None], ref.chol, L), torch.where(redo, ref.accepted, accepted),
                       torch.where(redo, ref.log_eta, log_eta), torch.where(redo, ref.kl, kl))
    return _result(gmm, mean, L, accepted, log_eta, kl)


def _result(gmm: GMM, mean: Tensor, L: Tensor, accepted: Tensor, log_eta: Tensor, kl: Tensor) -> TrustRegionResult:
    return TrustRegionResult(
        means=torch.where(accepted[..., None], mean, gmm.means),
        chol=torch.where(accepted[..., None, None], L, gmm.chol),
        accepted=accepted,
        log_eta=torch.where(accepted, log_eta, torch.full_like(log_eta, torch.inf)),
        kl=torch.where(accepted, kl, torch.zeros_like(kl)),
    )


def _bisection(gmm: GMM, R: Tensor, r: Tensor, eps: Tensor, bisection_steps: int,
               max_log_eta: float) -> TrustRegionResult:
    """The original search: η = 1 if feasible, else bisection on log η in [0, max_log_eta]."""
    prec = gmm.precisions()
    prec = 0.5 * (prec + prec.transpose(-1, -2))
    h = (prec @ gmm.means.unsqueeze(-1)).squeeze(-1)
    zeros = torch.zeros_like(eps)
    _, _, _, full_ok = _candidate(prec, h, R, r, gmm, eps, zeros)
    hi = torch.full_like(eps, max_log_eta)
    _, _, _, hi_ok = _candidate(prec, h, R, r, gmm, eps, hi)
    lo = zeros.clone()
    for _ in range(bisection_steps):
        mid = 0.5 * (lo + hi)
        _, _, _, ok = _candidate(prec, h, R, r, gmm, eps, mid)
        hi = torch.where(ok, mid, hi)
        lo = torch.where(ok, lo, mid)
    log_eta = torch.where(full_ok, zeros, hi)
    mean, L, kl, ok = _candidate(prec, h, R, r, gmm, eps, log_eta)
    # a result that comes back with ok & ~(full_ok | hi_ok) is impossible: hi only moves to feasible points
    return _result(gmm, mean, L, ok & (full_ok | hi_ok), log_eta, kl)
