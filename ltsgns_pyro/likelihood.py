"""Observation terms of the LTS-GNS model (docs/spec.md §5): Gaussian mesh context and Chamfer point-cloud context.

* Mesh context: ``log N(y_c | ŷ(t_c; z), σ² I)`` summed over context times, mesh nodes and DOFs.
* Point-cloud context: ``-½ · Σ_c Chamfer(ŷ(t_c; z), P_c) / σ²`` with the two-way Chamfer distance
  ``Chamfer(A, B) = mean_{a∈A} min_{b∈B} |a-b|² + mean_{b∈B} min_{a∈A} |a-b|²``; padded cloud points are
  masked out; a cloud with no real point contributes 0 (it carries no information), never NaN.
"""

from __future__ import annotations

import math

import torch
from torch.autograd import forward_ad

from ltsgns_pyro.nearest import chamfer_terms as nearest_chamfer_terms
from ltsgns_pyro.nearest import compiled_applies, nearest_both_ways, nearest_both_ways_sampled


def gaussian_log_likelihood(pred: torch.Tensor, target: torch.Tensor, sigma: float) -> torch.Tensor:
    """``Σ log N(target | pred, σ²)`` over the last three dims ``[C, N, D]`` -> ``[...]`` (docs/spec.md §5)."""
    r = (pred - target) / sigma
    const = -math.log(sigma) - 0.5 * math.log(2 * math.pi)
    return (-0.5 * r.square() + const).sum(dim=(-1, -2, -3))


def _differentiated(pred: torch.Tensor) -> bool:
    """Whether derivatives of ``pred`` are being taken: reverse mode (``requires_grad``) or a forward-mode tangent."""
    return pred.requires_grad or forward_ad.unpack_dual(pred).tangent is not None


