"""Corotational quadratic (P2, 10-node) tetrahedra with a mean-dilatation volumetric term (docs/spec.md §1, tissue).

Linear tetrahedra lock in bending (a one- or few-element-thick flap is several times too stiff) and, as
ν → 0.5, also volumetrically. This element removes both:

* **P2 displacements** (4 corner + 6 mid-edge nodes, edge order 01, 02, 03, 12, 13, 23) represent the
  linear strain variation of bending exactly, so one element through the thickness bends correctly;
* **selective integration** (a P2/P0 mixed element): the deviatoric-plus-shear part
  ``μ (∇u : ∇u + ∇u : ∇uᵀ)`` is integrated with the 4-point degree-2 rule (exact for straight P2), the
  volumetric part ``λ (div u)²`` with the element-mean dilatation (the 1-point rule, exact for the mean of
  the linear ``div u``). P2/P0 is inf-sup stable, so the element stays accurate as ν → 0.5.

Small-strain stiffness ``K₀`` per element (Q1)::

    K₀[(a,i),(b,j)] = Σ_q w_q V [μ δ_ij ∇N_a·∇N_b + μ ∂_j N_a ∂_i N_b] + λ V ∂̄_i N_a ∂̄_j N_b

Corotation (as SOFA's element-wise corotational FEM): ``R`` is the rotation of the element-mean deformation
gradient ``F̄ = F(centroid)`` (exact mean: F is linear in a straight P2 element), the force is
``f_e = −R K₀ (Rᵀ x_e − X_e)`` (Q2) and the tangent ``K_e = R K₀ Rᵀ`` (Q3): zero force and exact tangent
at any rigidly rotated rest state. Lumped mass: HRZ (diagonal-scaled consistent mass), corner nodes
``1/36`` and mid-edge nodes ``4/27`` of the element mass (row-sum lumping would give negative corner masses).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .elasticity import CorotationalP1, _det, _polar_3d, lame_parameters, scatter_nodes

EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
_A, _B = 0.5854101966249685, 0.1381966011250105
QUAD_POINTS = np.array([[_A, _B, _B, _B], [_B, _A, _B, _B], [_B, _B, _A, _B], [_B, _B, _B, _A]])  # barycentric
HRZ_SHARE = np.array([1 / 36] * 4 + [4 / 27] * 6)
# k0_groups: members of a group share one K₀ to this relative tolerance; above MAX_K0_GROUPS, one group per element
K0_GROUP_RTOL = 1e-12
MAX_K0_GROUPS = 64
# reorienting a tet swaps corners 1 and 2; this permutes the 10 node columns consistently
_SWAP12 = [0, 2, 1, 3, 5, 4, 6, 7, 9, 8]


def p2_gradients(grad_l: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Gradients ``[Ne, 10, 3]`` of the P2 shape functions at barycentric point ``bary [4]``.

    ``grad_l [Ne, 4, 3]`` are the (constant) gradients of the barycentric coordinates. Corners:
    ``∇N_i = (4 L_i − 1) ∇L_i``; edge ``ij``: ``∇N_ij = 4 (L_j ∇L_i + L_i ∇L_j)``.
    """
    corner = (4.0 * bary - 1.0)[None, :, None] * grad_l
    edge = [4.0 * (bary[j] * grad_l[:, i] + bary[i] * grad_l[:, j]) for i, j in EDGES]
    return np.concatenate([corner, np.stack(edge, axis=1)], axis=1)


