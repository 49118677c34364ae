"""Matrix-free products with the step matrix (docs/spec.md §1 solver facts): the rotated stiffness and lazy matrices.

The implicit step's matrix ``A = M + h D + h² K`` changes every sub-step, but the linear solver
(``solver.StepSolver``) needs it assembled only when it refactorises its preconditioner (a few times per
trajectory); otherwise it needs only products ``A p``. :class:`RotatedStiffness` gives ``K p`` of the
corotational P2 stiffness ``K = Σ_e P_eᵀ R_e K₀_e R_eᵀ P_e`` (``quadratic.py``, Q3) element by element —
gather, rotate, a few dense GEMMs over the elements that share one ``K₀``, rotate back, scatter — and
assembles ``K`` on the shared sparsity pattern only when asked. :class:`LazyMatrix` is the operator
``StepSolver`` accepts in place of a sparse matrix: a product and an ``assembled()`` matrix built on demand.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp


class RotatedStiffness:
    """``K p`` of the corotational P2 stiffness at this sub-step's element rotations, without assembly.

    ``model``: a :class:`~ltsgns_pyro.scenes.quadratic.CorotationalP2`; ``assemble(R)``: the CSR data of
    ``K`` on the pattern (called at most once per :meth:`update`).
    """

    def __init__(self, model, num_nodes: int, assemble: Callable[[np.ndarray], np.ndarray]) -> None:
        order, _, _ = model.k0_groups()
        self.model, self.order, self.ndof = model, order, 3 * num_nodes
        self._cells = model.cells[order]  # elements in the K₀ groups' order: products need no gathers
        self._dofs = (self._cells[:, :, None] * 3 + np.arange(3)).ravel()
        self._assemble = assemble
        self._R = self._Rt = self._Rs = None
        self._data: np.ndarray | None = None
        self._free_key: bytes | None = None
        self._free_ops: tuple[sp.csr_matrix, ...] | None = None  # free_matvec: gathers and scatters
        self._k0_ia: np.ndarray | None = None  # K₀ (groups) in (i, a) order, for _local_block
        self.products = 0
        self.assemblies = 0

    def update(self, R: np.ndarray) -> None:
        """Element rotations ``R [Ne, 3, 3]`` (element order of ``model.cells``) of the new sub-step."""
        self._R = R
        self._Rs = np.ascontiguousarray(R[self.order])
        self._Rt = np.ascontiguousarray(np.swapaxes(self._Rs, 1, 2))
        self._data = None

    def _local(self, u: np.ndarray) -> np.ndarray:
        """Element DOF values ``[Ne·30]`` (groups' element order) → ``R K₀ Rᵀ`` applied per element."""
        ne = self._cells.shape[0]
        u = np.matmul(u.reshape(ne, 10, 3), self._Rs)  # rows (Rᵀ p_a)ᵀ
        y = self.model.k0_apply(u.reshape(ne, 30), sorted_order=True).reshape(ne, 10, 3)
        self.products += 1
        return np.matmul(y, self._Rt).ravel()

    def matvec(self, p: np.ndarray) -> np.ndarray:
        """``K p`` for a full DOF vector ``p [3N]`` (``(node, dim)`` order)."""
        return np.bincount(self._dofs, weights=self._local(p[self._dofs]), minlength=self.ndof)

    def free_matvec(self, free: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """``p_f ↦ (K p)_f`` on the DOFs ``free`` with the other DOFs of ``p`` zero: gathers and scatters as
        sparse 0/1 matrices restricted to ``free`` (no embedding into a full vector; the product is 30 %
        cheaper than :meth:`matvec` for the tissue). Built once per DOF set. ``p_f`` may be a block
        ``[n_free, m]`` (``m`` products at once, ~20 % cheaper than one by one for ``m = 8``)."""
        key = free.tobytes()
        if self._free_key != key:
            pos = np.full(self.ndof, -1)
            pos[free] = np.arange(free.size)
            ops = []
            # element DOFs in (e, a, i) order (single products) and in (e, i, a) order (blocks, see _local_block)
            for dofs in (self._dofs, (self._cells[:, None, :] * 3 + np.arange(3)[None, :, None]).ravel()):
                rows = pos[dofs]
                keep = np.flatnonzero(rows >= 0)
                scatter = sp.csr_matrix((np.ones(keep.size), (rows[keep], keep)), shape=(free.size, dofs.size))
                ops += [scatter.T.tocsr(), scatter]
            self._free_ops = tuple(ops)
            self._free_key = key
        gather, scatter, gather_b, scatter_b = self._free_ops

        def product(pf: np.ndarray) -> np.ndarray:
            if pf.ndim == 1:
                return scatter @ self._local(gather @ pf)
            return scatter_b @ self._local_block(gather_b @ pf)

        return product

    def _local_block(self, u: np.ndarray) -> np.ndarray:
        """:meth:`_local` for ``m`` vectors at once, ``u [Ne·30, m]`` in ``(e, i, a)`` row order → the same
        layout. As ``[Ne, 3, 10 m]`` the rotations are one 3×3 · 3×10m product per element, and ``K₀`` is
        applied with its rows and columns permuted to ``(i, a)`` order."""
        ne, m = self._cells.shape[0], u.shape[1]
        u = np.matmul(self._Rt, u.reshape(ne, 3, 10 * m))  # Rᵀ p_a for all nodes a and columns
        order, bounds, k0t = self.model.k0_groups()
        if self._k0_ia is None:  # K₀ in (i, a) order: [(i,a),(j,b)] = K₀[(a,i),(b,j)]
            perm = (np.arange(10)[None, :] * 3 + np.arange(3)[:, None]).ravel()
            self._k0_ia = np.ascontiguousarray(np.swapaxes(k0t, 1, 2)[:, perm][:, :, perm])
        u = u.reshape(ne, 30, m)
        if bounds is None:
            y = np.matmul(self._k0_ia, u)
        else:
            y = np.empty_like(u)
            for g in range(k0t.shape[0]):
                sl = slice(bounds[g], bounds[g + 1])
                np.matmul(self._k0_ia[g], u[sl], out=y[sl])
        self.products += m
        return np.matmul(self._Rs, y.reshape(ne, 3, 10 * m)).reshape(ne * 30, m)

    def data(self) -> np.ndarray:
        """CSR data of ``K`` on the pattern (assembled once per sub-step, on the first call)."""
        if self._data is None:
            self._data = self._assemble(self._R)
            self.assemblies += 1
        return self._data


class LazyMatrix:
    """A square operator with a product and a matrix assembled on first demand (``StepSolver`` input)."""

    def __init__(self, n: int, matvec: Callable[[np.ndarray], np.ndarray],
                 assemble: Callable[[], sp.spmatrix]) -> None:
        self.shape = (int(n), int(n))
        self._matvec, self._assemble = matvec, assemble
        self._matrix: sp.spmatrix | None = None

    def __matmul__(self, p: np.ndarray) -> np.ndarray:
        return self._matvec(p)

    def assembled(self) -> sp.spmatrix:
        if self._matrix is None:
            self._matrix = self._assemble()
        return self._matrix


def assembled(a) -> sp.spmatrix:
    """``a`` itself if it is a matrix, else its assembled matrix (:class:`LazyMatrix`)."""
    return a.assembled() if isinstance(a, LazyMatrix) else a
