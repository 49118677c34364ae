"""Linear solves of the implicit step (docs/spec.md §1 solver facts): a reused factorisation as a CG preconditioner.

The system matrix ``A = M + h D + h² K`` changes slowly between sub-steps (only the element rotations
move), so a factorisation stays an excellent preconditioner for many sub-steps. :class:`StepSolver`
keeps the last factorisation — CHOLMOD's float64 Cholesky factor in the nested-dissection order of the node
graph when ``node_coords`` is set (``cholesky.py``, ``ordering.py``; cheaper to factorise and to apply than
SuperLU's float32 LU), else SuperLU's (single precision, symmetric mode, ``MMD_AT_PLUS_A``) — and
solves with preconditioned conjugate gradients in double precision (``A`` is SPD) to ``rtol``, started from
the Galerkin guess in the span of earlier solutions when given (:func:`galerkin_guess`); it refactorises
when CG needs more than ``max_iter`` iterations, or when the step length changes. Small systems are solved
directly (dense Cholesky below ``DENSE_MAX_DOFS``).

**Corotated preconditioner.** In a corotational model most of the change of ``A`` between sub-steps is
rotation: ``A_now ≈ Q A_old Qᵀ`` with ``Q`` the block-diagonal per-node rotation since the
factorisation. Given per-node rotations ``rot`` (polar factor of the mean rotation of a node's elements),
the preconditioner is ``Q LU_old⁻¹ Qᵀ`` with ``Q = rot_now rot_oldᵀ`` — still SPD, and exact for a rigid
rotation of the whole body.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .cholesky import CholmodReuse
from .operator import LazyMatrix, assembled
from .ordering import dof_order, nested_dissection, node_graph

DIRECT_MAX_DOFS = 1500
DENSE_MAX_DOFS = 400  # below this a dense Cholesky is faster than SuperLU (the plate: 144 free DOFs)
# Refactorise once a solve needs more CG iterations than this (the count grows slowly as the body rotates away
# from the factorised state; benchmarks/bench_scenes.py).
REFACTOR_ITER = 8
# ... and once the iterations lost to the preconditioner's drift pay for a new one (the "rent or buy" rule):
# the excess of each solve's iterations over the fewest any solve needed since the factorisation, summed, reaches
# FACTOR_COST, the cost of a factorisation in CG iterations: with CHOLMOD (cholesky.py) a factorisation (assembly
# plus numeric Cholesky) costs about as much as 10 iterations (a solve plus a product and vector work), and 10
# gives the fewest iterations + 10 × factorisations over the tissue seeds of ν = 0, −0.9, 0.49 among the costs
# tried (benchmarks/RESULTS.md). The rule counts iterations only, so it is deterministic.
FACTOR_COST = 10


def factorize(a: sp.csc_matrix, ordering: str = "MMD_AT_PLUS_A"):
    """SuperLU factorisation of an SPD matrix with symmetric pivoting (docs/spec.md §1 solver facts)."""
    return splu(a, permc_spec=ordering, diag_pivot_thresh=0.0, options={"SymmetricMode": True})


class SymbolicReuse:
    """The fill-reducing ordering of the first factorisation on a sparsity pattern, reused for later ones.

    SuperLU recomputes its ordering on every call, a noticeable part of a factorisation of the tissue matrix.
    The ordering depends only on the pattern, so later matrices on the same pattern are permuted by a
    precomputed data index map (``B = A[q][:, q]``, ``q = argsort(perm_c)``) and factorised in ``NATURAL``
    order, with the same fill. Solves permute in and out.
    """

    def __init__(self, a: sp.csc_matrix, lu=None, order: np.ndarray | None = None) -> None:
        """From the SuperLU factorisation ``lu`` of ``a`` (its ordering ``perm_c``), or from an elimination
        ``order`` of the DOFs (e.g. :func:`~ltsgns_pyro.scenes.ordering.nested_dissection`)."""
        if (lu is None) == (order is None):
            raise ValueError("SymbolicReuse: give exactly one of lu and order")
        self.q = np.argsort(lu.perm_c) if order is None else np.asarray(order, dtype=np.int64)
        self.indptr, self.indices = a.indptr.copy(), a.indices.copy()
        tmpl = sp.csc_matrix((np.arange(1, a.nnz + 1, dtype=np.float64), a.indices, a.indptr), shape=a.shape)
        tmpl = tmpl[self.q][:, self.q].tocsc()
        tmpl.sort_indices()
        self.idx = np.rint(tmpl.data).astype(np.int64) - 1
        self.template = tmpl

    def matches(self, a: sp.csc_matrix) -> bool:
        return np.array_equal(a.indptr, self.indptr) and np.array_equal(a.indices, self.indices)

    def factorize(self, a: sp.csc_matrix, dtype=np.float32):
        """``(lu, q)``: SuperLU of ``A[q][:, q]`` in ``NATURAL`` order; ``A x = r`` is ``x[q] = lu.solve(r[q])``."""
        t = self.template
        b = sp.csc_matrix((a.data[self.idx].astype(dtype), t.indices, t.indptr), shape=t.shape)
        return factorize(b, "NATURAL"), self.q


def galerkin_guess(a, b: np.ndarray, basis: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray | None:
    """The Galerkin approximation of ``a x = b`` in the span of ``basis [n, m]`` (``a`` SPD): the ``x`` of that
    span with the smallest error in the ``a``-norm, ``Q (Qᵀ a Q)⁻¹ Qᵀ b`` with ``Q`` an orthonormal basis.

    Costs ``m`` products with ``a``. With the last 8 sub-steps' ``Δv`` as the basis it starts CG far closer than
    the polynomial extrapolation of ``integrator.WARM_START_ORDER`` (which lies in that span): tissue seeds
    2 / 4 need ~450 / ~500 CG iterations and 11–12 / 14–15 factorisations instead of 733 / 685 and 17 / 21.
    ``fallback`` is returned if the small system is singular or the result is not finite.
    """
    guess = galerkin_guess_and_product(a, b, basis)
    return fallback if guess is None else guess[0]


def galerkin_guess_and_product(a, b: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`galerkin_guess` ``x`` and its product ``a x = (a Q) y`` from the block product the guess needs
    anyway, which saves CG its initial product; ``None`` if the small system is singular or not finite."""
    q, _ = np.linalg.qr(basis)
    aq = a @ q  # one block product (operator.RotatedStiffness.free_matvec takes [n, m])
    g = q.T @ aq
    try:
        y = np.linalg.solve(0.5 * (g + g.T), q.T @ b)
    except np.linalg.LinAlgError:
        return None
    x = q @ y
    return (x, aq @ y) if np.isfinite(x).all() else None


