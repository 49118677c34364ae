r"""The memory of the forbidden-region penalty of ``nonfinite="penalize"``.

A forbidden region (``log p̃ = -inf``) enters SEMTRUX only through the zero-order Stein terms of the
penalty :math:`c(z) = -P\,[z\ \text{forbidden}]` (:func:`~.ng_estimation.stein_estimate`). Near the
optimum a component leaves a small mass :math:`p` in the region, so among the :math:`n` fresh samples of
an iteration a forbidden one is rare (:math:`np \lesssim 1`): the push out of the region comes in rare,
large, trust-region-clipped steps, while the smooth part of :math:`\log\tilde p` pulls back every
iteration. From fresh samples alone the mixture therefore settles where :math:`p \approx 1/n`, well above
the best mixture's leak (on a half-normal, K = 2, N_c = 40, P = 20: about 0.9 % against 0.29 %; with
a memory of 8 iterations 0.47 %).

This module keeps the last ``m`` generations of samples of the run with whether each was forbidden and
the Gaussians that drew them, so that the penalty terms are importance-weighted over :math:`(1+m)\,n`
samples against their background, the uniform mixture of every Gaussian that drew one,

.. math::

    q_{bg}(z) = \frac{1}{(1+m)K} \sum_{g=0}^{m} \sum_k \mathcal N(z;\ \mu^{(g)}_k, \Sigma^{(g)}_k),
    \qquad w_{ik} \propto \mathcal N_k(z_i) / q_{bg}(z_i),

which is the same estimator as the sample reuse of :mod:`.sample_selection` applied to the penalty only:
the smooth part keeps the fresh samples. Only the indicator is stored (no target value or gradient).
The memory lives within one :func:`~.algorithm.run_semtrux` call and costs nothing while no stored
sample is forbidden.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..gmm import GMM, log_prob

__all__ = ["PenaltyMemory", "PenaltySamples"]


@dataclass
class PenaltySamples:
    """Samples for the penalty terms: ``z [S', B, d]``, ``forbidden [S', B]`` (bool) and ``log_bg [S', B]``."""

    z: Tensor
    forbidden: Tensor
    log_bg: Tensor


class PenaltyMemory:
    """Fresh samples plus the last ``generations`` generations, with their forbidden flags."""

    def __init__(self, generations: int = 0) -> None:
        if generations < 0:
            raise ValueError(f"PenaltyMemory: generations must be >= 0, got {generations}")
        self.generations = generations
        self._store: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []  # newest first: means, chol, z, forbidden

    def add(self, gmm: GMM, z: Tensor, forbidden: Tensor) -> PenaltySamples | None:
        """Store the fresh generation ``z [S, B, d]`` drawn from ``gmm``; the samples for the penalty terms,
        or None when none of them is forbidden (the terms are then zero)."""
        if self._store and self._store[0][2].shape[1:] != z.shape[1:]:
            raise ValueError("PenaltyMemory: the batch changed within one run")
        self._store.insert(0, (gmm.means, gmm.chol, z, forbidden))
        del self._store[self.generations + 1:]
        if not any(bool(f.any()) for *_, f in self._store):
            return None
        if len(self._store) == 1:  # fresh samples only: the background is the uniform mixture of the components
            zs = z
            log_bg = log_prob(GMM(torch.full_like(gmm.log_weights, -math.log(gmm.num_components)), gmm.means,
                                  gmm.chol), z)
        else:
            means = torch.cat([m for m, *_ in self._store], dim=1)
            chol = torch.cat([c for _, c, *_ in self._store], dim=1)
            n = means.shape[1]
            bg = GMM(torch.full(means.shape[:2], -math.log(n), dtype=means.dtype), means, chol)
            zs = torch.cat([s for *_, s, _ in self._store], dim=0)
            log_bg = log_prob(bg, zs)
        return PenaltySamples(zs, torch.cat([f for *_, f in self._store], dim=0), log_bg)
