r"""Step 1 of SEMTRUX: sample selection (docs/spec.md §6).

Every iteration draws :math:`N_c` fresh samples from each component, :math:`z = \mu_k + L_k\epsilon`,
with :math:`\epsilon` from the per-task counter-based stream (:mod:`inference.rng`), so a task's samples
do not depend on its batch. Optionally the samples of the previous ``m`` iterations are reused; all
samples are then importance-weighted against the **background** density, the count-weighted mixture of
every Gaussian that generated a sample in the buffer:

.. math::

    q_{bg}(z) = \sum_{g,k} \frac{n_{gk}}{\sum n} \,\mathcal N(z; \mu^{(g)}_k, \Sigma^{(g)}_k).

With fresh samples only and equal counts this is :math:`\frac1K\sum_k \mathcal N_k`. The buffer of a task
row (:class:`SampleHistory`) is part of the guide's state, so ``update(num_iters=1)`` in a loop reuses
samples exactly like one ``update(num_iters=n)`` call.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..gmm import GMM, log_prob, sample_components
from ..rng import task_normal

__all__ = ["SAMPLE_STREAM", "SampleBuffer", "SampleHistory", "SampleSet", "draw_fresh"]

#: stream id of the per-task random stream used for SEMTRUX samples
SAMPLE_STREAM = 1


@dataclass
class SampleSet:
    """Samples shared by all components of a task: ``z [S, B, d]``, target values and background density.

    ``log_bg`` is ``None`` when only fresh samples are present: the background is then the uniform mixture
    of the current components, which :func:`~.ng_estimation.stein_estimate` computes from the component
    densities it needs anyway. ``valid [S, B]`` marks samples that exist (a reused generation a task has
    not produced yet does not); ``None`` means all do.
    """

    z: Tensor
    log_p: Tensor
    grad_p: Tensor
    log_bg: Tensor | None = None
    valid: Tensor | None = None


def draw_fresh(gmm: GMM, num_per_component: int, seed: int, task_ids: Tensor, steps: Tensor) -> Tensor:
    """``N_c`` samples from every component, flattened to ``z [K * N_c, B, d]`` (component-major)."""
    B, K, d = gmm.means.shape
    eps = task_normal(seed, task_ids, steps, SAMPLE_STREAM, (K, num_per_component, d)).to(gmm.means.dtype)
    z = sample_components(gmm, eps)  # [B, K, N, d]
    return z.reshape(B, K * num_per_component, d).transpose(0, 1)


@dataclass
class SampleHistory:
    """The previous ``m`` generations per task row, newest first (the guide keeps these per table row).

    ``means [B, m, K, d]``, ``chol [B, m, K, d, d]`` (the Gaussians that generated each generation),
    ``z [B, m, S, d]``, ``log_p [B, m, S]``, ``grad_p [B, m, S, d]`` and ``count [B]``, the number of
    generations a row actually holds (≤ m; slots ``j >= count`` are empty).
    """

    means: Tensor
    chol: Tensor
    z: Tensor
    log_p: Tensor
    grad_p: Tensor
    count: Tensor

    FIELDS = ("means", "chol", "z", "log_p", "grad_p", "count")

    @classmethod
    def empty(cls, batch: int, reuse: int, num_components: int, num_samples: int, dim: int) -> SampleHistory:
        B, m, K, S, d = batch, reuse, num_components, num_samples, dim
        f = torch.float64
        return cls(torch.zeros(B, m, K, d, dtype=f), torch.eye(d, dtype=f).expand(B, m, K, d, d).clone(),
                   torch.zeros(B, m, S, d, dtype=f), torch.zeros(B, m, S, dtype=f), torch.zeros(B, m, S, d, dtype=f),
                   torch.zeros(B, dtype=torch.long))

    @property
    def reuse(self) -> int:
        return self.means.shape[1]


class SampleBuffer:
    """Fresh samples plus the last ``reuse`` generations (per task row), with the Gaussians behind them.

    Start it from a :class:`SampleHistory` (e.g. the guide's stored rows) to reuse samples across
    ``update`` calls; :attr:`history` is the state to store back.
    """

    def __init__(self, reuse: int = 0, history: SampleHistory | None = None) -> None:
        if history is not None and history.reuse != reuse:
            raise ValueError(f"history holds {history.reuse} generations but reuse={reuse}")
        self.reuse = reuse
        self.history = history

    def add(self, gmm: GMM, z: Tensor, log_p: Tensor, grad_p: Tensor) -> SampleSet:
        """Store a generation and return every buffered sample (with its background log-density)."""
        if self.reuse == 0:
            return SampleSet(z=z, log_p=log_p, grad_p=grad_p)
        S, B, d = z.shape
        K = gmm.num_components
        h = self.history
        if h is None:
            h = self.history = SampleHistory.empty(B, self.reuse, K, S, d)
        m = self.reuse
        slot_ok = torch.arange(m).unsqueeze(0) < h.count.unsqueeze(1)  # [B, m]
        means = torch.cat([gmm.means.unsqueeze(1), h.means], dim=1).reshape(B, (1 + m) * K, d)
        chol = torch.cat([gmm.chol.unsqueeze(1), h.chol], dim=1).reshape(B, (1 + m) * K, d, d)
        comp_ok = torch.cat([torch.ones(B, 1, dtype=torch.bool), slot_ok], dim=1)  # [B, 1 + m]
        n_ok = comp_ok.sum(1, keepdim=True).to(means.dtype)
        log_w = torch.where(comp_ok, -torch.log(n_ok * K), torch.full_like(n_ok, -torch.inf))
        bg = GMM(log_w.repeat_interleave(K, dim=1), means, chol)
        z_all = torch.cat([z, h.z.permute(1, 2, 0, 3).reshape(m * S, B, d)], dim=0)  # slot-major
        valid = torch.cat([torch.ones(S, B, dtype=torch.bool), slot_ok.T.repeat_interleave(S, dim=0)], dim=0)
        out = SampleSet(
            z=z_all,
            log_p=torch.cat([log_p, h.log_p.permute(1, 2, 0).reshape(m * S, B)], dim=0),
            grad_p=torch.cat([grad_p, h.grad_p.permute(1, 2, 0, 3).reshape(m * S, B, d)], dim=0),
            log_bg=log_prob(bg, z_all),
            valid=valid,
        )
        # shift: the fresh generation becomes slot 0
        self.history = SampleHistory(
            means=torch.cat([gmm.means.unsqueeze(1), h.means[:, : m - 1]], dim=1),
            chol=torch.cat([gmm.chol.unsqueeze(1), h.chol[:, : m - 1]], dim=1),
            z=torch.cat([z.transpose(0, 1).unsqueeze(1), h.z[:, : m - 1]], dim=1),
            log_p=torch.cat([log_p.T.unsqueeze(1), h.log_p[:, : m - 1]], dim=1),
            grad_p=torch.cat([grad_p.transpose(0, 1).unsqueeze(1), h.grad_p[:, : m - 1]], dim=1),
            count=torch.clamp(h.count + 1, max=m),
        )
        return out