class StepSolver:
    """Solve ``A x = b`` for a sequence of slowly changing SPD matrices on one sparsity pattern."""

    def __init__(self, rtol: float = 1e-8, max_iter: int = 25, direct_max_dofs: int = DIRECT_MAX_DOFS,
                 refactor_iter: int | None = REFACTOR_ITER, factor_cost: int | None = FACTOR_COST) -> None:
        self.rtol, self.max_iter, self.direct_max = float(rtol), int(max_iter), int(direct_max_dofs)
        if refactor_iter is not None and not 0 < int(refactor_iter) <= self.max_iter:
            raise ValueError(f"StepSolver: refactor_iter must lie in [1, max_iter={self.max_iter}], "
                             f"got {refactor_iter}")
        self.refactor_iter = None if refactor_iter is None else int(refactor_iter)
        if factor_cost is not None and int(factor_cost) < 1:
            raise ValueError(f"StepSolver: factor_cost must be >= 1 (or None: no drift test), got {factor_cost}")
        self.factor_cost = None if factor_cost is None else int(factor_cost)
        self._fewest: int | None = None  # fewest iterations of a solve since the last factorisation
        self._excess = 0  # iterations above that, summed
        self._stale = False
        self._lu = None
        self._perm: np.ndarray | None = None  # the cached factorisation is of A[perm][:, perm] (SymbolicReuse)
        self._symbolic: SymbolicReuse | None = None
        self._chol: CholmodReuse | None = None
        # with node_coords set: the preconditioner is CHOLMOD's float64 Cholesky factor (cholesky.py) in the
        # nested-dissection order; False: SuperLU's float32 LU (SymbolicReuse)
        self.cholmod = True
        self.reuse_ordering = True  # False: SuperLU recomputes the ordering at every factorisation
        # reference coordinates [n / d, d] of the unknowns' nodes (d DOFs per node): nested-dissection ordering
        # (ordering.py) instead of SuperLU's minimum degree; used only with reuse_ordering
        self.node_coords: np.ndarray | None = None
        self._key: float | None = None
        self._rot: np.ndarray | None = None
        self.factorizations = 0
        self.cg_iterations = 0
        self.cholmod_fallbacks = 0  # matrices CHOLMOD refused (not positive definite), factorised by SuperLU

    def _factor(self, a: sp.csc_matrix | LazyMatrix, key: float, rot: np.ndarray | None = None):
        """Cache a factorisation of ``a`` as the preconditioner: CHOLMOD's float64 Cholesky factor where it
        applies (:meth:`_factor_cholmod`), else SuperLU's single-precision LU (cheaper than float64; CG in
        float64 still converges to ``rtol``)."""
        m = assembled(a)
        if self._factor_cholmod(m):
            self._lu, self._perm, self._key, self._rot, self._stale = self._chol, None, key, rot, False
            self._fewest, self._excess = None, 0
            self.factorizations += 1
            return self._lu
        if self.reuse_ordering and self._symbolic is None and self.node_coords is not None:
            block = m.shape[0] // self.node_coords.shape[0]
            if block * self.node_coords.shape[0] == m.shape[0]:
                order = nested_dissection(self.node_coords, node_graph(m, block))
                self._symbolic = SymbolicReuse(m, order=dof_order(order, block))
        if self.reuse_ordering and self._symbolic is not None and self._symbolic.matches(m):
            lu32, self._perm = self._symbolic.factorize(m)
        else:
            lu32, self._perm = factorize(m.astype(np.float32)), None
            self._symbolic = SymbolicReuse(m, lu32)
        self._lu, self._key, self._rot, self._stale = lu32, key, rot, False
        self._fewest, self._excess = None, 0
        self.factorizations += 1
        return self._lu

    def _factor_cholmod(self, m: sp.csc_matrix) -> bool:
        """Factorise ``m`` with CHOLMOD (``cholmod`` and ``reuse_ordering`` on, ``node_coords`` set); ``False``
        if not used or ``m`` is not numerically positive definite (SuperLU then factorises it)."""
        if not (self.cholmod and self.reuse_ordering and self.node_coords is not None):
            return False
        if self._chol is None or not self._chol.matches(m):
            block = m.shape[0] // self.node_coords.shape[0]
            if block * self.node_coords.shape[0] != m.shape[0]:
                return False
            order = nested_dissection(self.node_coords, node_graph(m, block))
            self._chol = CholmodReuse(m, dof_order(order, block))
        try:
            self._chol.factorize(m)
        except ArithmeticError:
            self.cholmod_fallbacks += 1  # not positive definite: SuperLU instead (counted, never silent)
            return False
        return True

    def solve(self, a: sp.csc_matrix | LazyMatrix, b: np.ndarray, key: float, reuse: bool = True,
              rot: np.ndarray | None = None, x0: np.ndarray | None = None,
              basis: np.ndarray | None = None) -> np.ndarray:
        """Solution of ``a x = b``; ``key`` (the step length) invalidates the cached factorisation.

        ``a`` is a sparse matrix or a :class:`~ltsgns_pyro.scenes.operator.LazyMatrix` (matrix-free
        products; assembled only for a factorisation or a direct solve).

        ``rot [n, d, d]``: optional per-node rotations of the (whole-node) unknowns, for the corotated
        preconditioner. ``x0``: optional initial guess for CG (e.g. extrapolated from earlier sub-steps);
        the stopping test ``‖b − a x‖ ≤ rtol ‖b‖`` does not depend on it. ``basis [n, m]``: earlier
        solutions; CG then starts from the best approximation in their span (:func:`galerkin_guess`) instead.
        """
        if a.shape[0] <= DENSE_MAX_DOFS:
            return sla.cho_solve(sla.cho_factor(assembled(a).toarray(), check_finite=False), b, check_finite=False)
        if not reuse or a.shape[0] <= self.direct_max:
            return factorize(assembled(a)).solve(b)
        if self._lu is None or self._key != key or self._stale:
            self._factor(a, key, rot)
        start = self.cg_iterations
        ax0 = None
        if basis is not None and basis.shape[1] >= 2:
            guess = galerkin_guess_and_product(a, b, basis)
            if guess is not None:
                x0, ax0 = guess
        x, ok = self._pcg(a, b, rot, x0, ax0)
        if not ok:  # stale preconditioner: refactorise and iterate again; float64 direct solve as last resort
            self._factor(a, key, rot)
            x, ok = self._pcg(a, b, rot, x0)
            if not ok:
                x = factorize(assembled(a)).solve(b)
        # the preconditioner has drifted: refactorise before the next solve (see REFACTOR_ITER and FACTOR_COST)
        its = self.cg_iterations - start
        self._fewest = its if self._fewest is None else min(self._fewest, its)
        self._excess += its - self._fewest
        drift = self.factor_cost is not None and self._excess >= self.factor_cost
        self._stale = drift or (self.refactor_iter is not None and its > self.refactor_iter)
        return x

    def _preconditioner(self, rot: np.ndarray | None):
        lu32, perm = self._lu, self._perm

        def lu_solve(r: np.ndarray) -> np.ndarray:
            if isinstance(lu32, CholmodReuse):
                return lu32.solve(r)
            if perm is None:
                return lu32.solve(r.astype(np.float32)).astype(np.float64)
            x = np.empty_like(r)
            x[perm] = lu32.solve(r[perm].astype(np.float32))
            return x

        if rot is None or self._rot is None:
            return lu_solve
        q = np.matmul(rot, np.swapaxes(self._rot, 1, 2))  # rotation since the factorisation, per node
        # block-diagonal Q and Qᵀ as BSR matrices: a product is 2.5x cheaper than the batched 3x3 matmul
        n, d = q.shape[0], q.shape[1]
        blocks = (np.arange(n), np.arange(n + 1))
        qm = sp.bsr_matrix((q, *blocks), shape=(n * d, n * d))
        qtm = sp.bsr_matrix((np.swapaxes(q, 1, 2), *blocks), shape=(n * d, n * d))

        def apply(r: np.ndarray) -> np.ndarray:
            return qm @ lu_solve(qtm @ r)

        return apply

    def _pcg(self, a: sp.csc_matrix | LazyMatrix, b: np.ndarray, rot: np.ndarray | None = None,
             x0: np.ndarray | None = None, ax0: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
        """Conjugate gradients preconditioned with the cached factorisation; ``(x, converged)``. ``ax0``: the
        product ``a x0`` when known (:func:`galerkin_guess_and_product`)."""
        lu = self._preconditioner(rot)
        bn = np.linalg.norm(b)
        if bn == 0.0:
            return np.zeros_like(b), True
        x = lu(b) if x0 is None else np.array(x0, dtype=np.float64)
        r = b - (a @ x if x0 is None or ax0 is None else ax0)
        tol = self.rtol * bn
        if np.linalg.norm(r) <= tol:
            return x, True
        z = lu(r)
        p = z.copy()
        rz = r @ z
        for _ in range(self.max_iter):
            ap = a @ p
            alpha = rz / (p @ ap)
            x += alpha * p
            r -= alpha * ap
            self.cg_iterations += 1
            if np.linalg.norm(r) <= tol:  # test before preconditioning: the converged step needs no solve
                return x, True
            z = lu(r)
            rz_new = r @ z
            p = z + (rz_new / rz) * p
            rz = rz_new
        return x, False
