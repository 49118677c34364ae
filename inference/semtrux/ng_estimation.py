r"""Steps 2–3 of SEMTRUX: δ with the mixture q and Stein natural-gradient estimates (docs/spec.md §6).

.. math::

    \delta(z) = \log\tilde p(z) - \log q(z), \qquad
    \nabla\delta = \nabla\log\tilde p - \sum_k r_k(z)\,\Lambda_k(\mu_k - z).

Per component k, self-normalised importance weights against the background density,
:math:`w_{ik} \propto \mathcal N_k(z_i) / q_{bg}(z_i)`, give (Stein's lemma,
:math:`\mathbb E_{\mathcal N_k}[\nabla^2\delta] = \mathbb E[\nabla\delta\,(z-\mu_k)^\top]\Lambda_k`)

.. math::

    \hat g_k = \sum_i w_{ik}\nabla\delta_i, \qquad
    \hat H_k = \operatorname{sym}\Big(\sum_i w_{ik}\,\nabla\delta_i\,\big(\Lambda_k(z_i-\mu_k)\big)^\top\Big),
    \qquad R_k = -\hat H_k,\quad r_k = R_k\mu_k + \hat g_k,

so that :math:`\delta(z) \approx \text{const} - \tfrac12 z^\top R_k z + r_k^\top z` near component k.
The reward of component k is :math:`\mathbb E_{\mathcal N_k}[\delta] \approx \sum_i w_{ik}\delta_i`.
Samples whose target value or gradient is not finite get weight zero (``nonfinite`` "warn"/"raise"),
or count with a penalty ("penalize", see :func:`stein_estimate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..gmm import GMM
from .penalty import PenaltySamples
from .sample_selection import SampleSet

__all__ = ["NGEstimate", "stein_estimate"]


@dataclass
class NGEstimate:
    """Quadratic reward model per component: ``R [B, K, d, d]``, ``r [B, K, d]``, ``reward [B, K]``."""

    R: Tensor
    r: Tensor
    reward: Tensor
    delta: Tensor  # [S, B]
    ess: Tensor  # [B, K] effective sample size of the importance weights


def _component_terms(gmm: GMM, z: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`~inference.gmm.mixture_terms` for ``z [S, B, d]`` in the component-major layout the estimates
    contract over: ``log_q [B, S]``, ``grad_log_q [B, S, d]``, ``comp_log_prob [B, K, S]``,
    ``prec_diff [B, K, S, d]`` (one batched matmul per component, no transposed copies)."""
    d = gmm.dim
    diff = z.transpose(0, 1).unsqueeze(1) - gmm.means.unsqueeze(2)  # [B, K, S, d]
    y = diff @ gmm.chol_inv.transpose(-1, -2)  # rows L^{-1}(z - mu)
    log_det = 2.0 * torch.log(torch.diagonal(gmm.chol, dim1=-2, dim2=-1)).sum(-1)  # [B, K]
    comp = -0.5 * (y * y).sum(-1) - 0.5 * log_det.unsqueeze(-1) - 0.5 * d * math.log(2 * math.pi)
    joint = gmm.log_weights.unsqueeze(-1) + comp
    log_q = torch.logsumexp(joint, dim=1)
    resp = torch.softmax(joint, dim=1)
    prec_diff = y @ gmm.chol_inv  # rows L^{-T} L^{-1} (z - mu)
    grad_q = -(resp.unsqueeze(-1) * prec_diff).sum(1)
    return log_q, grad_q, comp, prec_diff


