"""Matrix-free products with the step matrix (SPEC §1 solver facts): the rotated stiffness and lazy matrices.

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
        self.products = 0
        self.assemblies = 0

    def update(self, R: np.ndarray) -> None:
        """Element rotations ``R [Ne, 3, 3]`` (element order of ``model.cells``) of the new sub-step."""
        self._R = R
        self._Rs = np.ascontiguousarray(R[self.order])
        self._Rt = np.ascontiguousarray(np.swapaxes(self._Rs, 1, 2))
        self._data = None

    def matvec(self, p: np.ndarray) -> np.ndarray:
        """``K p`` for a full DOF vector ``p [3N]`` (``(node, dim)`` order)."""
        ne = self._cells.shape[0]
        u = np.matmul(p.reshape(-1, 3)[self._cells], self._Rs)  # rows (Rᵀ p_a)ᵀ
        y = self.model.k0_apply(u.reshape(ne, 30), sorted_order=True).reshape(ne, 10, 3)
        self.products += 1
        return np.bincount(self._dofs, weights=np.matmul(y, self._Rt).ravel(), minlength=self.ndof)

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
