r"""Batched Gaussian mixture algebra (docs/spec.md §6), float64 throughout.

A batch of ``B`` mixtures, each with ``K`` full-covariance components in ``d`` dimensions:

.. math::

    q_b(z) = \sum_{k=1}^K w_{bk}\, \mathcal N(z;\ \mu_{bk},\ \Sigma_{bk}),
    \qquad \Sigma_{bk} = L_{bk} L_{bk}^\top ,

stored as ``log_weights [B, K]``, ``means [B, K, d]`` and ``chol [B, K, d, d]``, the lower Cholesky
factor of the **covariance** (not of the precision). The precision is :math:`\Lambda = \Sigma^{-1}`,
applied through two triangular solves, never formed explicitly except in the natural-parameter update.

All functions accept points ``z`` with any number of leading sample dimensions: ``z [..., B, d]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = [
    "GMM",
    "GMMTable",
    "component_log_prob",
    "gaussian_kl",
    "log_prob",
    "log_prob_and_grad",
    "mixture_moments",
    "mixture_terms",
    "precision_times_diff",
    "precision_to_chol",
    "responsibilities",
    "sample",
    "sample_components",
]

DTYPE = torch.float64


@dataclass
class GMM:
    """A batch of mixtures: ``log_weights [B, K]``, ``means [B, K, d]``, ``chol [B, K, d, d]`` (covariance)."""

    log_weights: Tensor
    means: Tensor
    chol: Tensor
    _chol_inv: Tensor | None = field(default=None, repr=False, compare=False)

    @property
    def chol_inv(self) -> Tensor:
        """:math:`L^{-1}` ``[B, K, d, d]`` (lower triangular), computed once per GMM object.

        Whitening many points with one small inverse and a batched matmul is far faster on CPU than a
        triangular solve per point; for d = 8 and the condition numbers SEMTRUX keeps (PD-checked) the
        accuracy in float64 is ample.
        """
        if self._chol_inv is None:
            eye = torch.eye(self.dim, dtype=self.chol.dtype).expand_as(self.chol)
            self._chol_inv = torch.linalg.solve_triangular(self.chol, eye, upper=False)
        return self._chol_inv

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_components(self) -> int:
        return self.means.shape[1]

    @property
    def dim(self) -> int:
        return self.means.shape[2]

    def clone(self) -> GMM:
        """Deep copy of the three parameter tensors."""
        return GMM(self.log_weights.clone(), self.means.clone(), self.chol.clone())

    def covariances(self) -> Tensor:
        """:math:`\\Sigma = L L^\\top`, shape ``[B, K, d, d]``."""
        return self.chol @ self.chol.transpose(-1, -2)

    def precisions(self) -> Tensor:
        """:math:`\\Lambda = \\Sigma^{-1}`, shape ``[B, K, d, d]`` (via ``cholesky_inverse``)."""
        return torch.cholesky_inverse(self.chol)


def _per_component_matvec(M: Tensor, x: Tensor) -> Tensor:
    """``M [B, K, d, d]`` times every ``x [..., B, K, d]``, as one batched matmul per component."""
    B, K, d = x.shape[-3:]
    lead = x.shape[:-3]
    xs = x.reshape(-1, B, K, d).permute(1, 2, 0, 3)  # [B, K, n, d]
    return (xs @ M.transpose(-1, -2)).permute(2, 0, 1, 3).reshape(*lead, B, K, d)


def _whiten(gmm: GMM, z: Tensor) -> tuple[Tensor, Tensor]:
    """Return ``diff = z - mu [..., B, K, d]`` and ``y = L^{-1} diff``."""
    diff = z.unsqueeze(-2) - gmm.means  # [..., B, K, d]
    return diff, _per_component_matvec(gmm.chol_inv, diff)


def _log_det(chol: Tensor) -> Tensor:
    """:math:`\\log|\\Sigma| = 2 \\sum_i \\log L_{ii}`."""
    return 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)


def component_log_prob(gmm: GMM, z: Tensor) -> Tensor:
    r""":math:`\log \mathcal N(z; \mu_k, \Sigma_k)` for every component: ``z [..., B, d] -> [..., B, K]``."""
    _, y = _whiten(gmm, z)
    d = gmm.dim
    return -0.5 * (y * y).sum(-1) - 0.5 * _log_det(gmm.chol) - 0.5 * d * math.log(2 * math.pi)


def log_prob(gmm: GMM, z: Tensor) -> Tensor:
    r""":math:`\log q(z) = \operatorname{logsumexp}_k [\log w_k + \log\mathcal N_k(z)]`, ``[..., B]``."""
    return torch.logsumexp(gmm.log_weights + component_log_prob(gmm, z), dim=-1)


def responsibilities(gmm: GMM, z: Tensor) -> Tensor:
    r""":math:`r_k(z) = w_k \mathcal N_k(z) / q(z)`, shape ``[..., B, K]`` (sums to one over K)."""
    return torch.softmax(gmm.log_weights + component_log_prob(gmm, z), dim=-1)


def mixture_terms(gmm: GMM, z: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    r"""Everything SEMTRUX needs at points ``z [..., B, d]`` in one pass.

    Returns ``(log_q [..., B], grad_log_q [..., B, d], comp_log_prob [..., B, K], prec_diff [..., B, K, d])``
    with :math:`\text{prec\_diff}_k = \Lambda_k (z - \mu_k)` and
    :math:`\nabla_z \log q(z) = \sum_k r_k(z)\, \Lambda_k (\mu_k - z)`.
    """
    d = gmm.dim
    _, y = _whiten(gmm, z)
    comp = -0.5 * (y * y).sum(-1) - 0.5 * _log_det(gmm.chol) - 0.5 * d * math.log(2 * math.pi)
    joint = gmm.log_weights + comp
    log_q = torch.logsumexp(joint, dim=-1)
    resp = torch.softmax(joint, dim=-1)
    prec_diff = _per_component_matvec(gmm.chol_inv.transpose(-1, -2), y)  # L^{-T} L^{-1} (z - mu)
    grad = -(resp.unsqueeze(-1) * prec_diff).sum(-2)
    return log_q, grad, comp, prec_diff


def log_prob_and_grad(gmm: GMM, z: Tensor) -> tuple[Tensor, Tensor]:
    r"""Mixture log-density and its closed-form gradient :math:`\sum_k r_k(z)\Lambda_k(\mu_k - z)`.

    Returns ``(log_q [..., B], grad [..., B, d])``.
    """
    log_q, grad, _, _ = mixture_terms(gmm, z)
    return log_q, grad


def precision_times_diff(gmm: GMM, z: Tensor) -> Tensor:
    r""":math:`\Lambda_k (z - \mu_k)` for every component, ``z [..., B, d] -> [..., B, K, d]``."""
    _, y = _whiten(gmm, z)
    return _per_component_matvec(gmm.chol_inv.transpose(-1, -2), y)


def sample_components(gmm: GMM, eps: Tensor) -> Tensor:
    r"""Per-component samples :math:`z = \mu_k + L_k \epsilon`: ``eps [B, K, N, d] -> [B, K, N, d]``."""
    return gmm.means.unsqueeze(-2) + eps @ gmm.chol.transpose(-1, -2)  # one [N, d] x [d, d] product per component


def sample(gmm: GMM, num_samples: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Ancestral sampling: labels ``k ~ Cat(w)``, then ``z ~ N_k``. Returns ``(z [n, B, d], labels [n, B])``."""
    B, K, d = gmm.means.shape
    probs = gmm.log_weights.exp()
    labels = torch.multinomial(probs, num_samples, replacement=True, generator=generator).T  # [n, B]
    eps = torch.randn(num_samples, B, d, dtype=gmm.means.dtype, generator=generator)
    rows = torch.arange(B).expand(num_samples, B)
    z = gmm.means[rows, labels] + (gmm.chol[rows, labels] @ eps.unsqueeze(-1)).squeeze(-1)
    return z, labels