def _weighted_outer(w: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """``sum_s w[b,k,s] a[b,(k,)s,d] b[b,k,s,e] -> [B, K, d, e]`` as one batched matmul over (b, k)."""
    wa = w.unsqueeze(-1) * (a if a.dim() == 4 else a.unsqueeze(1))  # [B, K, S, d]
    return wa.transpose(-1, -2) @ b


def stein_estimate(
    gmm: GMM, samples: SampleSet, penalty: float | None = None, penalty_samples: PenaltySamples | None = None
) -> NGEstimate:
    r"""Stein estimates of the natural gradient for every (task, component), no loop over tasks.

    ``penalty=None`` drops samples whose target value or gradient is not finite. With a ``penalty``
    P > 0 (``nonfinite="penalize"``) a sample with a non-finite target value counts as
    :math:`\log\tilde p = (\text{smooth part}) - P`: the smooth part is estimated from every sample
    with a finite gradient, and the penalty term :math:`c(z) = -P\,[\log\tilde p(z)\ \text{not finite}]`,
    which has no gradient, by the zero-order Stein identities
    :math:`\mathbb E[\nabla c] = \mathbb E[\Lambda(z-\mu)\,(c-\bar c)]` and
    :math:`\mathbb E[\nabla^2 c] = \mathbb E[\Lambda(z-\mu)(z-\mu)^\top\Lambda\,(c-\bar c)]`,
    so the components move out of a forbidden region instead of ignoring it. The penalty terms are
    estimated over ``penalty_samples`` (:class:`~.penalty.PenaltySamples`, e.g. the fresh samples and those
    of past iterations, see :mod:`.penalty`) when given, else over ``samples``.
    """
    log_q, grad_q, comp, lam_diff = _component_terms(gmm, samples.z)  # [B,S], [B,S,d], [B,K,S], [B,K,S,d]
    log_p = samples.log_p.T
    delta = log_p - log_q
    grad_delta = samples.grad_p.transpose(0, 1) - grad_q
    valid = samples.valid.T if samples.valid is not None else torch.ones_like(delta, dtype=torch.bool)
    finite_value = torch.isfinite(delta) & valid
    finite_grad = torch.isfinite(grad_delta).all(-1) & valid
    finite = finite_value & finite_grad  # [B, S]
    if samples.log_bg is None:  # fresh samples only: the background is the uniform mixture of the components
        log_bg = torch.logsumexp(comp, dim=1) - math.log(gmm.num_components)
    else:
        log_bg = samples.log_bg.T
    log_iw = comp - log_bg.unsqueeze(1)  # [B, K, S]

    def weights(mask: Tensor) -> Tensor:  # self-normalised over samples; NaN if a task has no such sample
        return torch.softmax(torch.where(mask.unsqueeze(1), log_iw, torch.full_like(log_iw, -torch.inf)), dim=-1)

    grad_mask = finite if penalty is None else finite_grad
    w = weights(grad_mask)
    grad_delta = torch.where(grad_mask.unsqueeze(-1), grad_delta, torch.zeros_like(grad_delta))
    g = w @ grad_delta  # [B, K, d]
    H = _weighted_outer(w, grad_delta, lam_diff)
    w_value = w if penalty is None else weights(finite)
    delta = torch.where(finite, delta, torch.zeros_like(delta))
    reward = (w_value @ delta.unsqueeze(-1)).squeeze(-1)
    if penalty is not None:
        if penalty_samples is None:
            w_all, lam_c, bad = weights(valid), lam_diff, valid & ~torch.isfinite(log_p)
        else:
            _, _, comp_c, lam_c = _component_terms(gmm, penalty_samples.z)
            w_all = torch.softmax(comp_c - penalty_samples.log_bg.T.unsqueeze(1), dim=-1)
            bad = penalty_samples.forbidden.T
        c = torch.where(bad, -float(penalty), 0.0).to(delta.dtype)  # [B, S']
        c_bar = (w_all @ c.unsqueeze(-1)).squeeze(-1)  # [B, K]
        wc = w_all * (c.unsqueeze(1) - c_bar.unsqueeze(-1))  # [B, K, S']
        g = g + (wc.unsqueeze(-2) @ lam_c).squeeze(-2)
        H = H + _weighted_outer(wc, lam_c, lam_c)
        # a task without a single feasible sample has only the penalty to go on
        reward = torch.where(torch.isfinite(reward), reward, torch.zeros_like(reward)) + c_bar
        g = torch.where(torch.isfinite(g), g, torch.zeros_like(g))
        H = torch.where(torch.isfinite(H), H, torch.zeros_like(H))
    H = 0.5 * (H + H.transpose(-1, -2))
    R = -H
    r = (R @ gmm.means.unsqueeze(-1)).squeeze(-1) + g
    ess = 1.0 / (w * w).sum(-1)
    return NGEstimate(R=R, r=r, reward=reward, delta=delta.T, ess=ess)
