"""Compiled exact two-way nearest-neighbour search for CPU tensors (docs/spec.md §5, Chamfer; used by ``nearest.py``).

One pass over every (cloud point, predicted point) pair of a frame, nothing stored but four rows of distances:
rows of squared distances ``d̃ = fl(Σ_k (c_k − p_k)²)`` from four points of one set to all points of the other
(the longer axis inner), computed coordinate by coordinate in the working dtype (the arithmetic of
``(a − b).square().sum(-1)`` for D ≤ 4: summed in coordinate order, no fused multiply-add); each row's minimum
comes from eight interleaved running minima (one running minimum is one long dependency chain; the lanes are
unrolled by hand, which compiles to faster code than a lane array) and its first index from a scan; the other
direction's minima are updated from the same rows. Exactly ``min``'s answer both ways, first index on ties.
A frame with a NaN/Inf coordinate takes a scalar loop with ``min``'s NaN propagation (a NaN distance is the
minimum), so a NaN sample's Chamfer is NaN. Compiled with numba (``cache=True``: once per machine and dtype)
because a torch search writes the whole distance matrix and reads it back for each arg-minimum, which costs
several times this fused loop on the CPU.
"""

from __future__ import annotations

import numpy as np
from numba import njit as _njit


def njit(fn):  # noqa: ANN001, ANN201 - a decorator
    """numba's ``njit(cache=True, nogil=True)``; where no cache location is writable (a read-only install
    without a writable home), compiled afresh in each process instead of failing."""
    try:
        return _njit(cache=True, nogil=True)(fn)
    except RuntimeError:
        return _njit(nogil=True)(fn)


@njit
def _first_min(t: np.ndarray, n: int) -> tuple[float, int]:  # pragma: no cover - compiled
    """Smallest of ``t[:n]`` and its first index (eight interleaved running minima, then a scan)."""
    m0 = m1 = m2 = m3 = m4 = m5 = m6 = m7 = t[0]
    j = 0
    while j + 8 <= n:
        if t[j] < m0:
            m0 = t[j]
        if t[j + 1] < m1:
            m1 = t[j + 1]
        if t[j + 2] < m2:
            m2 = t[j + 2]
        if t[j + 3] < m3:
            m3 = t[j + 3]
        if t[j + 4] < m4:
            m4 = t[j + 4]
        if t[j + 5] < m5:
            m5 = t[j + 5]
        if t[j + 6] < m6:
            m6 = t[j + 6]
        if t[j + 7] < m7:
            m7 = t[j + 7]
        j += 8
    while j < n:
        if t[j] < m0:
            m0 = t[j]
        j += 1
    best = min(min(min(m0, m1), min(m2, m3)), min(min(m4, m5), min(m6, m7)))
    i = 0
    while i + 8 <= n and not (
        (t[i] == best) | (t[i + 1] == best) | (t[i + 2] == best) | (t[i + 3] == best)
        | (t[i + 4] == best) | (t[i + 5] == best) | (t[i + 6] == best) | (t[i + 7] == best)
    ):
        i += 8
    while i < n - 1 and t[i] != best:
        i += 1
    return best, i


@njit
def _finite(a: np.ndarray) -> bool:  # pragma: no cover - compiled
    for k in range(a.shape[0]):
        for i in range(a.shape[1]):
            if not np.isfinite(a[k, i]):
                return False
    return True


@njit
def _nonfinite_frame(pb, cb, rb, idx_pc, idx_cp, d2_cp) -> None:  # pragma: no cover - compiled
    """One frame with a NaN/Inf coordinate, with ``min``'s semantics: NaN propagates (a NaN distance is the
    minimum, the first NaN its index), so a NaN sample's Chamfer is NaN, never a finite value."""
    D, P1 = pb.shape
    P2 = cb.shape[1]
    colbest = np.full(P1, np.inf, dtype=pb.dtype)
    for j in range(P1):
        idx_pc[j] = 0
    for q in range(P2):
        best = np.inf
        bj = 0
        for j in range(P1):
            t = cb[0, q] - pb[0, j]
            d = t * t
            for k in range(1, D):
                t = cb[k, q] - pb[k, j]
                d = d + t * t
            if not np.isnan(best) and (np.isnan(d) or d < best):
                best, bj = d, j
            if rb[q] and not np.isnan(colbest[j]) and (np.isnan(d) or d < colbest[j]):
                colbest[j] = d
                idx_pc[j] = q
        idx_cp[q] = bj
        d2_cp[q] = best