def _gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``points [..., P, D]`` (broadcast to idx's leading shape) at ``idx [..., Q]`` -> ``[..., Q, D]``."""
    src = points.expand(*idx.shape[:-1], *points.shape[-2:])
    return torch.gather(src, -2, idx.unsqueeze(-1).expand(*idx.shape, points.shape[-1]))


def _nearest(
    pred: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Both-way nearest indices (``ltsgns_pyro.nearest``): the compiled exhaustive search on the CPU (one
    path whatever the samples' spread: for concentrated samples it costs about what the candidate search does,
    far less than the dense torch search); elsewhere the sample-mean
    candidate search when ``pred`` is ``[S, *L, P1, D]`` with S > 1 samples sharing ``cloud [*L, P2, D]``, else
    the blocked dense search."""
    lead = cloud.shape[:-2]
    if not compiled_applies(pred) and pred.dim() == cloud.dim() + 1 and pred.shape[0] > 1 and pred.shape[1:-2] == lead:
        S, P1, D, P2 = pred.shape[0], pred.shape[-2], pred.shape[-1], cloud.shape[-2]
        m = None if mask is None else mask.expand(*lead, P2).reshape(-1, P2)
        out = nearest_both_ways_sampled(pred.reshape(S, -1, P1, D), cloud.reshape(-1, P2, D), m)
        return tuple(t.reshape(S, *lead, t.shape[-1]) for t in out)  # type: ignore[return-value]
    return nearest_both_ways(pred, cloud, mask)


def chamfer_distance(pred: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Two-way mean squared nearest-neighbour distance (docs/spec.md §5).

    The nearest neighbours are found exactly and without gradient (``ltsgns_pyro.nearest``: on the CPU one
    compiled pass for both directions; elsewhere candidates around the sample mean with a triangle-inequality
    certificate, or one blocked distance matrix for both directions); the squared distances to them are then
    recomputed with gradient, which is exactly the gradient of the ``min`` (away from ties).

    Args:
        pred: ``[..., P1, D]`` predicted surface points.
        cloud: ``[..., P2, D]`` observed points (leading dims broadcast against ``pred``).
        mask: ``[..., P2]`` bool, True for real (non-padding) cloud points; default all real.

    Returns:
        ``[...]``; 0 where a cloud has no real point.
    """
    if mask is not None and bool(mask.all()):
        mask = None
    idx_pc, idx_cp, d2_cp = _nearest(pred, cloud, mask)
    if compiled_applies(pred) and cloud.shape[-2] and pred.shape[-2]:
        pred_to_cloud, cloud_to_pred = _compiled_terms(pred, cloud, mask, idx_pc, idx_cp, d2_cp)
    else:
        pred_to_cloud = (pred - _gather(cloud, idx_pc)).square().sum(-1)  # [*lead, P1]
        cloud_to_pred = _cloud_to_pred(pred, cloud, idx_cp, d2_cp, mask)  # [*lead]: sum over the real points
    if mask is None:
        return pred_to_cloud.mean(-1) + cloud_to_pred / cloud.shape[-2]
    count = mask.sum(-1)
    has_points = count > 0
    zero = torch.zeros((), dtype=pred_to_cloud.dtype, device=pred.device)
    term1 = torch.where(has_points, pred_to_cloud.mean(-1), zero)
    return term1 + cloud_to_pred / count.clamp_min(1)


def _cloud_to_pred(
    pred: torch.Tensor, cloud: torch.Tensor, idx: torch.Tensor, d2: torch.Tensor, mask: torch.Tensor | None
) -> torch.Tensor:
    """``Σ_q |c_q − p_idx(q)|²`` over the real cloud points, with the gradient with respect to ``pred``.

    The value is the sum of the search's squared distances ``d2`` (no graph over the ``P2`` cloud points);
    the gradient comes from ``δ = pred − pred.detach()`` (zero in value): per predicted point ``j``,
    ``n_j |δ_j|² − 2 δ_j · U_j`` with ``n_j`` its real cloud points and ``U_j = Σ_{q→j} (c_q − p_j)``, which is
    ``Σ_{q→j} |c_q − p_j − δ_j|²`` minus its value, so first and second derivatives are those of the
    recomputed distances.
    """
    real = None if mask is None else mask.to(torch.bool).expand(d2.shape)
    zero = torch.zeros((), dtype=d2.dtype, device=d2.device)
    value = (d2 if real is None else torch.where(real, d2, zero)).sum(-1)
    if not _differentiated(pred):
        return value
    with torch.no_grad():
        p = pred.detach().expand(*idx.shape[:-1], *pred.shape[-2:])
        u = cloud.to(pred.dtype) - _gather(p, idx)  # [*lead, P2, D]
        ones = torch.ones_like(d2) if real is None else real.to(d2.dtype)
        if real is not None:
            u = torch.where(real.unsqueeze(-1), u, zero)
        n = torch.zeros(p.shape[:-1], dtype=pred.dtype, device=pred.device).scatter_add_(-1, idx, ones)
        U = torch.zeros_like(p).scatter_add_(-2, idx.unsqueeze(-1).expand(u.shape), u)
    delta = pred - pred.detach()
    return value + (n * delta.square().sum(-1) - 2 * (delta * U).sum(-1)).sum(-1)


def _compiled_terms(
    pred: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None, idx_pc: torch.Tensor, idx_cp: torch.Tensor,
    d2_cp: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The two terms of :func:`chamfer_distance` from :func:`~ltsgns_pyro.nearest.chamfer_terms` (one compiled
    pass for ``v = p − c_idx``, ``n`` and ``U``): the same values, and through ``δ = pred − pred.detach()`` the
    same first and second derivatives, as the gather / scatter form (:func:`_cloud_to_pred`), with
    ``|p_j − c_idx(j)|² = |v_j + δ_j|²``."""
    v, n, U = nearest_chamfer_terms(pred, cloud, mask, idx_pc, idx_cp)
    real = None if mask is None else mask.to(torch.bool).expand(d2_cp.shape)
    zero = torch.zeros((), dtype=d2_cp.dtype, device=d2_cp.device)
    value = (d2_cp if real is None else torch.where(real, d2_cp, zero)).sum(-1)
    if not _differentiated(pred):
        return v.square().sum(-1), value
    delta = pred - pred.detach()
    pred_to_cloud = (v + delta).square().sum(-1)
    return pred_to_cloud, value + (n * delta.square().sum(-1) - 2 * (delta * U).sum(-1)).sum(-1)


def chamfer_log_factor(
    pred: torch.Tensor, clouds: torch.Tensor, mask: torch.Tensor | None, sigma: float
) -> torch.Tensor:
    """``-½ Σ_c Chamfer(pred_c, cloud_c) / σ²``: pred ``[..., C, P1, D]``, clouds ``[B?, C, P2, D]`` -> ``[...]``."""
    return -0.5 * chamfer_distance(pred, clouds, mask).sum(-1) / sigma**2


def warm_up(dtype: torch.dtype = torch.float32, dim: int = 2) -> None:
    """Load the compiled search and Chamfer passes (numba) for ``dtype`` points, so that a first timed point-cloud
    evaluation does not include it; a no-op where they do not apply. Changes no state."""
    pred = torch.zeros(1, 3, dim, dtype=dtype, requires_grad=True)
    if compiled_applies(pred):
        for n in (2, 5):  # both loop orders of the search (the longer axis inner)
            chamfer_distance(pred, torch.ones(1, n, dim, dtype=dtype)).sum().backward()
