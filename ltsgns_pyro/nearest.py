"""Exact nearest neighbours between predicted surface points and point clouds, both ways (SPEC §5, Chamfer).

The Chamfer term needs, for every sample of z and every context frame, the nearest cloud point of each
predicted surface point and the nearest predicted point of each cloud point. Both come from **one** squared
distance matrix per (sample, frame), computed by direct differences coordinate by coordinate (the same
arithmetic as ``(a - b).square().sum(-1)``; no ``|a|² + |b|² − 2a·b`` cancellation) in blocks of rows sized to
stay in a core's cache, in the working dtype; the clouds are shared by all samples (never copied per sample)
and the ``[..., P1, P2]`` matrix of all samples is never materialised. Everything runs without gradient;
:func:`ltsgns_pyro.likelihood.chamfer_distance` recomputes the distances at these indices with gradient.
"""

from __future__ import annotations

import math

import torch

BLOCK_ELEMENTS = 1 << 18  # distance-matrix entries per block (1 MiB in float32: fits a core's L2 cache)


def _row_map(shape: torch.Size, lead: torch.Size) -> torch.Tensor:
    """Flat row of a tensor with leading ``shape`` for every position of the broadcast ``lead`` -> ``[prod(lead)]``."""
    n = math.prod(shape)
    rows = torch.arange(n).reshape(shape) if n else torch.zeros(shape, dtype=torch.long)
    return rows.expand(lead).reshape(-1)


def nearest_both_ways(
    pred: torch.Tensor,
    cloud: torch.Tensor,
    mask: torch.Tensor | None = None,
    block_elements: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest-neighbour indices of ``pred [..., P1, D]`` against ``cloud [..., P2, D]`` (leading dims broadcast).

    Args:
        pred: predicted points.
        cloud: observed points, real where ``mask [..., P2]`` (cloud's leading shape; default all real).
        block_elements: distance entries per block of rows (default :data:`BLOCK_ELEMENTS`).

    Returns:
        ``idx_pc [*lead, P1]``: the nearest real cloud point of every predicted point (0 for a cloud without a
        real point) and ``idx_cp [*lead, P2]``: the nearest predicted point of every cloud point (padded cloud
        points included), ``lead`` the broadcast leading shape; the first index on exact ties, like ``min``;
        and ``d2_cp [*lead, P2]``, the squared distance of every cloud point to its nearest predicted point.
    """
    lead = torch.broadcast_shapes(pred.shape[:-2], cloud.shape[:-2])
    P1, D = pred.shape[-2:]
    P2 = cloud.shape[-2]
    n = math.prod(lead)
    idx_pc = torch.zeros(n, P1, dtype=torch.long, device=pred.device)
    idx_cp = torch.zeros(n, P2, dtype=torch.long, device=pred.device)
    d2_cp = torch.zeros(n, P2, dtype=pred.dtype, device=pred.device)
    if n == 0 or P1 == 0 or P2 == 0:
        return idx_pc.reshape(*lead, P1), idx_cp.reshape(*lead, P2), d2_cp.reshape(*lead, P2)
    with torch.no_grad():
        # coordinate planes [D, rows, P]: each block reads contiguous rows of one coordinate
        pp = pred.detach().reshape(-1, P1, D).permute(2, 0, 1).contiguous()
        cc = cloud.detach().reshape(-1, P2, D).to(pp.dtype).permute(2, 0, 1).contiguous()
        rows_p = _row_map(pred.shape[:-2], lead).to(pred.device)
        rows_c = _row_map(cloud.shape[:-2], lead).to(pred.device)
        real = None
        if mask is not None:
            real = mask.to(torch.bool).expand(*cloud.shape[:-1]).reshape(-1, P2)
        step = max(1, (block_elements or BLOCK_ELEMENTS) // (P1 * P2))
        for i in range(0, n, step):
            rp, rc = rows_p[i : i + step], rows_c[i : i + step]
            d2 = None
            for k in range(D):
                diff = pp[k, rp].unsqueeze(-1) - cc[k, rc].unsqueeze(-2)  # [rows, P1, P2]
                diff.square_()
                d2 = diff if d2 is None else d2.add_(diff)
            d2_cp[i : i + step], idx_cp[i : i + step] = d2.min(-2)
            if real is not None:
                d2.masked_fill_(~real[rc].unsqueeze(-2), torch.inf)
            idx_pc[i : i + step] = d2.min(-1).indices
        if real is not None:
            idx_pc.masked_fill_(~real.any(-1)[rows_c].unsqueeze(-1), 0)
    return idx_pc.reshape(*lead, P1), idx_cp.reshape(*lead, P2), d2_cp.reshape(*lead, P2)
