r"""Steps 2–3 of SEMTRUX: δ with the mixture q and Stein natural-gradient estimates (SPEC §6).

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
Samples whose target value or gradient is not finite get weight zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..gmm import GMM, mixture_terms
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


def stein_estimate(gmm: GMM, samples: SampleSet) -> NGEstimate:
    """Stein estimates of the natural gradient for every (task, component), no loop over tasks."""
    log_q, grad_q, comp, lam_diff = mixture_terms(gmm, samples.z)  # [S,B], [S,B,d], [S,B,K], [S,B,K,d]
    delta = samples.log_p - log_q
    grad_delta = samples.grad_p - grad_q
    finite = torch.isfinite(delta) & torch.isfinite(grad_delta).all(-1)  # [S, B]
    delta = torch.where(finite, delta, torch.zeros_like(delta))
    grad_delta = torch.where(finite.unsqueeze(-1), grad_delta, torch.zeros_like(grad_delta))
    log_iw = comp - samples.log_bg.unsqueeze(-1)  # [S, B, K]
    log_iw = torch.where(finite.unsqueeze(-1), log_iw, torch.full_like(log_iw, -torch.inf))
    w = torch.softmax(log_iw, dim=0)  # self-normalised over samples; NaN if a task has no finite sample
    g = torch.einsum("sbk,sbd->bkd", w, grad_delta)
    H = torch.einsum("sbk,sbd,sbke->bkde", w, grad_delta, lam_diff)
    H = 0.5 * (H + H.transpose(-1, -2))
    R = -H
    r = (R @ gmm.means.unsqueeze(-1)).squeeze(-1) + g
    reward = torch.einsum("sbk,sb->bk", w, delta)
    ess = 1.0 / (w * w).sum(0)
    return NGEstimate(R=R, r=r, reward=reward, delta=delta, ess=ess)