@njit
def _distance_rows(outer: np.ndarray, o0: int, nq: int, inner: np.ndarray, tmp: np.ndarray) -> None:  # pragma: no cover
    """``tmp[r, i] = Σ_k (outer[k, o0 + r] − inner[k, i])²`` for ``r < nq ≤ 4``, coordinate by coordinate; four
    outer points per pass over ``inner [D, P]`` (each inner point loaded once per four), D = 2, 3 unrolled."""
    D, P = inner.shape
    if nq == 4 and D == 3:
        a0, a1, a2, a3 = outer[0, o0], outer[0, o0 + 1], outer[0, o0 + 2], outer[0, o0 + 3]
        b0, b1, b2, b3 = outer[1, o0], outer[1, o0 + 1], outer[1, o0 + 2], outer[1, o0 + 3]
        e0, e1, e2, e3 = outer[2, o0], outer[2, o0 + 1], outer[2, o0 + 2], outer[2, o0 + 3]
        for i in range(P):
            x, y, z = inner[0, i], inner[1, i], inner[2, i]
            t, u, v = a0 - x, b0 - y, e0 - z
            tmp[0, i] = t * t + u * u + v * v
            t, u, v = a1 - x, b1 - y, e1 - z
            tmp[1, i] = t * t + u * u + v * v
            t, u, v = a2 - x, b2 - y, e2 - z
            tmp[2, i] = t * t + u * u + v * v
            t, u, v = a3 - x, b3 - y, e3 - z
            tmp[3, i] = t * t + u * u + v * v
    elif nq == 4 and D == 2:
        a0, a1, a2, a3 = outer[0, o0], outer[0, o0 + 1], outer[0, o0 + 2], outer[0, o0 + 3]
        b0, b1, b2, b3 = outer[1, o0], outer[1, o0 + 1], outer[1, o0 + 2], outer[1, o0 + 3]
        for i in range(P):
            x, y = inner[0, i], inner[1, i]
            t, u = a0 - x, b0 - y
            tmp[0, i] = t * t + u * u
            t, u = a1 - x, b1 - y
            tmp[1, i] = t * t + u * u
            t, u = a2 - x, b2 - y
            tmp[2, i] = t * t + u * u
            t, u = a3 - x, b3 - y
            tmp[3, i] = t * t + u * u
    else:
        for r in range(nq):
            x = outer[0, o0 + r]
            for i in range(P):
                t = x - inner[0, i]
                tmp[r, i] = t * t
            for k in range(1, D):
                x = outer[k, o0 + r]
                for i in range(P):
                    t = x - inner[k, i]
                    tmp[r, i] = tmp[r, i] + t * t


