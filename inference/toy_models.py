r"""Small Pyro models with known posteriors, for tests, the benchmark and the README example.

* :func:`make_linear_gaussian` — :math:`z_b\sim\mathcal N(0,I_d)`, :math:`y_b\sim\mathcal N(A_b z_b,\sigma^2 I_m)`,
  posterior :math:`\Lambda_b = I + A_b^\top A_b/\sigma^2`, :math:`\mu_b = \Lambda_b^{-1}A_b^\top y_b/\sigma^2`,
  evidence :math:`y_b\sim\mathcal N(0, A_bA_b^\top+\sigma^2 I)`. A task with ``mask[b] = False`` has no
  context, so its posterior is the prior. ``spectrum`` prescribes the posterior precision eigenvalues
  (peaked / ill-conditioned cases).
* :func:`make_banana` — :math:`y^{b}_b\sim\mathcal N(z_{b2} + \beta z_{b1}^2, \sigma_b^2)` plus
  linear-Gaussian observations of :math:`z_{b,3:d}`: a curved (banana-shaped) unimodal posterior over
  :math:`(z_1, z_2)`, exact by a 1-D grid over :math:`z_1` (marginal
  :math:`p(z_1)\propto\mathcal N(z_1;0,1)\,\mathcal N(y^b; \beta z_1^2, 1+\sigma_b^2)`) and the Gaussian
  :math:`z_2\mid z_1`.
* :func:`make_bimodal` — :math:`y^{sq}_b\sim\mathcal N(z_{b1}^2, \sigma_{sq}^2)` plus linear-Gaussian
  observations of :math:`z_{b,2:d}`; the posterior factorises into a symmetric bimodal marginal of
  :math:`z_1` (computed on a grid) and a Gaussian over the rest.

Both models put the task plate at dim -1 and broadcast over leading sample dims of ``z``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import pyro
import pyro.distributions as dist
import pyro.poutine as poutine
import torch
from torch import Tensor

from .target import GradientTarget

__all__ = [
    "ToyProblem", "banana_density", "banana_model", "bimodal_density", "bimodal_model", "linear_gaussian_density",
    "linear_gaussian_model", "make_banana", "make_bimodal", "make_linear_gaussian",
]


def _apply(A: Tensor, z: Tensor) -> Tensor:
    """``A_b z_b`` for ``A [B, m, d]`` and ``z [..., B, d]`` -> ``[..., B, m]``.

    One batched product per task over all leading sample dims (``einsum``); ``A @ z.unsqueeze(-1)`` would
    broadcast ``A`` to ``[..., B, m, d]`` and cost about 20x more for S = 120 samples of 64 tasks.
    """
    return torch.einsum("bmd,...bd->...bm", A, z)


def linear_gaussian_model(A: Tensor, y: Tensor, sigma: float, mask: Tensor | None = None) -> Tensor:
    """``z ~ N(0, I)`` per task, ``y ~ N(A z, σ² I)`` (masked tasks have no likelihood)."""
    B, _, d = A.shape
    with pyro.plate("tasks", B, dim=-1):
        z = pyro.sample("z", dist.Normal(A.new_zeros(d), 1.0).to_event(1))
        mean = _apply(A, z)
        with poutine.mask(mask=mask if mask is not None else True):
            pyro.sample("y", dist.Normal(mean, sigma).to_event(1), obs=y)
    return z


def bimodal_model(y_sq: Tensor, A: Tensor, y_lin: Tensor, sigma_sq: float, sigma_lin: float) -> Tensor:
    """``z ~ N(0, I)``, ``y_sq ~ N(z_1², σ_sq²)``, ``y_lin ~ N(A z_{2:}, σ_lin² I)``."""
    B, _, d1 = A.shape
    with pyro.plate("tasks", B, dim=-1):
        z = pyro.sample("z", dist.Normal(A.new_zeros(d1 + 1), 1.0).to_event(1))
        pyro.sample("y_sq", dist.Normal(z[..., 0] ** 2, sigma_sq), obs=y_sq)
        mean = _apply(A, z[..., 1:])
        pyro.sample("y_lin", dist.Normal(mean, sigma_lin).to_event(1), obs=y_lin)
    return z


def banana_model(y_b: Tensor, A: Tensor, y_lin: Tensor, beta: float, sigma_b: float, sigma_lin: float) -> Tensor:
    """``z ~ N(0, I)``, ``y_b ~ N(z_2 + β z_1², σ_b²)``, ``y_lin ~ N(A z_{3:}, σ_lin² I)``."""
    B, _, d2 = A.shape
    with pyro.plate("tasks", B, dim=-1):
        z = pyro.sample("z", dist.Normal(A.new_zeros(d2 + 2), 1.0).to_event(1))
        pyro.sample("y_b", dist.Normal(z[..., 1] + beta * z[..., 0] ** 2, sigma_b), obs=y_b)
        mean = _apply(A, z[..., 2:])
        pyro.sample("y_lin", dist.Normal(mean, sigma_lin).to_event(1), obs=y_lin)
    return z


_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _normal_terms(resid: Tensor, sigma: float) -> Tensor:
    """``Σ log N(resid; 0, σ²)`` over the last dim (Pyro's ``Normal.log_prob``, constants included)."""
    return -0.5 * (resid * resid).sum(-1) / sigma**2 - resid.shape[-1] * (math.log(sigma) + _HALF_LOG_2PI)


def _prior_and_linear(z: Tensor, A: Tensor, y: Tensor, sigma: float) -> tuple[Tensor, Tensor, Tensor]:
    """Standard-normal prior over all of ``z [S, B, d]`` plus ``y ~ N(A z_{-m:}, σ²)`` over its last
    ``A.shape[-1]`` coordinates: ``(prior [S, B], linear log-likelihood [S, B], its gradient [S, B, m])``."""
    zl = z[..., z.shape[-1] - A.shape[-1]:]
    resid = y - _apply(A, zl)
    prior = -0.5 * (z * z).sum(-1) - z.shape[-1] * _HALF_LOG_2PI
    return prior, _normal_terms(resid, sigma), torch.einsum("bmd,...bm->...bd", A, resid) / sigma**2


def linear_gaussian_density(A: Tensor, y: Tensor, sigma: float,
                            mask: Tensor | None = None) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
    """``z [S, B, d] -> (log p̃, ∇ log p̃)`` of :func:`linear_gaussian_model`: ``∇ = -z + m_b A^T(y - Az)/σ²``."""
    m = (mask if mask is not None else torch.ones(A.shape[0], dtype=torch.bool)).to(A.dtype)

    def density(z: Tensor) -> tuple[Tensor, Tensor]:
        prior, lik, g = _prior_and_linear(z, A, y, sigma)
        return prior + m * lik, m[:, None] * g - z

    return density


def bimodal_density(y_sq: Tensor, A: Tensor, y_lin: Tensor, sigma_sq: float,
                    sigma_lin: float) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
    """``z -> (log p̃, ∇ log p̃)`` of :func:`bimodal_model` (∂/∂z_1 of the square term: 2 z_1 (y - z_1²)/σ²)."""

    def density(z: Tensor) -> tuple[Tensor, Tensor]:
        prior, lik, g = _prior_and_linear(z, A, y_lin, sigma_lin)
        r = y_sq - z[..., 0] ** 2
        sq = _normal_terms(r.unsqueeze(-1), sigma_sq)
        grad = torch.cat([(2.0 * z[..., 0] * r / sigma_sq**2).unsqueeze(-1), g], dim=-1) - z
        return prior + sq + lik, grad

    return density


def banana_density(y_b: Tensor, A: Tensor, y_lin: Tensor, beta: float, sigma_b: float,
                   sigma_lin: float) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
    """``z -> (log p̃, ∇ log p̃)`` of :func:`banana_model` (residual r = y - z_2 - β z_1²)."""

    def density(z: Tensor) -> tuple[Tensor, Tensor]:
        prior, lik, g = _prior_and_linear(z, A, y_lin, sigma_lin)
        r = y_b - z[..., 1] - beta * z[..., 0] ** 2
        ban = _normal_terms(r.unsqueeze(-1), sigma_b)
        dr = r / sigma_b**2
        grad = torch.cat([torch.stack([2.0 * beta * z[..., 0] * dr, dr], dim=-1), g], dim=-1) - z
        return prior + ban + lik, grad

    return density


@dataclass
class ToyProblem:
    """A model, its arguments and the exact posterior (moments, a sampler, log evidence if known)."""

    model: Callable[..., Tensor]
    args: tuple
    mean: Tensor  # [B, d] float64
    cov: Tensor  # [B, d, d] float64
    sampler: Callable[[int, int], Tensor] = field(repr=False)
    log_evidence: Tensor | None = None  # [B]
    density: Callable[[Tensor], tuple[Tensor, Tensor]] | None = field(default=None, repr=False)

    def target(self) -> GradientTarget:
        """The model's log p̃ and its closed-form gradient as a :class:`~inference.target.GradientTarget`
        (the same numbers as the Pyro model path, ``PyroModelTarget(model, args)``, to round-off)."""
        if self.density is None:
            raise ValueError("this ToyProblem has no closed-form density")
        dtype = next(a.dtype for a in self.args if isinstance(a, Tensor) and a.is_floating_point())
        return GradientTarget(self.density, dtype)

    def exact_samples(self, num_samples: int, seed: int = 0) -> Tensor:
        """``[n, B, d]`` float64 samples of the exact posterior."""
        return self.sampler(num_samples, seed)


def _gaussian_sampler(mean: Tensor, cov: Tensor) -> Callable[[int, int], Tensor]:
    L = torch.linalg.cholesky(cov)

    def sampler(n: int, seed: int) -> Tensor:
        g = torch.Generator().manual_seed(seed)
        eps = torch.randn(n, *mean.shape, dtype=torch.float64, generator=g)
        return mean + (L @ eps.unsqueeze(-1)).squeeze(-1)

    return sampler


def _gaussian_posterior(A: Tensor, y: Tensor, sigma: float, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    A, y = A.double(), y.double()
    m = mask.double()[:, None, None]
    d = A.shape[-1]
    prec = torch.eye(d, dtype=torch.float64) + m * (A.transpose(-1, -2) @ A) / sigma**2
    cov = torch.linalg.inv(prec)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    mean = (cov @ (m * A.transpose(-1, -2) @ y.unsqueeze(-1) / sigma**2)).squeeze(-1)
    marg = dist.MultivariateNormal(
        torch.zeros_like(y), A @ A.transpose(-1, -2) + sigma**2 * torch.eye(A.shape[1], dtype=torch.float64)
    )
    return mean, cov, marg.log_prob(y) * mask.double()


def make_linear_gaussian(
    num_tasks: int = 64,
    dim: int = 8,
    num_obs: int = 8,
    sigma: float = 0.5,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    spectrum: Tensor | None = None,
    mask: Tensor | None = None,
    rotate: bool = True,
) -> ToyProblem:
    """The linear-Gaussian problem; ``spectrum [d]`` (≥ 1) fixes the posterior precision eigenvalues.

    With a ``spectrum`` the eigenvectors are random rotations (``rotate=True``) or the axes (``False``,
    a diagonal posterior).
    """
    g = torch.Generator().manual_seed(seed)
    B, d = num_tasks, dim
    if spectrum is not None:
        Q, _ = torch.linalg.qr(torch.randn(B, d, d, dtype=torch.float64, generator=g))
        Q = Q if rotate else torch.eye(d, dtype=torch.float64).expand(B, d, d)
        A = torch.sqrt(spectrum.double().clamp(min=1.0) - 1.0)[:, None] * Q.transpose(-1, -2) * sigma
    else:
        A = torch.randn(B, num_obs, d, dtype=torch.float64, generator=g) / math.sqrt(d)
    z_true = torch.randn(B, d, dtype=torch.float64, generator=g)
    y = (A @ z_true.unsqueeze(-1)).squeeze(-1) + sigma * torch.randn(B, A.shape[1], dtype=torch.float64, generator=g)
    mask = torch.ones(B, dtype=torch.bool) if mask is None else mask
    mean, cov, log_ev = _gaussian_posterior(A, y, sigma, mask)
    args = (A.to(dtype), y.to(dtype), sigma, mask)
    return ToyProblem(linear_gaussian_model, args, mean, cov, _gaussian_sampler(mean, cov), log_ev,
                      linear_gaussian_density(*args))


def _linear_gaussian_rest(
    g: torch.Generator, B: int, d: int, sigma_lin: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The linear-Gaussian coordinates of the non-Gaussian problems: ``A [B, d, d]``, data ``y [B, d]`` and the
    exact posterior mean/covariance of those ``d`` coordinates (draws from ``g`` in a fixed order)."""
    A = torch.randn(B, d, d, dtype=torch.float64, generator=g) / math.sqrt(d)
    z_true = torch.randn(B, d, dtype=torch.float64, generator=g)
    y = (A @ z_true.unsqueeze(-1)).squeeze(-1) + sigma_lin * torch.randn(B, d, dtype=torch.float64, generator=g)
    mean, cov, _ = _gaussian_posterior(A, y, sigma_lin, torch.ones(B, dtype=torch.bool))
    return A, y, mean, cov


def _grid_draws(grid: Tensor, cdf: Tensor, n: int, gen: torch.Generator) -> Tensor:
    """``n`` draws per task ``[B, n]`` from a density tabulated on a uniform ``grid`` (its ``cdf [B, G]``):
    inverse CDF, then uniform jitter within the cell."""
    B = cdf.shape[0]
    u = torch.rand(B, n, dtype=torch.float64, generator=gen)
    idx = torch.searchsorted(cdf, u).clamp(max=grid.shape[0] - 1)
    jitter = (torch.rand(B, n, dtype=torch.float64, generator=gen) - 0.5) * (grid[1] - grid[0])
    return grid[idx] + jitter


def make_bimodal(
    num_tasks: int = 16,
    dim: int = 8,
    sigma_sq: float = 0.3,
    sigma_lin: float = 0.5,
    y_sq: float = 1.0,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    grid_size: int = 20001,
) -> ToyProblem:
    """Bimodal problem: ``z_1`` has two symmetric modes near ±sqrt(y_sq); the rest is linear-Gaussian."""
    g = torch.Generator().manual_seed(seed)
    B = num_tasks
    A, y_lin, mean_r, cov_r = _linear_gaussian_rest(g, B, dim - 1, sigma_lin)
    y1 = torch.full((B,), float(y_sq), dtype=torch.float64)
    grid = torch.linspace(-6, 6, grid_size, dtype=torch.float64)
    logp1 = -0.5 * grid**2 - 0.5 * ((y1[:, None] - grid**2) / sigma_sq) ** 2  # [B, G]
    p1 = torch.softmax(logp1, dim=-1)
    var1 = (p1 * grid**2).sum(-1)
    mean = torch.cat([torch.zeros(B, 1, dtype=torch.float64), mean_r], dim=-1)
    cov = torch.zeros(B, dim, dim, dtype=torch.float64)
    cov[:, 0, 0] = var1
    cov[:, 1:, 1:] = cov_r
    cdf = torch.cumsum(p1, dim=-1)
    rest = _gaussian_sampler(mean_r, cov_r)

    def sampler(n: int, seed: int) -> Tensor:
        gen = torch.Generator().manual_seed(seed)
        z1 = _grid_draws(grid, cdf, n, gen).T.unsqueeze(-1)  # [n, B, 1]
        return torch.cat([z1, rest(n, seed + 1)], dim=-1)

    args = (y1.to(dtype), A.to(dtype), y_lin.to(dtype), sigma_sq, sigma_lin)
    return ToyProblem(bimodal_model, args, mean, cov, sampler, None, bimodal_density(*args))


def make_banana(
    num_tasks: int = 16,
    dim: int = 8,
    beta: float = 1.0,
    sigma_b: float = 0.3,
    sigma_lin: float = 0.5,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    grid_size: int = 20001,
) -> ToyProblem:
    """Banana problem: ``y_b`` uniform in [-1, 0.3] (a unimodal crescent over (z_1, z_2)); the rest linear-Gaussian."""
    if dim < 3:
        raise ValueError(f"make_banana needs dim >= 3, got {dim}")
    g = torch.Generator().manual_seed(seed)
    B = num_tasks
    A, y_lin, mean_r, cov_r = _linear_gaussian_rest(g, B, dim - 2, sigma_lin)
    y_b = -1.0 + 1.3 * torch.rand(B, dtype=torch.float64, generator=g)
    grid = torch.linspace(-6, 6, grid_size, dtype=torch.float64)
    s2 = sigma_b**2
    logp1 = -0.5 * grid**2 - 0.5 * (y_b[:, None] - beta * grid**2) ** 2 / (1 + s2)  # [B, G]
    p1 = torch.softmax(logp1, dim=-1)
    var2 = s2 / (1 + s2)  # z_2 | z_1 ~ N((y_b - β z_1²) / (1 + σ²), σ² / (1 + σ²))
    m2 = (y_b[:, None] - beta * grid**2) / (1 + s2)  # [B, G]
    e1, e2 = (p1 * grid).sum(-1), (p1 * m2).sum(-1)
    v1 = (p1 * grid**2).sum(-1) - e1**2
    v2 = (p1 * m2**2).sum(-1) + var2 - e2**2
    c12 = (p1 * grid * m2).sum(-1) - e1 * e2
    mean = torch.cat([torch.stack([e1, e2], -1), mean_r], dim=-1)
    cov = torch.zeros(B, dim, dim, dtype=torch.float64)
    cov[:, 0, 0], cov[:, 1, 1], cov[:, 0, 1], cov[:, 1, 0] = v1, v2, c12, c12
    cov[:, 2:, 2:] = cov_r
    cdf = torch.cumsum(p1, dim=-1)
    rest = _gaussian_sampler(mean_r, cov_r)

    def sampler(n: int, seed: int) -> Tensor:
        gen = torch.Generator().manual_seed(seed)
        z1 = _grid_draws(grid, cdf, n, gen)  # [B, n]
        z2 = (y_b[:, None] - beta * z1**2) / (1 + s2) + math.sqrt(var2) * torch.randn(
            B, n, dtype=torch.float64, generator=gen)
        return torch.cat([torch.stack([z1, z2], -1).transpose(0, 1), rest(n, seed + 1)], dim=-1)

    args = (y_b.to(dtype), A.to(dtype), y_lin.to(dtype), beta, sigma_b, sigma_lin)
    return ToyProblem(banana_model, args, mean, cov, sampler, None, banana_density(*args))
