"""The shared linear-system bookkeeping of the simulator (docs/spec.md §1): sparsity pattern and system context.

:class:`Pattern` is the fixed CSR pattern of all element blocks and nodal diagonal blocks, built once per
scene; :class:`SystemContext` carries the per-scene quantities effects read and write (mass, this
sub-step's stiffness). Both live here, below ``effects``/``contact``/``integrator``, so that ``scenes/``
has no import circle.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

_patterns: OrderedDict[tuple, Pattern] = OrderedDict()


class Pattern:
    """Fixed CSR pattern of the element stiffness blocks plus all nodal diagonal blocks."""

    def __init__(self, cells: np.ndarray, num_nodes: int, dim: int) -> None:
        ndof = num_nodes * dim
        ne, a = cells.shape
        dofs = (cells[:, :, None] * dim + np.arange(dim)).reshape(ne, a * dim)
        lin = (dofs[:, :, None] * ndof + dofs[:, None, :]).ravel()
        nd = np.arange(num_nodes)[:, None, None] * dim
        diag = ((nd + np.arange(dim)[:, None]) * ndof + nd + np.arange(dim)[None, :]).ravel()
        uniq, inv = np.unique(np.concatenate([lin, diag]), return_inverse=True)
        self.ndof, self.nnz, self.dim, self.keys = ndof, uniq.size, dim, uniq
        self.map = inv[: lin.size]
        self.block_index = inv[lin.size:].reshape(num_nodes, dim, dim)
        self.dof_diag = self.block_index[:, np.arange(dim), np.arange(dim)].ravel()
        rows = uniq // ndof
        self.indices = (uniq % ndof).astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=ndof))]).astype(np.int32)
        self.elem_dofs = dofs.ravel()

    @classmethod
    def shared(cls, cells: np.ndarray, num_nodes: int, dim: int) -> Pattern:
        """The pattern of ``cells``, cached for the last few meshes (0.1 s CPU to build for the tissue, whose
        trajectories all share one mesh). Shared between simulators: must not be modified."""
        cells = np.ascontiguousarray(cells)
        key = (cells.shape, str(cells.dtype), cells.tobytes(), int(num_nodes), int(dim))
        pat = _patterns.get(key)
        if pat is None:
            pat = _patterns[key] = cls(cells, num_nodes, dim)
            while len(_patterns) > 4:
                _patterns.popitem(last=False)
        else:
            _patterns.move_to_end(key)
        return pat

    def block_indices(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Data indices ``[n, d, d]`` of the node-pair blocks ``(a_k, b_k)`` (each pair must share an element)."""
        d = self.dim
        rows = (np.asarray(a)[:, None, None] * d + np.arange(d)[:, None]).repeat(d, axis=2)
        cols = (np.asarray(b)[:, None, None] * d + np.arange(d)[None, :]).repeat(d, axis=1)
        key = rows.ravel() * self.ndof + cols.ravel()
        pos = np.minimum(np.searchsorted(self.keys, key), self.nnz - 1)
        if key.size and (self.keys[pos] != key).any():
            raise ValueError("Pattern.block_indices: a node pair does not share an element")
        return pos.reshape(-1, d, d)

    def assemble(self, blocks: np.ndarray) -> np.ndarray:
        """CSR data of ``Σ_e`` element matrices ``[Ne, a d, a d]``."""
        return np.bincount(self.map, weights=blocks.ravel(), minlength=self.nnz)

    def scatter(self, fe: np.ndarray) -> np.ndarray:
        """Assemble element vectors ``[Ne, a, d]`` into a global DOF vector."""
        return np.bincount(self.elem_dofs, weights=fe.ravel(), minlength=self.ndof)

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.ndof, self.ndof))

    def matvec(self, data: np.ndarray, v: np.ndarray) -> np.ndarray:
        return self.matrix(data) @ v

    def submatrix_map(self, rows: np.ndarray, cols: np.ndarray, fmt: str) -> tuple[np.ndarray, sp.spmatrix]:
        """Index map of the ``rows × cols`` block: ``(idx, template)`` with ``template.data = data[idx]``."""
        full = self.matrix(np.arange(1, self.nnz + 1, dtype=np.float64))
        sub = full[rows][:, cols].asformat(fmt)
        idx = np.rint(sub.data).astype(np.int64) - 1
        return idx, sub


@dataclass
class SystemContext:
    """Shared, per-scene quantities effects read and write (mass, this sub-step's stiffness)."""

    dim: int
    num_nodes: int
    pattern: Pattern
    min_edge: float
    mass: np.ndarray | None = None
    has_elasticity: bool = False
    k_elastic: np.ndarray | None = None  # CSR data of this sub-step's elastic stiffness K (assembled path)
    k_elastic_v: np.ndarray | None = None  # K v
    node_rotations: np.ndarray | None = None
    # matrix-free path (P2 elasticity, ``operator.RotatedStiffness``): K is not in the data array A; the step
    # matrix is ``A + k_coef K`` and k_operator gives K p (and K's data on demand)
    matrix_free: bool = True
    k_operator: object | None = None
    k_coef: float = 0.0
