r"""Closed-form KL of the trust-region candidate as a function of η, and a Newton search on log η (docs/spec.md §6).

For a component :math:`\mathcal N(\mu, \Sigma)`, :math:`\Sigma = LL^\top`, and the quadratic reward model
``R, r`` (gradient part :math:`g = r - R\mu`), the candidate of :mod:`.component_update` is
:math:`\Lambda'(\eta) = \Lambda + R/\eta`, :math:`h'(\eta) = \Lambda\mu + r/\eta`. One symmetric
eigendecomposition per component,

.. math::

    L^\top R L = V \operatorname{diag}(\lambda) V^\top, \qquad c = V^\top L^\top g,

diagonalises every candidate at once: :math:`\Sigma'(\eta) = LV\operatorname{diag}(\eta/(\eta+\lambda))V^\top L^\top`,
:math:`\mu'(\eta) - \mu = LV\,(c/(\eta+\lambda))`, it is positive definite iff :math:`\eta+\lambda_i>0`, and

.. math::

    \mathrm{KL}(\eta) = \mathrm{KL}(\mathcal N'_\eta\,\|\,\mathcal N)
      = \tfrac12\sum_i\Big[x_i - 1 - \log x_i + \frac{c_i^2}{(\eta+\lambda_i)^2}\Big],
      \qquad x_i = \frac{\eta}{\eta+\lambda_i},

    \frac{d\,\mathrm{KL}}{d\eta} = -\tfrac12\sum_i\Big[\frac{\lambda_i^2}{\eta(\eta+\lambda_i)^2}
      + \frac{2c_i^2}{(\eta+\lambda_i)^3}\Big] \le 0 .

So KL is decreasing in η on the positive-definite domain and ``KL(η) = ε`` has one root. It is found by
Newton's method on :math:`u = \log\eta` for :math:`\phi(u) = \log\mathrm{KL}(e^u) - \log\varepsilon`
(nearly linear in u: KL ~ η⁻² for large η), safeguarded by a bracket that falls back to bisection
whenever a Newton step leaves it. Each evaluation is O(d) per component instead of the Cholesky
factorisations, triangular solves and KL of a full candidate.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["EtaProblem", "closed_form_candidate", "closed_form_kl", "eta_problem", "newton_log_eta"]


@dataclass
class EtaProblem:
    """Eigen-data per component ``[B, K, d]``: ``lam`` (eigenvalues of LᵀRL) and ``c`` (Vᵀ Lᵀ g)."""

    lam: Tensor
    c: Tensor
    valid: Tensor  # [B, K] the estimate was finite
    LV: Tensor  # [B, K, d, d] L V: the candidate is mu + LV (c / (eta + lam)), cov LV diag(eta / (eta + lam)) (LV)^T

    def __post_init__(self) -> None:  # per-problem constants of every KL evaluation
        self.lam_min = self.lam.min(-1).values  # [B, K]: positive definite iff eta > -lam_min
        self.lam2 = self.lam * self.lam
        self.c2 = self.c * self.c


def eta_problem(chol: Tensor, R: Tensor, r: Tensor, means: Tensor) -> EtaProblem:
    """Eigendecomposition of ``LᵀRL`` and the rotated gradient for every component (one ``eigh`` call)."""
    valid = torch.isfinite(R).all(-1).all(-1) & torch.isfinite(r).all(-1)
    Rv = torch.where(valid[..., None, None], R, torch.zeros_like(R))
    rv = torch.where(valid[..., None], r, torch.zeros_like(r))
    g = rv - (Rv @ means.unsqueeze(-1)).squeeze(-1)
    Lt = chol.transpose(-1, -2)
    M = Lt @ Rv @ chol
    M = 0.5 * (M + M.transpose(-1, -2))
    lam, V = torch.linalg.eigh(M)
    c = (V.transpose(-1, -2) @ (Lt @ g.unsqueeze(-1))).squeeze(-1)
    ok = valid & torch.isfinite(lam).all(-1) & torch.isfinite(c).all(-1)
    return EtaProblem(lam, c, ok, chol @ V)


def closed_form_candidate(p: EtaProblem, means: Tensor, log_eta: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The candidate at ``log_eta [B, K]`` from the eigen-data: ``(mean, chol, kl, ok)``.

    One Cholesky factorisation of :math:`\\Sigma' = LV\\operatorname{diag}(x)(LV)^\top` per component
    (instead of factorising the precision, inverting it and factorising the covariance again); ``ok``
    means positive definite (closed form and the factorisation agree), finite and ``kl`` is the closed-form
    KL. Rows that are not ``ok`` hold garbage and must be masked.
    """
    eta = torch.exp(log_eta).unsqueeze(-1)
    t = eta + p.lam
    pd = (t > 0).all(-1)
    t = torch.where(t > 0, t, torch.ones_like(t))
    mean = means + (p.LV @ (p.c / t).unsqueeze(-1)).squeeze(-1)
    half = p.LV * torch.sqrt(eta / t).unsqueeze(-2)
    cov = half @ half.transpose(-1, -2)
    L, info = torch.linalg.cholesky_ex(cov)
    kl, _ = closed_form_kl(p, log_eta)
    ok = pd & p.valid & (info == 0) & torch.isfinite(mean).all(-1) & torch.isfinite(L).all(-1).all(-1)
    # the same numerical guard as the bisection's: L Lᵀ must factorise again (rules out near-singular steps)
    eye = torch.eye(L.shape[-1], dtype=L.dtype)
    ok = ok & (torch.linalg.cholesky_ex(torch.where(ok[..., None, None], L @ L.transpose(-1, -2), eye))[1] == 0)
    return mean, L, kl, ok