@dataclass
class CorotationalP2:
    """Per-element reference data and the vectorised force / stiffness kernels (Q1–Q3)."""

    cells: np.ndarray  # [Ne, 10]
    volume: np.ndarray  # [Ne]
    rest: np.ndarray  # [Ne, 10, 3] rest positions X_e
    grads_q: np.ndarray  # [4, Ne, 10, 3] shape-function gradients at the quadrature points
    grads_c: np.ndarray  # [Ne, 10, 3] at the centroid (mean dilatation, mean F)
    grads_v: np.ndarray  # [4, Ne, 10, 3] at the corners (Jacobian checks)
    k0: np.ndarray  # [Ne, 30, 30]
    lam: float
    mu: float
    _k0_kron: np.ndarray | None = field(default=None, repr=False)  # K₀ as [Ne, (j,k), (a,b)], see below
    _grads_all: np.ndarray | None = field(default=None, repr=False)
    _groups: tuple | None = field(default=None, repr=False)  # elements sharing one K₀, see k0_groups

    @classmethod
    def build(cls, nodes: np.ndarray, cells: np.ndarray, youngs_modulus: float, poisson_ratio: float):
        """Validate material and mesh (mid-edge nodes must sit at the edge midpoints) and precompute ``K₀``."""
        nodes = np.asarray(nodes, dtype=np.float64)
        cells = np.array(cells, dtype=np.int64)
        if nodes.shape[1] != 3 or cells.ndim != 2 or cells.shape[1] != 10:
            raise ValueError(f"Elasticity: P2 tetrahedra need [N, 3] nodes and [*, 10] cells, got {cells.shape}")
        lam, mu = lame_parameters(youngs_modulus, poisson_ratio, 3)
        oriented = orient_p2(nodes, cells)
        X = nodes[oriented]
        mids = np.stack([0.5 * (X[:, i] + X[:, j]) for i, j in EDGES], axis=1)
        scale = np.linalg.norm(X[:, 1:4] - X[:, :1], axis=2).max(axis=1)
        off = np.linalg.norm(X[:, 4:] - mids, axis=2).max(axis=1)
        if (off > 1e-9 * scale).any():
            e = int(np.argmax(off))
            raise ValueError(f"Elasticity: P2 tetrahedron {e} has a mid-edge node off its edge midpoint (curved "
                             "elements are not supported)")
        p1 = CorotationalP1.build(nodes, oriented[:, :4], 1.0, 0.0)
        gl = p1.grads
        gq = np.stack([p2_gradients(gl, q) for q in QUAD_POINTS])
        gc = p2_gradients(gl, np.full(4, 0.25))
        gv = np.stack([p2_gradients(gl, np.eye(4)[k]) for k in range(4)])
        ne = cells.shape[0]
        V = p1.volume
        k0 = np.zeros((ne, 30, 30))
        for g in gq:
            gg = np.matmul(g, np.swapaxes(g, 1, 2)) * (0.25 * mu * V)[:, None, None]
            k0 += (gg[:, :, None, :, None] * np.eye(3)[None, None, :, None, :]).reshape(ne, 30, 30)
            h = g.reshape(ne, 30)
            outer = (0.25 * mu * V)[:, None, None] * h[:, :, None] * h[:, None, :]
            k0 += outer.reshape(ne, 10, 3, 10, 3).transpose(0, 3, 2, 1, 4).reshape(ne, 30, 30)
        hc = gc.reshape(ne, 30)
        k0 += (lam * V)[:, None, None] * hc[:, :, None] * hc[:, None, :]
        return cls(oriented, V, X, gq, gc, gv, k0, lam, mu)

    @property
    def dim(self) -> int:
        return 3

    def mean_deformation_gradient(self, x: np.ndarray) -> np.ndarray:
        """``F̄ [Ne, 3, 3]``, the element-mean (= centroid) deformation gradient."""
        return np.matmul(np.swapaxes(x[self.cells], 1, 2), self.grads_c)

    def jacobians(self, x: np.ndarray) -> np.ndarray:
        """Smallest ``det F`` per element over the 4 quadrature points, the 4 corners and the centroid."""
        if self._grads_all is None:  # the 9 points' gradients stacked: one product gives all Fᵀ
            g = np.concatenate([self.grads_c, *self.grads_q, *self.grads_v], axis=2)  # [Ne, 10, (p, j)]
            self._grads_all = np.ascontiguousarray(np.swapaxes(g, 1, 2))  # [Ne, (p, j), 10]
        ne = self.cells.shape[0]
        Ft = np.matmul(self._grads_all, x[self.cells])  # [Ne, (p, j), i] = F[i, j] at point p: no transpose copy
        return _det(Ft.reshape(ne * 9, 3, 3)).reshape(ne, 9).min(axis=1)  # det Fᵀ = det F

    def lumped_mass_shares(self) -> np.ndarray:
        """``[Ne, 10]`` fraction of each element's mass given to each node (HRZ lumping)."""
        return np.broadcast_to(HRZ_SHARE, self.cells.shape)

    def rotations_of(self, x: np.ndarray) -> np.ndarray:
        """Element rotations ``R`` of ``F̄ = R S`` (polar decomposition)."""
        return _polar_3d(self.mean_deformation_gradient(x))

    def k0_groups(self) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Elements sorted into groups with the same ``K₀``: ``(order [Ne], bounds [G+1], k0t [G, 30, 30])``.

        Group ``g`` holds the elements ``order[bounds[g]:bounds[g+1]]`` and ``k0t[g]`` is the transposed
        ``K₀`` of its first element; every member's own ``K₀`` equals it to ``K0_GROUP_RTOL`` of ``max |K₀|``
        (a structured mesh: the 6 Kuhn tetrahedra of a box cell, equal up to rounding of the coordinates).
        Products with ``K₀`` are then a few dense GEMMs instead of ``Ne`` small ones. A mesh with more than
        ``MAX_K0_GROUPS`` distinct ``K₀`` is not grouped: ``(arange(Ne), None, k0t [Ne, 30, 30])``.
        """
        if self._groups is None:
            ne = self.k0.shape[0]
            flat = self.k0.reshape(ne, 900)
            scale = float(np.abs(flat).max())
            _, first, inv = np.unique(np.round(flat / scale, 8), axis=0, return_index=True, return_inverse=True)
            inv = inv.ravel()
            close = np.abs(flat - flat[first[inv]]).max(axis=1) <= K0_GROUP_RTOL * scale
            if first.size > MAX_K0_GROUPS or not close.all():
                self._groups = (np.arange(ne), None, np.swapaxes(self.k0, 1, 2).copy())
            else:
                order = np.argsort(inv, kind="stable")
                bounds = np.concatenate([[0], np.cumsum(np.bincount(inv, minlength=first.size))])
                self._groups = (order, bounds, np.swapaxes(self.k0[first], 1, 2).copy())
        return self._groups

    def k0_apply(self, u: np.ndarray, sorted_order: bool = False) -> np.ndarray:
        """``K₀_e u_e`` for ``u [Ne, 30]`` (``(node, dim)`` order), by the groups of :meth:`k0_groups`.

        ``sorted_order=True``: ``u`` and the result are in the groups' element order ``order`` (no gathers).
        """
        order, bounds, k0t = self.k0_groups()
        if bounds is None:  # not grouped: one K₀ per element (order is the identity)
            return np.matmul(u[:, None, :], k0t)[:, 0]
        out = np.empty_like(u)
        for g in range(k0t.shape[0]):
            if sorted_order:
                sl = slice(bounds[g], bounds[g + 1])
                np.matmul(u[sl], k0t[g], out=out[sl])
            else:
                idx = order[bounds[g]:bounds[g + 1]]
                out[idx] = u[idx] @ k0t[g]
        return out

    def forces_and_rotations(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Element nodal forces ``[Ne, 10, 3] = −R K₀ (Rᵀ x_e − X_e)`` (Q2) and the rotations ``R``."""
        R = self.rotations_of(x)
        local = np.matmul(x[self.cells], R) - self.rest  # rows: (Rᵀ x_a)ᵀ − X_aᵀ
        fl = -self.k0_apply(local.reshape(-1, 30)).reshape(-1, 10, 3)
        return np.matmul(fl, np.swapaxes(R, 1, 2)), R

    def nodal_forces(self, x: np.ndarray) -> np.ndarray:
        """Assembled internal forces ``[N, 3]``."""
        return scatter_nodes(self.cells, self.forces_and_rotations(x)[0], x.shape)

    def stiffness_blocks(self, R: np.ndarray | None = None) -> np.ndarray:
        """Element tangents ``[Ne, 30, 30]`` in ``(node, dim)`` order: ``R K₀ Rᵀ`` (Q3); ``R=None`` gives ``K₀``."""
        if R is None:
            return self.k0.copy()
        ne = self.k0.shape[0]
        # two batched 3×3 products on contiguous views (faster than einsum with its transposed copies):
        # rows: k[e, (a,i), :] = Σ_j R_ij K₀[e, (a,j), :]; columns: k[e, :, (b,l)] = Σ_k k[e, :, (b,k)] R_lk
        k = np.matmul(R[:, None], self.k0.reshape(ne, 10, 3, 30))
        k = np.matmul(k.reshape(ne, 300, 3), np.swapaxes(R, 1, 2))
        return k.reshape(ne, 30, 30)

    def stiffness_rotated(self, R: np.ndarray) -> np.ndarray:
        """The tangents ``R K₀ Rᵀ`` of :meth:`stiffness_blocks` as ``[Ne, 9, 100]`` in ``((i,l), (a,b))`` order.

        ``K[(a,i),(b,l)] = Σ_jk (R_ij R_lk) K₀[(a,j),(b,k)]``: one batched ``9×9 · 9×100`` product with the
        Kronecker factor ``R ⊗ R`` (cheaper than two 3×3 passes); the integrator scatters it with a
        matching index map (``effects.Elasticity``).
        """
        ne = self.k0.shape[0]
        if self._k0_kron is None:
            self._k0_kron = np.ascontiguousarray(
                self.k0.reshape(ne, 10, 3, 10, 3).transpose(0, 2, 4, 1, 3).reshape(ne, 9, 100))
        kron = (R[:, :, None, :, None] * R[:, None, :, None, :]).reshape(ne, 9, 9)  # [(i,l),(j,k)]
        return np.matmul(kron, self._k0_kron)


def orient_p2(nodes: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """``cells [Ne, 10]`` with positive corner orientation (swapping corners 1, 2 and their edges)."""
    cells = np.array(cells, dtype=np.int64)
    corners = nodes[cells[:, :4]]
    det = _det(np.swapaxes(corners[:, 1:] - corners[:, :1], 1, 2))
    neg = det < 0
    cells[neg] = cells[neg][:, _SWAP12]
    return cells
