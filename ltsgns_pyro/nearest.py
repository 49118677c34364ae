"""Exact nearest neighbours between predicted surface points and point clouds, both ways (docs/spec.md §5, Chamfer).

The Chamfer term needs, for every sample of z and every context frame, the nearest cloud point of each
predicted surface point and the nearest predicted point of each cloud point, by the squared distances
computed by direct differences coordinate by coordinate (the arithmetic of ``(a - b).square().sum(-1)``, no
``|a|² + |b|² − 2a·b`` cancellation; bit for bit for D ≤ 4 — torch sums a last axis of 5 or more pairwise, the
searches in coordinate order) in the prediction's dtype (a cloud of another dtype is cast to it). Two searches,
identical results (``min``'s answer both ways, first index on ties):

* on the CPU, :mod:`ltsgns_pyro.nearest_kernel`: one compiled pass per frame, both directions from the same
  rows of distances (single-threaded; cheaper than the torch search on the CPU);
* elsewhere (or ``backend="torch"``): one squared distance matrix per (sample, frame) in blocks of rows sized to
  stay in a core's cache, into buffers allocated once per call (a fresh multi-MiB block per row costs page
  faults that outweigh the arithmetic); the clouds are shared by all samples (never copied per sample) and the
  ``[..., P1, P2]`` matrix of all samples is never materialised. The arg-minima come from two-level reductions
  (:func:`_argmin_inner`, :func:`_argmin_outer`: value-only minima over groups, then the index inside the
  winning group), because ``min`` with indices costs several times a value-only ``amin`` on the CPU; and
  :func:`nearest_both_ways_sampled`, candidates around the sample mean with a certificate, for concentrated
  samples.

Everything runs without gradient; :func:`ltsgns_pyro.likelihood.chamfer_distance` recomputes the distances at
these indices with gradient.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch

BLOCK_ELEMENTS = 1 << 18  # distance-matrix entries per block (1 MiB in float32: fits a core's L2 cache)


def _row_map(shape: torch.Size, lead: torch.Size) -> torch.Tensor:
    """Flat row of a tensor with leading ``shape`` for every position of the broadcast ``lead`` -> ``[prod(lead)]``."""
    n = math.prod(shape)
    rows = torch.arange(n).reshape(shape) if n else torch.zeros(shape, dtype=torch.long)
    return rows.expand(lead).reshape(-1)


INNER_GROUP = 32  # entries per group of the two-level arg-min over the contiguous (predicted-point) axis


def _argmin_inner(v: torch.Tensor, group: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum and first arg-minimum over the last axis of ``v [m, K, W]`` (``W`` a multiple of ``group``;
    padding entries +inf): group minima, the first group holding the minimum, the first index inside it."""
    m, K, W = v.shape
    if group == 1:
        return v.min(-1)
    vv = v.view(m, K, W // group, group)
    g = vv.amin(-1).argmin(-1, keepdim=True)  # [m, K, 1]
    val, r = torch.gather(vv, 2, g.unsqueeze(-1).expand(m, K, 1, group)).squeeze(2).min(-1)
    return val, g.squeeze(-1) * group + r


def _argmin_outer(v: torch.Tensor, group: int) -> torch.Tensor:
    """First arg-minimum over axis 1 of ``v [m, H, K]`` (``H`` a multiple of ``group``; padding rows +inf), by
    groups of consecutive rows like :func:`_argmin_inner` -> ``[m, K]``."""
    m, H, K = v.shape
    if group == 1:
        return v.argmin(1)
    vv = v.view(m, H // group, group, K)
    g = vv.amin(2).argmin(1, keepdim=True)  # [m, 1, K]
    r = torch.gather(vv, 1, g.unsqueeze(2).expand(m, 1, group, K)).squeeze(1).argmin(1)
    return g.squeeze(1) * group + r


@functools.cache
def _compiled_kernel() -> Callable[..., None] | None:
    """:func:`ltsgns_pyro.nearest_kernel.nearest_kernel`, or None where numba cannot be imported (then every
    search is a torch search)."""
    try:
        from ltsgns_pyro.nearest_kernel import nearest_kernel
    except ImportError:
        return None
    return nearest_kernel


def _compiled_frames(
    pred: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None, lead: torch.Size, planes: bool
) -> tuple[torch.Tensor, ...]:
    """The compiled loops' inputs: points ``[rows, P, D]`` (``planes``: coordinate planes ``[rows, D, P]``) of
    ``pred`` and of ``cloud`` (in pred's dtype), each frame's row of both, and ``real [cloud rows, P2]``."""
    P1, D = pred.shape[-2:]
    P2 = cloud.shape[-2]
    p = pred.detach().reshape(-1, P1, D)
    c = cloud.detach().reshape(-1, P2, D).to(p.dtype)
    if planes:
        p, c = p.transpose(1, 2), c.transpose(1, 2)
    if mask is None:
        real = torch.ones(c.shape[0], P2, dtype=torch.bool)
    else:
        real = mask.to(torch.bool).expand(*cloud.shape[:-1]).reshape(-1, P2).contiguous()
    rows_p = _row_map(pred.shape[:-2], lead).contiguous()
    rows_c = _row_map(cloud.shape[:-2], lead).contiguous()
    return p.contiguous(), c.contiguous(), rows_p, rows_c, real


@functools.cache
def _compiled_terms() -> Callable[..., None] | None:
    """:func:`ltsgns_pyro.nearest_kernel.chamfer_terms`, or None where numba cannot be imported."""
    try:
        from ltsgns_pyro.nearest_kernel import chamfer_terms
    except ImportError:
        return None
    return chamfer_terms


def chamfer_terms(
    pred: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None, idx_pc: torch.Tensor, idx_cp: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """From :func:`nearest_both_ways`'s indices, without gradient: ``v = pred − cloud[idx_pc]`` ``[*lead, P1, D]``,
    and per predicted point the count ``n [*lead, P1]`` of real cloud points whose nearest it is and
    ``U = Σ (c_q − p_j)`` over them ``[*lead, P1, D]`` (the Chamfer's value and gradient terms, docs/spec.md §5).
    Compiled (one pass); only where :func:`compiled_applies`."""
    kernel = _compiled_terms()
    if kernel is None or not compiled_applies(pred):
        raise ValueError(f"chamfer_terms: needs numba and float32/float64 CPU tensors, got {pred.dtype} on "
                         f"{pred.device}")
    lead = torch.broadcast_shapes(pred.shape[:-2], cloud.shape[:-2])
    P1, D = pred.shape[-2:]
    P2 = cloud.shape[-2]
    nf = math.prod(lead)
    v = torch.empty(nf, P1, D, dtype=pred.dtype)
    n = torch.empty(nf, P1, dtype=pred.dtype)
    U = torch.empty(nf, P1, D, dtype=pred.dtype)
    if nf and P1:
        with torch.no_grad():
            p, c, rows_p, rows_c, real = _compiled_frames(pred, cloud, mask, lead, planes=False)
            if P2 == 0:
                raise ValueError("chamfer_terms: the cloud has no points")
            for name, idx, size in (("idx_pc", idx_pc, P2), ("idx_cp", idx_cp, P1)):
                if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= size):
                    raise IndexError(f"chamfer_terms: {name} out of range for {size} points")
            kernel(p.numpy(), c.numpy(), rows_p.numpy(), rows_c.numpy(), real.numpy(),
                   idx_pc.reshape(nf, P1).contiguous().numpy(), idx_cp.reshape(nf, P2).contiguous().numpy(),
                   v.numpy(), n.numpy(), U.numpy())
    return v.reshape(*lead, P1, D), n.reshape(*lead, P1), U.reshape(*lead, P1, D)


def compiled_applies(pred: torch.Tensor) -> bool:
    """Whether :mod:`ltsgns_pyro.nearest_kernel` can search for ``pred [..., P1, D]``: float32/float64 CPU
    tensors with ``D > 0``, and numba importable."""
    ok = pred.device.type == "cpu" and pred.dtype in (torch.float32, torch.float64) and pred.shape[-1] > 0
    return ok and _compiled_kernel() is not None


def nearest_both_ways(
    pred: torch.Tensor,
    cloud: torch.Tensor,
    mask: torch.Tensor | None = None,
    block_elements: int | None = None,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest-neighbour indices of ``pred [..., P1, D]`` against ``cloud [..., P2, D]`` (leading dims broadcast).

    ``backend``: ``"compiled"`` (:mod:`ltsgns_pyro.nearest_kernel`, CPU float32/float64 only: one fused pass,
    the cheaper one on the CPU), ``"torch"`` (blocked distance matrices, any device) or ``"auto"`` (compiled where
    it applies). Both give identical results.

    Args:
        pred: predicted points.
        cloud: observed points, real where ``mask [..., P2]`` (cloud's leading shape; default all real).
        block_elements: distance entries per block of rows of the torch search (default :data:`BLOCK_ELEMENTS`).

    Returns:
        ``idx_pc [*lead, P1]``: the nearest real cloud point of every predicted point (0 for a cloud without a
        real point) and ``idx_cp [*lead, P2]``: the nearest predicted point of every cloud point (padded cloud
        points included), ``lead`` the broadcast leading shape; the first index on exact ties, like ``min``
        (on the CPU); and ``d2_cp [*lead, P2]``, the squared distance of every cloud point to its nearest
        predicted point.
    """
    if backend not in ("auto", "compiled", "torch"):
        raise ValueError(f"backend: expected 'auto', 'compiled' or 'torch', got {backend!r}")
    lead = torch.broadcast_shapes(pred.shape[:-2], cloud.shape[:-2])
    P1, D = pred.shape[-2:]
    P2 = cloud.shape[-2]
    n = math.prod(lead)
    dev = pred.device
    idx_pc = torch.zeros(n, P1, dtype=torch.long, device=dev)
    idx_cp = torch.zeros(n, P2, dtype=torch.long, device=dev)
    d2_cp = torch.zeros(n, P2, dtype=pred.dtype, device=dev)
    if n == 0 or P1 == 0 or P2 == 0:
        return idx_pc.reshape(*lead, P1), idx_cp.reshape(*lead, P2), d2_cp.reshape(*lead, P2)
    compiled = compiled_applies(pred)
    if backend == "compiled" and not compiled:
        raise ValueError(f"backend 'compiled': needs numba and float32/float64 CPU tensors with D > 0, got "
                         f"{pred.dtype} on {dev}")
    if compiled and backend != "torch":
        nearest_kernel = _compiled_kernel()
        with torch.no_grad():
            p, c, rows_p, rows_c, real = _compiled_frames(pred, cloud, mask, lead, planes=True)
            nearest_kernel(p.numpy(), c.numpy(), rows_p.numpy(), rows_c.numpy(), real.numpy(), idx_pc.numpy(),
                           idx_cp.numpy(), d2_cp.numpy(), P2 > P1)  # inner loop over the longer axis
        return idx_pc.reshape(*lead, P1), idx_cp.reshape(*lead, P2), d2_cp.reshape(*lead, P2)
    with torch.no_grad():
        # coordinate planes [D, rows, P]: each block reads contiguous rows of one coordinate
        pp = pred.detach().reshape(-1, P1, D).permute(2, 0, 1).contiguous()
        cc = cloud.detach().reshape(-1, P2, D).to(pp.dtype).permute(2, 0, 1).contiguous()
        rows_p = _row_map(pred.shape[:-2], lead).to(dev)
        rows_c = _row_map(cloud.shape[:-2], lead).to(dev)
        real = None
        if mask is not None:
            real = mask.to(torch.bool).expand(*cloud.shape[:-1]).reshape(-1, P2)
        # blocks [rows, P2 (padded to H), P1 (padded to W)]: cloud points along rows, predicted points contiguous
        g_in = INNER_GROUP if P1 >= 2 * INNER_GROUP else 1
        g_out = math.isqrt(P2) if P2 >= 2 * INNER_GROUP else 1
        W, H = g_in * -(-P1 // g_in), g_out * -(-P2 // g_out)
        step = max(1, min(n, (block_elements or BLOCK_ELEMENTS) // (H * W)))
        buf = torch.full((step, H, W), torch.inf, dtype=pp.dtype, device=dev)  # the padding stays +inf
        tmp = torch.empty(step, P2, P1, dtype=pp.dtype, device=dev)
        for i in range(0, n, step):
            rp, rc = rows_p[i : i + step], rows_c[i : i + step]
            m = rp.numel()
            block = buf[:m]
            d2, t = block[:, :P2, :P1], tmp[:m]
            for k in range(D):
                torch.sub(cc[k, rc].unsqueeze(-1), pp[k, rp].unsqueeze(-2), out=d2 if k == 0 else t)
                if k == 0:
                    d2.square_()
                else:
                    d2.add_(t.square_())
            d2_cp[i : i + m], idx_cp[i : i + m] = _argmin_inner(block[:, :P2], g_in)
            if real is not None:
                d2.masked_fill_(~real[rc].unsqueeze(-1), torch.inf)
            idx_pc[i : i + m] = _argmin_outer(block, g_out)[:, :P1]
        if real is not None:
            idx_pc.masked_fill_(~real.any(-1)[rows_c].unsqueeze(-1), 0)
    return idx_pc.reshape(*lead, P1), idx_cp.reshape(*lead, P2), d2_cp.reshape(*lead, P2)


CANDIDATES_TO_CLOUD = 48  # cloud points searched per predicted point (around the sample mean)
CANDIDATES_TO_PRED = 4  # predicted points searched per cloud point (around the sample mean)
SPREAD_FRACTION = 0.05  # above this share of predicted points farther than ρ/2 from the mean: dense search


def _planes(x: torch.Tensor) -> torch.Tensor:
    """``[..., P, D]`` -> contiguous coordinate planes ``[D, ..., P]``."""
    return x.movedim(-1, 0).contiguous()


def _sq_planes(a: list[torch.Tensor], b: list[torch.Tensor]) -> torch.Tensor:
    """``Σ_d (a_d − b_d)²`` over coordinate planes (broadcast), the arithmetic of ``(a − b).square().sum(-1)``."""
    out = None
    for x, y in zip(a, b, strict=True):
        diff = (x - y).square_()
        out = diff if out is None else out.add_(diff)
    return out


def _exhaustive(
    query: torch.Tensor, points: torch.Tensor, rows: torch.Tensor, real: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Brute-force nearest of ``query [n, D]`` among ``points[rows] [n, P, D]`` (real where ``real[rows]``), in
    blocks (each block gathers only its own rows)."""
    n, P = query.shape[0], points.shape[-2]
    vals = torch.empty(n, dtype=query.dtype, device=query.device)
    idx = torch.empty(n, dtype=torch.long, device=query.device)
    step = max(1, BLOCK_ELEMENTS // max(P, 1))
    for i in range(0, n, step):
        r = rows[i : i + step]
        d2 = _sq_planes(list(query[i : i + step].unsqueeze(1).unbind(-1)), list(points[r].unbind(-1)))
        if real is not None:
            d2.masked_fill_(~real[r], torch.inf)
        vals[i : i + step], idx[i : i + step] = d2.min(-1)
    return vals, idx


def nearest_both_ways_sampled(
    pred: torch.Tensor,
    cloud: torch.Tensor,
    mask: torch.Tensor | None = None,
    k_cloud: int = CANDIDATES_TO_CLOUD,
    k_pred: int = CANDIDATES_TO_PRED,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`nearest_both_ways` for ``pred [S, L, P1, D]`` (S samples) against shared clouds ``cloud [L, P2, D]``.

    Exact, and cheap when the samples lie close together: candidates are found once for the sample mean
    ``m`` (the ``k_cloud`` cloud points nearest to ``m_j``; the ``k_pred`` mean points nearest to each cloud
    point). With ``ρ`` the distance from the mean to the first point that is not a candidate and ``δ`` how
    far a sample's point lies from the mean, every non-candidate is at least ``ρ − δ`` away (triangle
    inequality); a query whose best candidate is not closer than that by a rounding margin is searched
    exhaustively. Where for more than :data:`SPREAD_FRACTION` of the predicted points ``2δ`` exceeds the slack
    ``ρ − |m_j − nearest cloud point|`` (wide samples, e.g. from the prior: many certificates would fail) the dense
    :func:`nearest_both_ways` is used instead. Returns the same as :func:`nearest_both_ways` (on exact ties
    any of the tied indices). Frames are processed in blocks of :data:`SAMPLED_BLOCK_ELEMENTS` candidate
    distances; the spread test and the rounding margin are per block.
    """
    if 0 in pred.shape or 0 in cloud.shape:
        return nearest_both_ways(pred, cloud, mask)
    S, L, P1, _ = pred.shape
    P2 = cloud.shape[-2]
    per_frame = S * max(P1 * min(k_cloud, P2), P2 * min(k_pred, P1))  # the largest candidate matrix of a frame
    step = max(1, SAMPLED_BLOCK_ELEMENTS // per_frame)
    if step >= L:
        return _sampled_block(pred, cloud, mask, k_cloud, k_pred)
    m = None if mask is None else mask.expand(L, P2)
    parts = [_sampled_block(pred[:, i : i + step], cloud[i : i + step], None if m is None else m[i : i + step],
                            k_cloud, k_pred) for i in range(0, L, step)]
    return tuple(torch.cat(t, dim=1) for t in zip(*parts, strict=True))  # type: ignore[return-value]


SAMPLED_BLOCK_ELEMENTS = 1 << 20  # candidate distances per block of frames of the sampled search (cache-sized)


def _sampled_block(
    pred: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None, k_cloud: int, k_pred: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`nearest_both_ways_sampled` on one block of frames (its intermediates ``[S, L_block, P, k]`` stay
    small enough for the cache: allocating and first touching ``[S, L, P, k]`` for all frames costs more than
    the arithmetic)."""
    with torch.no_grad():
        p, c = pred.detach().contiguous(), cloud.detach().to(pred.dtype)
        S, L, P1, D = p.shape
        P2 = c.shape[-2]
        real = None if mask is None else mask.to(torch.bool).expand(L, P2)
        ref = p.mean(0)  # [L, P1, D]
        c_abs = c.abs() if real is None else torch.where(real.unsqueeze(-1), c.abs(), 0)
        # the rounding margin from the finite values (a NaN/Inf sample must not void every certificate), and every
        # test below written to fail on NaN (then searched exhaustively): one non-finite sample moves the mean,
        # and with it the candidates and certificates of all samples of its frame
        scale = torch.maximum(torch.where(torch.isfinite(p), p.abs(), 0).amax(), c_abs.amax())
        tol = 64 * torch.finfo(p.dtype).eps * (1 + scale)
        pp, cp, rp = _planes(p), _planes(c), _planes(ref)  # [D, S, L, P1], [D, L, P2], [D, L, P1]
        d_ref = _sq_planes(list(rp.unsqueeze(-1)), list(cp.unsqueeze(-2)))  # [L, P1, P2]
        delta = _sq_planes(list(pp), list(rp.unsqueeze(1))).sqrt_()  # [S, L, P1]

        # predicted point -> cloud
        d_m = d_ref if real is None else d_ref.masked_fill(~real.unsqueeze(-2), torch.inf)
        k = min(k_cloud, P2)
        top = torch.topk(d_m, min(k + 1, P2), dim=-1, largest=False, sorted=True)
        cand, valid = top.indices[..., :k], torch.isfinite(top.values[..., :k])  # [L, P1, k]
        rho = top.values[..., k].sqrt() if P2 > k else torch.full((L, P1), torch.inf, dtype=p.dtype, device=p.device)
        slack = rho - top.values[..., 0].sqrt()  # how much farther the first non-candidate is than the nearest
        if (~(2 * delta <= slack)).to(p.dtype).mean() > SPREAD_FRACTION:  # samples too spread: many would fail
            return nearest_both_ways(pred, cloud, mask)
        cc = torch.gather(cp.unsqueeze(2).expand(D, L, P1, P2), 3, cand.unsqueeze(0).expand(D, -1, -1, -1))
        d2 = _sq_planes(list(pp.unsqueeze(-1)), list(cc.unsqueeze(1)))  # [S, L, P1, k]
        d2.masked_fill_(~valid, torch.inf)
        best, arg = d2.min(-1)
        idx_pc = torch.gather(cand.expand(S, L, P1, k), -1, arg.unsqueeze(-1)).squeeze(-1)
        has = torch.ones(L, dtype=torch.bool, device=p.device) if real is None else real.any(-1)
        bad = (~(best.sqrt() <= rho - delta - tol) | ~torch.isfinite(best)) & has[:, None]
        if bad.any():
            s_i, l_i, j_i = bad.nonzero(as_tuple=True)
            idx_pc[s_i, l_i, j_i] = _exhaustive(p[s_i, l_i, j_i], c, l_i, real)[1]
        idx_pc.masked_fill_(~has[:, None], 0)

        # cloud point -> prediction
        k = min(k_pred, P1)
        top = torch.topk(d_ref.transpose(-1, -2), min(k + 1, P1), dim=-1, largest=False, sorted=True)
        cand = top.indices[..., :k]  # [L, P2, k]
        rho = top.values[..., k].sqrt() if P1 > k else torch.full((L, P2), torch.inf, dtype=p.dtype, device=p.device)
        pc = torch.gather(pp, 3, cand.reshape(1, 1, L, -1).expand(D, S, L, -1)).view(D, S, L, P2, k)
        d2 = _sq_planes(list(cp.unsqueeze(-1).unsqueeze(1)), list(pc))  # [S, L, P2, k]
        d2_cp, arg = d2.min(-1)
        idx_cp = torch.gather(cand.expand(S, L, P2, k), -1, arg.unsqueeze(-1)).squeeze(-1)
        spread = delta.amax(-1, keepdim=True)  # [S, L, 1]: the largest deviation of any predicted point
        bad = ~(d2_cp.sqrt() <= rho - spread - tol)
        if real is not None:
            bad &= real
        if bad.any():
            s_i, l_i, q_i = bad.nonzero(as_tuple=True)
            d2_cp[s_i, l_i, q_i], idx_cp[s_i, l_i, q_i] = _exhaustive(c[l_i, q_i], p.view(S * L, P1, D), s_i * L + l_i,
                                                                      None)
    return idx_pc, idx_cp, d2_cp