def gaussian_kl(mean_p: Tensor, chol_p: Tensor, mean_q: Tensor, chol_q: Tensor) -> Tensor:
    r""":math:`\mathrm{KL}(\mathcal N_p \,\|\, \mathcal N_q)` between batches of Gaussians (Cholesky of covariances).

    .. math::

        \tfrac12\big[\operatorname{tr}(\Sigma_q^{-1}\Sigma_p) + (\mu_q-\mu_p)^\top\Sigma_q^{-1}(\mu_q-\mu_p)
        - d + \log|\Sigma_q| - \log|\Sigma_p|\big]
    """
    d = mean_p.shape[-1]
    M = torch.linalg.solve_triangular(chol_q, chol_p, upper=False)
    m = torch.linalg.solve_triangular(chol_q, (mean_q - mean_p).unsqueeze(-1), upper=False).squeeze(-1)
    return 0.5 * ((M * M).sum((-1, -2)) + (m * m).sum(-1) - d + _log_det(chol_q) - _log_det(chol_p))


def precision_to_chol(precision: Tensor) -> tuple[Tensor, Tensor]:
    r"""Lower Cholesky factor of :math:`\Sigma = \Lambda^{-1}` without inverting :math:`\Lambda` densely.

    With the exchange matrix :math:`J`, :math:`J\Lambda J = U U^\top` gives
    :math:`L = J U^{-\top} J` (lower triangular, :math:`L L^\top = \Lambda^{-1}`).
    Returns ``(L, info)`` where ``info != 0`` marks a precision that is not positive definite
    (from ``torch.linalg.cholesky_ex``); rows with ``info != 0`` hold garbage and must be masked.
    """
    flipped = precision.flip(-1, -2)
    U, info = torch.linalg.cholesky_ex(flipped)
    eye = torch.eye(precision.shape[-1], dtype=precision.dtype).expand_as(precision)
    ok = (info == 0)[..., None, None]
    U = torch.where(ok, U, eye)  # keep the solve well defined on infeasible rows
    L = torch.linalg.solve_triangular(U, eye, upper=False).transpose(-1, -2).flip(-1, -2)
    return L, info


