"""Observation terms of the LTS-GNS model (SPEC §5): Gaussian mesh context and Chamfer point-cloud context.

* Mesh context: ``log N(y_c | ŷ(t_c; z), σ² I)`` summed over context times, mesh nodes and DOFs.
* Point-cloud context: ``-½ · Σ_c Chamfer(ŷ(t_c; z), P_c) / σ²`` with the two-way Chamfer distance
  ``Chamfer(A, B) = mean_{a∈A} min_{b∈B} |a-b|² + mean_{b∈B} min_{a∈A} |a-b|²``; padded cloud points are
  masked out; a cloud with no real point contributes 0 (it carries no information), never NaN.
"""

from __future__ import annotations

import math

import torch


def gaussian_log_likelihood(pred: torch.Tensor, target: torch.Tensor, sigma: float) -> torch.Tensor:
    """``Σ log N(target | pred, σ²)`` over the last three dims ``[C, N, D]`` -> ``[...]`` (SPEC §5)."""
    r = (pred - target) / sigma
    const = -math.log(sigma) - 0.5 * math.log(2 * math.pi)
    return (-0.5 * r.square() + const).sum(dim=(-1, -2, -3))


def chamfer_distance(pred: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Two-way mean squared nearest-neighbour distance (SPEC §5).

    Args:
        pred: ``[..., P1, D]`` predicted surface points.
        cloud: ``[..., P2, D]`` observed points (leading dims broadcast against ``pred``).
        mask: ``[..., P2]`` bool, True for real (non-padding) cloud points; default all real.

    Returns:
        ``[...]``; 0 where a cloud has no real point.
    """
    d2 = (pred.unsqueeze(-2) - cloud.unsqueeze(-3)).square().sum(-1)  # [..., P1, P2]
    if mask is None:
        mask = torch.ones(cloud.shape[:-1], dtype=torch.bool, device=cloud.device)
    m = mask.unsqueeze(-2)  # [..., 1, P2]
    big = torch.finfo(d2.dtype).max
    count = mask.sum(-1)  # [...]
    has_points = count > 0
    zero = torch.zeros((), dtype=d2.dtype, device=d2.device)
    pred_to_cloud = torch.where(m, d2, big).amin(-1)  # [..., P1]
    pred_to_cloud = torch.where(has_points.unsqueeze(-1), pred_to_cloud, zero)
    term1 = pred_to_cloud.mean(-1)
    cloud_to_pred = d2.amin(-2)  # [..., P2]
    term2 = (cloud_to_pred * mask).sum(-1) / count.clamp_min(1)
    return term1 + torch.where(has_points, term2, zero)


def chamfer_log_factor(
    pred: torch.Tensor, clouds: torch.Tensor, mask: torch.Tensor | None, sigma: float
) -> torch.Tensor:
    """``-½ Σ_c Chamfer(pred_c, cloud_c) / σ²``: pred ``[..., C, P1, D]``, clouds ``[B?, C, P2, D]`` -> ``[...]``."""
    return -0.5 * chamfer_distance(pred, clouds, mask).sum(-1) / sigma**2