@njit
def nearest_kernel(
    p: np.ndarray,
    c: np.ndarray,
    rows_p: np.ndarray,
    rows_c: np.ndarray,
    real: np.ndarray,
    idx_pc: np.ndarray,
    idx_cp: np.ndarray,
    d2_cp: np.ndarray,
    by_pred: bool,
) -> None:  # pragma: no cover - compiled
    """Both-way nearest neighbours of ``n`` frames, into ``idx_pc [n, P1]``, ``idx_cp``, ``d2_cp [n, P2]``.

    ``p [np, D, P1]`` / ``c [nc, D, P2]`` coordinate planes (same dtype), frame ``b`` pairs ``p[rows_p[b]]``
    with ``c[rows_c[b]]``; ``real [nc, P2]`` marks the cloud points a predicted point may pick (a frame with
    none leaves ``idx_pc`` 0); ``idx_cp`` / ``d2_cp`` cover every cloud point, padded ones included.
    ``by_pred``: rows of distances per predicted point over the cloud (else per cloud point over the
    prediction), so that the inner loop runs over the longer axis.
    """
    n = rows_p.shape[0]
    P1, P2 = p.shape[2], c.shape[2]
    tmp = np.empty((4, P2 if by_pred else P1), dtype=p.dtype)
    colbest = np.empty(P1, dtype=p.dtype)
    for b in range(n):
        pb = p[rows_p[b]]
        cb = c[rows_c[b]]
        rb = real[rows_c[b]]
        if not (_finite(pb) and _finite(cb)):
            _nonfinite_frame(pb, cb, rb, idx_pc[b], idx_cp[b], d2_cp[b])
            continue
        if by_pred:
            masked = False
            for q in range(P2):
                masked |= not rb[q]
            best_c = d2_cp[b]  # each cloud point's smallest distance so far
            for q in range(P2):
                best_c[q] = np.inf
                idx_cp[b, q] = 0
            for j0 in range(0, P1, 4):
                nj = min(4, P1 - j0)
                _distance_rows(pb, j0, nj, cb, tmp)
                for r in range(nj):
                    tr = tmp[r]
                    for q in range(P2):
                        if tr[q] < best_c[q]:
                            best_c[q] = tr[q]
                            idx_cp[b, q] = j0 + r
                    if masked:
                        for q in range(P2):
                            if not rb[q]:
                                tr[q] = np.inf
                    idx_pc[b, j0 + r] = _first_min(tr, P2)[1]
        else:
            for j in range(P1):
                colbest[j] = np.inf
                idx_pc[b, j] = 0
            for q0 in range(0, P2, 4):
                nq = min(4, P2 - q0)
                _distance_rows(cb, q0, nq, pb, tmp)
                for r in range(nq):
                    tr = tmp[r]
                    best, bj = _first_min(tr, P1)
                    idx_cp[b, q0 + r] = bj
                    d2_cp[b, q0 + r] = best
                    if rb[q0 + r]:
                        for j in range(P1):
                            if tr[j] < colbest[j]:
                                colbest[j] = tr[j]
                                idx_pc[b, j] = q0 + r


@njit
def chamfer_terms(p: np.ndarray, c: np.ndarray, rows_p: np.ndarray, rows_c: np.ndarray, real: np.ndarray,
                  idx_pc: np.ndarray, idx_cp: np.ndarray, v: np.ndarray, cnt: np.ndarray,
                  u: np.ndarray) -> None:  # pragma: no cover - compiled
    """The per-point quantities of the Chamfer value and gradient (``likelihood.chamfer_distance``) from the
    search's indices, in one pass instead of two gathers and two scatters over the broadcast frames.

    ``p [np, P1, D]`` / ``c [nc, P2, D]`` points (same dtype), frame ``b`` pairs ``p[rows_p[b]]`` with
    ``c[rows_c[b]]``, ``real [nc, P2]``. Writes ``v [n, P1, D] = p_j − c_{idx_pc[j]}``, ``cnt [n, P1]`` the
    number of real cloud points whose nearest predicted point is ``j`` and ``u [n, P1, D] = Σ_{q→j} (c_q − p_j)``
    over them: the arithmetic of ``pred − gather(cloud)`` and of ``scatter_add_`` in cloud-point order.
    """
    n = rows_p.shape[0]
    P1, D = p.shape[1], p.shape[2]
    P2 = c.shape[1]
    for b in range(n):
        pb = p[rows_p[b]]
        cb = c[rows_c[b]]
        rb = real[rows_c[b]]
        for j in range(P1):
            k = idx_pc[b, j]
            cnt[b, j] = 0.0
            for d in range(D):
                v[b, j, d] = pb[j, d] - cb[k, d]
                u[b, j, d] = 0.0
        for q in range(P2):
            if rb[q]:
                j = idx_cp[b, q]
                cnt[b, j] += 1.0
                for d in range(D):
                    u[b, j, d] += cb[q, d] - pb[j, d]