def mixture_moments(gmm: GMM) -> tuple[Tensor, Tensor]:
    r"""Mixture mean :math:`\bar\mu = \sum_k w_k\mu_k` and covariance.

    .. math:: \bar\Sigma = \sum_k w_k(\Sigma_k + \mu_k\mu_k^\top) - \bar\mu\bar\mu^\top
    """
    w = gmm.log_weights.exp()
    mean = (w.unsqueeze(-1) * gmm.means).sum(-2)
    second = gmm.covariances() + gmm.means.unsqueeze(-1) * gmm.means.unsqueeze(-2)
    cov = (w[..., None, None] * second).sum(-3) - mean.unsqueeze(-1) * mean.unsqueeze(-2)
    return mean, cov


class GMMTable:
    """Mixtures for many tasks (``num_tasks`` rows) plus per-component SEMTRUX state.

    Rows are gathered into a :class:`GMM` batch by task ids and scattered back after an update.
    Per-task state: ``stepsize [N, K]`` (KL bound ε), ``last_reward [N, K]`` (NaN = none yet) and
    ``step [N]`` (iteration counter that keys the per-task random stream).
    """

    def __init__(self, num_tasks: int, num_components: int, dim: int) -> None:
        if num_tasks < 1 or num_components < 1 or dim < 1:
            raise ValueError(f"GMMTable needs positive sizes, got {num_tasks=}, {num_components=}, {dim=}")
        N, K, d = num_tasks, num_components, dim
        self.log_weights = torch.full((N, K), -math.log(K), dtype=DTYPE)
        self.means = torch.zeros(N, K, d, dtype=DTYPE)
        self.chol = torch.eye(d, dtype=DTYPE).expand(N, K, d, d).clone()
        self.stepsize = torch.full((N, K), 0.01, dtype=DTYPE)
        self.last_reward = torch.full((N, K), float("nan"), dtype=DTYPE)
        self.step = torch.zeros(N, dtype=torch.long)

    FIELDS = ("log_weights", "means", "chol", "stepsize", "last_reward", "step")

    @property
    def num_tasks(self) -> int:
        return self.means.shape[0]

    def check_ids(self, task_ids: Tensor) -> Tensor:
        """Validate ``task_ids``: a 1-D integer tensor of distinct ids in ``[0, num_tasks)``."""
        if not isinstance(task_ids, Tensor):
            raise TypeError(f"task_ids must be a LongTensor [B], got {type(task_ids).__name__}")
        if task_ids.dtype not in (torch.int64, torch.int32):
            raise TypeError(f"task_ids must be an integer tensor, got dtype {task_ids.dtype}")
        if task_ids.dim() != 1 or task_ids.numel() == 0:
            raise ValueError(f"task_ids must be a non-empty 1-D tensor [B], got shape {tuple(task_ids.shape)}")
        task_ids = task_ids.long()
        lo, hi = int(task_ids.min()), int(task_ids.max())
        if lo < 0 or hi >= self.num_tasks:
            raise IndexError(f"task_ids must lie in [0, {self.num_tasks}), got range [{lo}, {hi}]")
        if torch.unique(task_ids).numel() != task_ids.numel():
            raise ValueError("task_ids must be distinct (a scatter of duplicate rows would be ambiguous)")
        return task_ids

    def gather(self, task_ids: Tensor) -> GMM:
        ids = self.check_ids(task_ids)
        return GMM(self.log_weights[ids].clone(), self.means[ids].clone(), self.chol[ids].clone())

    def scatter(self, task_ids: Tensor, gmm: GMM) -> None:
        ids = self.check_ids(task_ids)
        self.log_weights[ids] = gmm.log_weights.to(DTYPE)
        self.means[ids] = gmm.means.to(DTYPE)
        self.chol[ids] = gmm.chol.to(DTYPE)

    def as_gmm(self) -> GMM:
        return GMM(self.log_weights, self.means, self.chol)
