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


CHUNK_ELEMENTS = 1 << 23  # distance-matrix entries per chunk of the nearest-neighbour search


def _pad_front(x: torch.Tensor, k: int) -> torch.Tensor:
    return x.reshape((1,) * (k - x.dim()) + tuple(x.shape))


def nearest_indices(
    pred: torch.Tensor,
    cloud: torch.Tensor,
    mask: torch.Tensor | None = None,
    chunk_elements: int = CHUNK_ELEMENTS,
    want_pc: bool = True,
) -> tuple[torch.Tensor | None, torch.Tensor]:
    """Nearest-neighbour indices both ways, without gradient, in chunks of the leading dim.

    Squared distances come from one batched matmul, ``|a|² + |b|² − 2 a·b``, never from a ``[..., P1, P2, D]``
    difference tensor; the cloud is broadcast (never copied) against the leading sample dims of ``pred``.

    Returns:
        ``idx_pc [*lead, P1]`` (nearest real cloud point of every predicted point) and
        ``idx_cp [*lead, P2]`` (nearest predicted point of every cloud point), ``lead`` the broadcast leading shape;
        ``idx_pc`` is None when ``want_pc`` is False.
    """
    lead = torch.broadcast_shapes(pred.shape[:-2], cloud.shape[:-2])
    k = len(lead) + 2
    with torch.no_grad():
        p, c = _pad_front(pred.detach(), k), _pad_front(cloud.detach(), k)
        m = None if mask is None else _pad_front(mask, k - 1)
        if not lead:
            p, c, m = p.unsqueeze(0), c.unsqueeze(0), None if m is None else m.unsqueeze(0)
        n0 = max(p.shape[0], c.shape[0])
        per_slice = max(1, (p.shape[-2] * c.shape[-2] * int(torch.tensor(lead[1:]).prod()) if len(lead) > 1
                            else p.shape[-2] * c.shape[-2]))
        step = max(1, chunk_elements // per_slice)
        out_pc, out_cp = [], []
        for i in range(0, n0, step):
            pi = p[i : i + step] if p.shape[0] > 1 else p
            ci = c[i : i + step] if c.shape[0] > 1 else c
            pn, cn = pi.square().sum(-1), ci.square().sum(-1)
            if want_pc:
                d2 = pn.unsqueeze(-1) + cn.unsqueeze(-2) - 2 * pi @ ci.transpose(-1, -2)  # [.., P1, P2]
                if m is not None:
                    mi = m[i : i + step] if m.shape[0] > 1 else m
                    d2 = d2.masked_fill(~mi.unsqueeze(-2), torch.inf)
                out_pc.append(d2.min(-1).indices)
            d2t = cn.unsqueeze(-1) + pn.unsqueeze(-2) - 2 * ci @ pi.transpose(-1, -2)  # [.., P2, P1], contiguous min
            out_cp.append(d2t.min(-1).indices)
        if not want_pc:
            return None, torch.cat(out_cp).expand(*lead, cloud.shape[-2]).reshape(*lead, cloud.shape[-2])
        idx_pc, idx_cp = torch.cat(out_pc), torch.cat(out_cp)
    shape_pc, shape_cp = (*lead, pred.shape[-2]), (*lead, cloud.shape[-2])
    return idx_pc.expand(shape_pc).reshape(shape_pc), idx_cp.expand(shape_cp).reshape(shape_cp)


def _gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``points [..., P, D]`` (broadcast to idx's leading shape) at ``idx [..., Q]`` -> ``[..., Q, D]``."""
    src = points.expand(*idx.shape[:-1], *points.shape[-2:])
    return torch.gather(src, -2, idx.unsqueeze(-1).expand(*idx.shape, points.shape[-1]))


def _sq(x: torch.Tensor) -> torch.Tensor:
    return x.square().sum(-1)


def _nearest_with_candidates(
    query: torch.Tensor, points: torch.Tensor, ref: torch.Tensor, k: int, mask: torch.Tensor | None
) -> torch.Tensor:
    """Exact nearest ``points`` index for every ``query`` (``[S, L, Q, D]`` against ``points``, no gradient).

    ``points`` is ``[L, P, D]`` (shared by the S samples) or ``[S, L, P, D]``; ``ref [L, Q, D]`` is a reference
    position of every query (the sample mean). Candidates are the ``k`` points nearest to ``ref``; with
    ``ρ`` the distance from ``ref`` to the (k+1)-th nearest point and ``δ = |query − ref|``, every other point
    is at least ``ρ − δ`` from the query (triangle inequality), so the best candidate is the exact nearest
    point wherever its distance is ≤ ``ρ − δ``; rows holding another query are searched exhaustively
    (one batched matmul).
    """
    shared = points.dim() == 3
    P = points.shape[-2]
    ref_pts = points if shared else points.mean(0)
    d_ref = _sq(ref.unsqueeze(-2) - ref_pts.unsqueeze(-3))  # [L, Q, P]
    if mask is not None:
        d_ref = d_ref.masked_fill(~mask.unsqueeze(-2), torch.inf)
    kk = min(k + 1, P)
    top = torch.topk(d_ref, kk, dim=-1, largest=False)
    cand = top.indices[..., :k]  # [L, Q, k]
    rho = top.values[..., k].sqrt() if kk > k else torch.full(cand.shape[:-1], torch.inf, dtype=query.dtype)
    if shared:
        cp = _gather(points, cand.flatten(-2)).unflatten(-2, cand.shape[-2:])  # [L, Q, k, D]
    else:
        cp = _gather(points, cand.flatten(-2).expand(points.shape[0], *cand.shape[:-2], -1)).unflatten(
            -2, cand.shape[-2:]
        )  # [S, L, Q, k, D]
    d_c = _sq(query.unsqueeze(-2) - cp)  # [S, L, Q, k]
    best, arg = d_c.min(-1)
    idx = torch.gather(cand.expand(*d_c.shape), -1, arg.unsqueeze(-1)).squeeze(-1)  # [S, L, Q]
    if shared:
        delta = _sq(query - ref).sqrt()
    else:  # the points move per sample too: bound by their largest deviation from the reference
        delta = _sq(query - ref).sqrt() + _sq(points - ref_pts).sqrt().amax(-1, keepdim=True)
    bad = best.sqrt() > rho - delta
    rows = bad.any(-1).nonzero(as_tuple=True)  # (s, l) pairs with an uncertified query: exhaustive search
    if len(rows[0]):
        s_i, l_i = rows
        pts = points[l_i] if shared else points[s_i, l_i]  # [nr, P, D]
        q = query[s_i, l_i]  # [nr, Q, D]
        d_all = q.square().sum(-1, keepdim=True) + pts.square().sum(-1).unsqueeze(-2) - 2 * q @ pts.transpose(-1, -2)
        if mask is not None:
            d_all = d_all.masked_fill(~mask[l_i].unsqueeze(-2), torch.inf)
        idx[s_i, l_i] = torch.where(bad[s_i, l_i], d_all.min(-1).indices, idx[s_i, l_i])
    return idx


def nearest_indices_sampled(
    pred: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None = None, k_cloud: int = 16
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`nearest_indices` for ``pred [S, *L, P1, D]`` with a leading sample dim and ``cloud [*L, P2, D]``.

    Exact. Predicted point -> cloud: searched among ``k_cloud`` candidates found once for the sample mean
    (:func:`_nearest_with_candidates`), with a triangle-inequality certificate and an exhaustive fallback;
    cloud point -> prediction (few predicted points): the chunked matmul search with a contiguous ``min``.
    """
    with torch.no_grad():
        S, lead, P1, D = pred.shape[0], pred.shape[1:-2], pred.shape[-2], pred.shape[-1]
        cl = cloud.detach().expand(*lead, *cloud.shape[-2:]).reshape(-1, cloud.shape[-2], D)
        pr = pred.detach().reshape(S, -1, P1, D)
        mk = None if mask is None else mask.expand(*lead, mask.shape[-1]).reshape(-1, mask.shape[-1])
        idx_pc = _nearest_with_candidates(pr, cl, pr.mean(0), k_cloud, mk)
        _, idx_cp = nearest_indices(pred, cloud, None, want_pc=False)
    return idx_pc.reshape(S, *lead, P1), idx_cp.reshape(S, *lead, cloud.shape[-2])


def chamfer_distance(pred: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Two-way mean squared nearest-neighbour distance (SPEC §5).

    The nearest neighbours are found without gradient (:func:`nearest_indices`); the squared distances to
    them are then recomputed with gradient, which is exactly the gradient of the ``min`` (away from ties).

    Args:
        pred: ``[..., P1, D]`` predicted surface points.
        cloud: ``[..., P2, D]`` observed points (leading dims broadcast against ``pred``).
        mask: ``[..., P2]`` bool, True for real (non-padding) cloud points; default all real.

    Returns:
        ``[...]``; 0 where a cloud has no real point.
    """
    if mask is not None and bool(mask.all()):
        mask = None
    sampled = pred.dim() == cloud.dim() + 1 and pred.shape[0] > 1
    idx_pc, idx_cp = (nearest_indices_sampled if sampled else nearest_indices)(pred, cloud, mask)
    pred_to_cloud = (pred - _gather(cloud, idx_pc)).square().sum(-1)  # [*lead, P1]
    cloud_to_pred = (cloud - _gather(pred, idx_cp)).square().sum(-1)  # [*lead, P2]
    if mask is None:
        return pred_to_cloud.mean(-1) + cloud_to_pred.mean(-1)
    count = mask.sum(-1)
    has_points = count > 0
    zero = torch.zeros((), dtype=pred_to_cloud.dtype, device=pred.device)
    term1 = torch.where(has_points, pred_to_cloud.mean(-1), zero)
    term2 = (cloud_to_pred * mask).sum(-1) / count.clamp_min(1)
    return term1 + term2


def chamfer_log_factor(
    pred: torch.Tensor, clouds: torch.Tensor, mask: torch.Tensor | None, sigma: float
) -> torch.Tensor:
    """``-½ Σ_c Chamfer(pred_c, cloud_c) / σ²``: pred ``[..., C, P1, D]``, clouds ``[B?, C, P2, D]`` -> ``[...]``."""
    return -0.5 * chamfer_distance(pred, clouds, mask).sum(-1) / sigma**2
