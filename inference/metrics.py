r"""Posterior accuracy of samples against a reference (exact moments and/or reference samples).

All errors are measured in the reference posterior's whitened coordinates :math:`u = W(z-\mu)`,
:math:`W = \operatorname{chol}(\Sigma)^{-1}`, so they are scale-free and comparable across very peaked
and broad posteriors, and averaged over tasks:

* ``mean_err``  :math:`\|W(\hat\mu-\mu)\|_2` (in posterior standard deviations),
* ``cov_err``   :math:`\|W\hat\Sigma W^\top - I\|_F/\sqrt d`,
* ``moment_err`` their sum (the benchmark's threshold metric),
* ``swd``       sliced 2-Wasserstein distance between the whitened sample sets (random unit directions,
  sorted projections; sensitive to missing modes that moments can hide).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = ["posterior_accuracy", "sample_moments", "sliced_wasserstein"]


def sample_moments(samples: Tensor) -> tuple[Tensor, Tensor]:
    """Mean ``[B, d]`` and covariance ``[B, d, d]`` of samples ``[n, B, d]``."""
    x = samples.double()
    mean = x.mean(0)
    c = x - mean
    return mean, torch.einsum("nbi,nbj->bij", c, c) / (x.shape[0] - 1)


def sliced_wasserstein(x: Tensor, y: Tensor, num_projections: int = 64, seed: int = 0) -> Tensor:
    """Per-task sliced W2 between ``x [n, B, d]`` and ``y [m, B, d]`` (the larger set is subsampled)."""
    n = min(x.shape[0], y.shape[0])
    x, y = x[:n].double(), y[:n].double()
    g = torch.Generator().manual_seed(seed)
    dirs = torch.randn(num_projections, x.shape[-1], dtype=torch.float64, generator=g)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    # sorted projections [B, P, n]; numpy's sort along a contiguous last axis is much faster than torch.sort on the CPU
    # on CPU here (no gradient is needed)
    px = np.sort(torch.einsum("nbd,pd->bpn", x, dirs).detach().cpu().numpy(), axis=-1)
    py = np.sort(torch.einsum("nbd,pd->bpn", y, dirs).detach().cpu().numpy(), axis=-1)
    return torch.from_numpy(((px - py) ** 2).mean(axis=(1, 2))).sqrt()


def posterior_accuracy(
    samples: Tensor,
    ref_mean: Tensor,
    ref_cov: Tensor,
    ref_samples: Tensor | None = None,
    num_projections: int = 64,
    seed: int = 0,
) -> dict[str, float]:
    """Accuracy of ``samples [n, B, d]`` against the reference (see the module docstring)."""
    d = ref_mean.shape[-1]
    if not torch.isfinite(samples).all():
        return {"mean_err": math.inf, "cov_err": math.inf, "moment_err": math.inf, "swd": math.inf}
    L = torch.linalg.cholesky(ref_cov.double())
    eye = torch.eye(d, dtype=torch.float64).expand_as(L)
    W = torch.linalg.solve_triangular(L, eye, upper=False)
    mean, cov = sample_moments(samples)
    dm = (W @ (mean - ref_mean.double()).unsqueeze(-1)).squeeze(-1).norm(dim=-1)
    dc = torch.linalg.matrix_norm(W @ cov @ W.transpose(-1, -2) - eye) / math.sqrt(d)
    out = {"mean_err": float(dm.mean()), "cov_err": float(dc.mean()), "moment_err": float((dm + dc).mean())}
    if ref_samples is not None:
        ux = torch.einsum("bij,nbj->nbi", W, samples.double() - ref_mean)
        uy = torch.einsum("bij,nbj->nbi", W, ref_samples.double() - ref_mean)
        out["swd"] = float(sliced_wasserstein(ux, uy, num_projections, seed).mean())
    return out