def closed_form_kl(p: EtaProblem, log_eta: Tensor) -> tuple[Tensor, Tensor]:
    r"""``(KL, dKL/dlog η)`` at ``log_eta [..., B, K]``; ``+inf`` where the candidate is not positive definite.

    With :math:`s_i = 1/(\eta+\lambda_i)` and :math:`x_i = \eta s_i`:
    :math:`\mathrm{KL} = \tfrac12\sum_i [x_i - 1 - \log x_i + c_i^2 s_i^2]` and
    :math:`d\mathrm{KL}/d\log\eta = -\tfrac12\sum_i s_i^2(\lambda_i^2 + 2 c_i^2 x_i)` (the module formula times η).
    """
    eta = torch.exp(log_eta)
    pd = eta > -p.lam_min
    eta = eta.unsqueeze(-1)
    inv = 1.0 / torch.where(pd.unsqueeze(-1), eta + p.lam, torch.ones_like(p.lam))
    x = eta * inv
    inv2 = inv * inv
    kl = 0.5 * (x - torch.log(x) + p.c2 * inv2).sum(-1) - 0.5 * p.lam.shape[-1]
    dkl = -0.5 * (inv2 * (p.lam2 + 2.0 * p.c2 * x)).sum(-1)
    return torch.where(pd, kl, torch.inf), torch.where(pd, dkl, 0.0)


def newton_log_eta(
    p: EtaProblem, eps: Tensor, max_log_eta: float, iters: int = 12, nudge: float = 1e-9
) -> tuple[Tensor, Tensor, Tensor]:
    """Smallest ``log η ∈ [0, max_log_eta]`` with ``KL(η) <= ε``, to about ``nudge`` on the feasible side.

    Returns ``(log_eta, full_ok, hi_ok)`` ``[B, K]``: ``full_ok`` — η = 1 is feasible (log η = 0 is
    returned); ``hi_ok`` — η_max is feasible (otherwise no step is; ``log_eta`` is then ``max_log_eta``).
    """
    target = torch.log(eps)
    zeros = torch.zeros_like(eps)
    hi = torch.full_like(eps, max_log_eta)
    kl0, kl_hi = closed_form_kl(p, torch.stack([zeros, hi]))[0]  # both ends in one evaluation
    full_ok = p.valid & (torch.log(kl0) <= target)
    hi_ok = p.valid & (torch.log(kl_hi) <= target)
    # bracket [lo, hi] with phi(lo) > 0 (or not PD) and phi(hi) <= 0; start at η = 1 or just above the
    # positive-definiteness boundary η = -λ_min
    lo = zeros.clone()
    lam_min = p.lam_min
    boundary = torch.log(torch.clamp(-lam_min, min=1.0))
    # start from the large-η asymptote KL ≈ (Σλ²/4 + Σc²/2) / η², clipped to the PD domain and the bracket
    asym = 0.5 * torch.log((0.25 * p.lam2.sum(-1) + 0.5 * p.c2.sum(-1)) / eps)
    start = torch.clamp(torch.nan_to_num(asym, nan=0.0, posinf=max_log_eta, neginf=0.0), min=0.0)
    start = torch.where(lam_min < -1.0, torch.maximum(start, boundary + 1e-3), start)
    u = torch.minimum(start, hi)
    for _ in range(iters):
        kl, dkl = closed_form_kl(p, u)
        phi = torch.log(kl) - target
        feasible = phi <= 0
        hi = torch.where(feasible, torch.minimum(hi, u), hi)
        lo = torch.where(feasible, lo, torch.maximum(lo, u))
        slope = dkl / kl  # d log KL / d log η (< 0)
        nxt = u - phi / slope
        inside = torch.isfinite(nxt) & (nxt >= lo) & (nxt <= hi)
        done = (phi.abs() < 1e-10) | ~torch.isfinite(phi) & (hi - lo < 1e-12)
        u = torch.where(done, u, torch.where(inside, nxt, 0.5 * (lo + hi)))
        if bool((done | full_ok | ~hi_ok).all()):
            break
    # Newton converges from below: step past the root to the feasible side, away from round-off at KL = ε
    u = u + nudge * torch.clamp(u.abs(), min=1.0)
    kl, _ = closed_form_kl(p, u)
    u = torch.where(torch.log(kl) <= target, u, hi + nudge * torch.clamp(hi.abs(), min=1.0))
    u = torch.clamp(u, max=max_log_eta)
    log_eta = torch.where(full_ok, zeros, torch.where(hi_ok, u, torch.full_like(u, max_log_eta)))
    return log_eta, full_ok, hi_ok
