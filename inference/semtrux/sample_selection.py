r"""Step 1 of SEMTRUX: sample selection (SPEC §6).

Every iteration draws :math:`N_c` fresh samples from each component, :math:`z = \mu_k + L_k\epsilon`,
with :math:`\epsilon` from the per-task counter-based stream (:mod:`inference.rng`), so a task's samples
do not depend on its batch. Optionally the samples of the previous ``m`` iterations are reused; all
samples are then importance-weighted against the **background** density, the count-weighted mixture of
every Gaussian that generated a sample in the buffer:

.. math::

    q_{bg}(z) = \sum_{g,k} \frac{n_{gk}}{\sum n} \,\mathcal N(z; \mu^{(g)}_k, \Sigma^{(g)}_k).

With fresh samples only and equal counts this is :math:`\frac1K\sum_k \mathcal N_k`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..gmm import GMM, log_prob, sample_components
from ..rng import task_normal

__all__ = ["SAMPLE_STREAM", "SampleBuffer", "SampleSet", "draw_fresh"]

#: stream id of the per-task random stream used for SEMTRUX samples
SAMPLE_STREAM = 1


@dataclass
class SampleSet:
    """Samples shared by all components of a task: ``z [S, B, d]``, target values and background density."""

    z: Tensor
    log_p: Tensor
    grad_p: Tensor
    log_bg: Tensor


def draw_fresh(gmm: GMM, num_per_component: int, seed: int, task_ids: Tensor, steps: Tensor) -> Tensor:
    """``N_c`` samples from every component, flattened to ``z [K * N_c, B, d]`` (component-major)."""
    B, K, d = gmm.means.shape
    eps = task_normal(seed, task_ids, steps, SAMPLE_STREAM, (K, num_per_component, d)).to(gmm.means.dtype)
    z = sample_components(gmm, eps)  # [B, K, N, d]
    return z.reshape(B, K * num_per_component, d).transpose(0, 1)


class SampleBuffer:
    """The last ``1 + reuse`` generations of samples, with the Gaussians that generated them."""

    def __init__(self, reuse: int = 0) -> None:
        self.reuse = reuse
        self._gens: list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor]] = []

    def add(self, gmm: GMM, z: Tensor, log_p: Tensor, grad_p: Tensor) -> SampleSet:
        """Store a generation and return every buffered sample with its background log-density."""
        self._gens.append((gmm.means, gmm.chol, z, log_p, grad_p))
        self._gens = self._gens[-(1 + self.reuse) :]
        means = torch.cat([g[0] for g in self._gens], dim=1)
        chol = torch.cat([g[1] for g in self._gens], dim=1)
        n_comp = means.shape[1]
        bg = GMM(torch.full(means.shape[:2], -math.log(n_comp), dtype=means.dtype), means, chol)
        z_all = torch.cat([g[2] for g in self._gens], dim=0)
        return SampleSet(
            z=z_all,
            log_p=torch.cat([g[3] for g in self._gens], dim=0),
            grad_p=torch.cat([g[4] for g in self._gens], dim=0),
            log_bg=log_prob(bg, z_all),
        )
