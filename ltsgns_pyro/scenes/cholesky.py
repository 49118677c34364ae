"""Sparse Cholesky factorisation of the step matrix with CHOLMOD (docs/spec.md §1 solver facts): the preconditioner.

The step matrix ``A = M + h D + h² K`` is SPD, so a Cholesky factor ``A = L Lᵀ`` is all the preconditioner
needs. SuperLU (``solver.SymbolicReuse``) factorises it as a general ``L U``: twice the work, both triangles
stored, and its ``U`` solve is column by column. CHOLMOD (SuiteSparse, through ``cvxopt``, whose wheels bundle
it with OpenBLAS) does a supernodal ``L Lᵀ`` with dense BLAS-3 blocks and reuses one symbolic analysis (the
elimination tree and supernodes for a given ordering) for every matrix on the pattern. On the tissue step
matrix (nested-dissection ordering of ``ordering.py``) it factorises and solves faster than SuperLU does in
float32, and being float64 the fresh factor is exact, so CG needs fewer iterations after a refactorisation
(``benchmarks/bench_scenes.py``; figures in benchmarks/RESULTS.md).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import scipy.sparse as sp


def _cvxopt() -> tuple[Any, Any]:
    """``cvxopt`` and its ``cholmod``, imported on first use (only tissue generation needs them: reading data,
    training and evaluation must not), with an error that says what needs it."""
    try:
        import cvxopt
        from cvxopt import cholmod
    except ImportError as exc:  # pragma: no cover - cvxopt is a declared dependency
        raise ImportError("tissue generation (generator version 6) needs cvxopt for its CHOLMOD preconditioner: "
                          "pip install 'cvxopt>=1.3'") from exc
    return cvxopt, cholmod


@contextmanager
def _supernodal_llt(cholmod: Any) -> Iterator[None]:
    """CHOLMOD's options are process-wide: force the supernodal ``L Lᵀ`` factor (``supernodal = 2``), which
    raises ``ArithmeticError`` on a matrix that is not positive definite (a simplicial ``L D Lᵀ`` would factor an
    indefinite one silently), and restore the caller's setting afterwards."""
    old = cholmod.options.get("supernodal")
    cholmod.options["supernodal"] = 2
    try:
        yield
    finally:
        if old is None:
            del cholmod.options["supernodal"]
        else:
            cholmod.options["supernodal"] = old


class CholmodReuse:
    """CHOLMOD's symbolic analysis of a pattern with a given elimination ``order``, refactorised per matrix.

    ``factorize(a)`` computes the numeric factor of a matrix on the pattern of the ``a`` given to the constructor
    (only its lower triangle is read; raises ``ArithmeticError`` if ``a`` is not positive definite);
    ``solve(r)`` applies ``A⁻¹`` of the latest factorisation. One factor lives at a time: refactorising
    overwrites it.
    """

    def __init__(self, a: sp.csc_matrix, order: np.ndarray) -> None:
        cvxopt, self._cholmod = _cvxopt()
        self._matrix = cvxopt.matrix
        n = a.shape[0]
        self.indptr, self.indices = a.indptr.copy(), a.indices.copy()
        tmpl = sp.csc_matrix((np.arange(1, a.nnz + 1, dtype=np.float64), a.indices, a.indptr), shape=a.shape)
        low = sp.tril(tmpl, format="csc")
        low.sort_indices()
        self.idx = np.rint(low.data).astype(np.int64) - 1  # data of a (CSC) -> lower triangle, column-major
        cols = np.repeat(np.arange(n, dtype=np.int64), np.diff(low.indptr))
        rows = low.indices.astype(np.int64)
        # triplets in column-major order with sorted rows: cvxopt keeps its values in this order
        self._m = cvxopt.spmatrix(cvxopt.matrix(a.data[self.idx].astype(np.float64)), cvxopt.matrix(rows),
                                  cvxopt.matrix(cols), (n, n))
        with _supernodal_llt(self._cholmod):
            self._f = self._cholmod.symbolic(self._m, p=cvxopt.matrix(np.asarray(order, dtype=np.int64)))
        self.factored = False

    def matches(self, a: sp.csc_matrix) -> bool:
        return np.array_equal(a.indptr, self.indptr) and np.array_equal(a.indices, self.indices)

    def factorize(self, a: sp.csc_matrix) -> None:
        """Numeric factorisation of ``a`` (same pattern), in place of the previous one."""
        self.factored = False
        values = a.data[self.idx].astype(np.float64)
        if not np.isfinite(values).all():
            raise ArithmeticError("step matrix has non-finite entries")
        self._m.V = self._matrix(values)
        with _supernodal_llt(self._cholmod):
            self._cholmod.numeric(self._m, self._f)
        self.factored = True

    def solve(self, r: np.ndarray) -> np.ndarray:
        """``A⁻¹ r`` with the latest factor (``r [n]``, float64)."""
        b = self._matrix(np.ascontiguousarray(r, dtype=np.float64))
        self._cholmod.solve(self._f, b)
        return np.asarray(b).reshape(-1)
