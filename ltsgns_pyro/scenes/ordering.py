"""Fill-reducing ordering of the step matrix by geometric nested dissection (docs/spec.md §1 solver facts).

SuperLU's minimum-degree orderings work on single DOFs and know nothing of the mesh. On the tissue slab
(a 19 × 19 node grid, five node layers) a nested dissection of the *node* graph by coordinate planes fills
less and, above all, gives the factorisation larger supernodes, so factorising and solving the tissue's free
block cost less than with SuperLU's own ordering (``benchmarks/bench_scenes.py``).

:func:`nested_dissection` splits a node set by the plane ``x_axis = c`` (axis of the largest extent, ``c``
one of the node coordinates closest to the median) into the nodes below, on and above it; the nodes above
that still touch a node below join the separator (so any mesh is split correctly, a plane between node
layers too). Both halves are ordered recursively, the separator last. Only the ordering depends on the
geometry; the factorisation is exact for any ordering, so the solutions agree to the solver's tolerance.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

LEAF_NODES = 8  # node sets this small are not split further (tissue fill: 1.95 M at 4, 1.97 M at 8, 1.99 M at 16)
CANDIDATE_PLANES = 4  # coordinate values closest to the median tried as the splitting plane


def node_graph(a: sp.spmatrix, block: int) -> tuple[np.ndarray, np.ndarray]:
    """Edges ``(i, j)`` (both directions, no self loops) between the ``n / block`` nodes of the pattern of ``a``,
    whose unknowns are ``block`` consecutive DOFs per node."""
    coo = sp.coo_matrix(a)
    i, j = coo.row // block, coo.col // block
    keep = i != j
    m = sp.csr_matrix((np.ones(int(keep.sum())), (i[keep], j[keep])), shape=(a.shape[0] // block,) * 2)
    m = (m + m.T).tocoo()
    return m.row.astype(np.int64), m.col.astype(np.int64)


def nested_dissection(coords: np.ndarray, edges: tuple[np.ndarray, np.ndarray],
                      leaf: int = LEAF_NODES) -> np.ndarray:
    """Elimination order ``[n]`` of the nodes (``coords [n, d]``, graph ``edges``): halves first, separators last."""
    coords = np.asarray(coords, dtype=np.float64)
    n = coords.shape[0]
    side = np.zeros(n, dtype=np.int8)  # scratch: 1 below the plane, 2 above, 3 on it / separator
    out: list[np.ndarray] = []

    def split(idx: np.ndarray, ei: np.ndarray, ej: np.ndarray) -> None:
        if idx.size <= leaf:
            out.append(idx)
            return
        x = coords[idx]
        ext = x.max(axis=0) - x.min(axis=0)
        axis = int(np.argmax(ext))
        tol = 1e-9 * float(ext[axis])
        xa = x[:, axis]
        vals = np.unique(xa)
        cands = vals[np.argsort(np.abs(vals - np.median(xa)), kind="stable")[:CANDIDATE_PLANES]]
        best = None
        for c in cands:
            s = np.where(xa < c - tol, 1, np.where(xa > c + tol, 2, 3)).astype(np.int8)
            side[idx] = s
            touch = ei[(side[ei] == 2) & (side[ej] == 1)]  # nodes above with a neighbour below
            side[touch] = 3
            s = side[idx]
            nl, nr = int((s == 1).sum()), int((s == 2).sum())
            if nl == 0 or nr == 0:
                continue
            score = (idx.size - nl - nr) * (1.0 + abs(nl - nr) / idx.size)
            if best is None or score < best[0]:
                best = (score, s.copy())
        if best is None:  # no plane splits this set: keep it whole
            out.append(idx)
            return
        s = best[1]
        side[idx] = s
        se, sf = side[ei], side[ej]
        for k in (1, 2):
            m = (se == k) & (sf == k)
            split(idx[s == k], ei[m], ej[m])
        out.append(idx[s == 3])

    split(np.arange(n), *edges)
    order = np.concatenate(out)
    if order.size != n or np.unique(order).size != n:  # pragma: no cover - internal consistency
        raise RuntimeError("nested_dissection: the order is not a permutation")
    return order


def dof_order(node_order: np.ndarray, block: int) -> np.ndarray:
    """DOF elimination order from a node order (``block`` consecutive DOFs per node)."""
    return (np.asarray(node_order)[:, None] * block + np.arange(block)).ravel()
