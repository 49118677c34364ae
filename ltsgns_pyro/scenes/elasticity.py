"""Corotational linear P1 elasticity, vectorised over elements (docs/spec.md §1, effect ``Elasticity``).

Triangles are plane stress (unit thickness), tetrahedra are 3D. With the deformation gradient
``F = Σ_a x_a g_aᵀ`` (``g_a`` the constant P1 shape-function gradients) and its polar decomposition
``F = R S``, the element energy is the corotated linear energy

    Ψ(F) = V [ μ ‖F − R‖² + λ/2 (tr(RᵀF) − d)² ]                                   (E1)

whose exact gradient is the first Piola stress ``P = 2μ (F − R) + λ (tr(RᵀF) − d) R`` (E2), i.e. the
linear-elastic stress of the unrotated strain ``S − I`` rotated back by ``R`` — the same force as SOFA's
corotational ``f = −R K₀ (Rᵀx − X)``. The tangent used by the integrator is the warped stiffness
``K_e = R K₀ Rᵀ`` (E3), per node pair ``K_ab = V [μ (g_a·g_b) I + μ h_b h_aᵀ + λ h_a h_bᵀ]`` with
``h = R g``: symmetric, positive semidefinite, exact at any rigidly rotated rest state.
Plane stress uses ``λ* = E ν / (1 − ν²)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def lame_parameters(youngs_modulus: float, poisson_ratio: float, dim: int) -> tuple[float, float]:
    """Lamé ``(λ, μ)`` for 3D (``dim=3``) or plane stress (``dim=2``, ``λ* = Eν/(1−ν²)``).

    Raises ``ValueError`` naming the value when ``E ≤ 0`` or ``ν`` lies outside ``(−1, 0.5)`` (3D) or
    ``(−1, 1)`` (plane stress).
    """
    E, nu = float(youngs_modulus), float(poisson_ratio)
    if not np.isfinite(E) or E <= 0:
        raise ValueError(f"Elasticity: Young's modulus must be positive and finite, got E={E}")
    hi = 0.5 if dim == 3 else 1.0
    if not np.isfinite(nu) or not -1.0 < nu < hi:
        kind = "3D" if dim == 3 else "plane stress"
        raise ValueError(f"Elasticity: Poisson's ratio nu={nu} outside the valid range (-1, {hi}) for {kind}")
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)) if dim == 3 else E * nu / (1.0 - nu * nu)
    return lam, mu


def _det(m: np.ndarray) -> np.ndarray:
    """Determinants of a batch of 2×2 or 3×3 matrices (explicit formulas, faster than LAPACK here)."""
    if m.shape[-1] == 2:
        return m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    return (
        m[:, 0, 0] * (m[:, 1, 1] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 1])
        - m[:, 0, 1] * (m[:, 1, 0] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 0])
        + m[:, 0, 2] * (m[:, 1, 0] * m[:, 2, 1] - m[:, 1, 1] * m[:, 2, 0])
    )


def scatter_nodes(cells: np.ndarray, fe: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Sum element nodal vectors ``fe [Ne, a, d]`` into a ``shape = [N, d]`` array."""
    out = np.zeros(shape)
    np.add.at(out, cells, fe)
    return out


def orient_and_check(nodes: np.ndarray, cells: np.ndarray, rel_tol: float = 1e-10) -> np.ndarray:
    """Return ``cells`` with positive orientation; raise ``ValueError`` for degenerate elements.

    An element is degenerate when ``|det(Dm)| ≤ rel_tol · (longest edge)^d`` (zero area / volume).
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    cells = np.array(cells, dtype=np.int64)
    d = nodes.shape[1]
    if cells.ndim != 2 or cells.shape[1] != d + 1:
        raise ValueError(f"Elasticity: expected [*, {d + 1}] cells for a {d}D mesh, got {cells.shape}")
    dm = np.swapaxes(nodes[cells[:, 1:]] - nodes[cells[:, :1]], 1, 2)
    det = _det(dm)
    edge = np.linalg.norm(dm, axis=1).max(axis=1)
    bad = np.flatnonzero(np.abs(det) <= rel_tol * edge**d)
    if bad.size:
        kind = "triangle" if d == 2 else "tetrahedron"
        measure = "area" if d == 2 else "volume"
        raise ValueError(
            f"Elasticity: degenerate (zero-{measure}) {kind} {int(bad[0])} with nodes "
            f"{cells[bad[0]].tolist()} ({bad.size} degenerate element(s) in total)"
        )
    neg = det < 0
    cells[neg] = cells[neg][:, [0, 2, 1] + list(range(3, d + 1))]
    return cells


# cofactor matrix of a row-major 3×3 matrix r (flat index 3i + j): C = r[_P] r[_Q] − r[_S] r[_T] (= det(r) r⁻ᵀ)
_P, _Q = np.array([4, 5, 3, 7, 8, 6, 1, 2, 0]), np.array([8, 6, 7, 2, 0, 1, 5, 3, 4])
_S, _T = np.array([5, 3, 4, 8, 6, 7, 2, 0, 1]), np.array([7, 8, 6, 1, 2, 0, 4, 5, 3])


def _polar_3d(F: np.ndarray, iterations: int = 30, tol: float = 1e-13) -> np.ndarray:
    """Rotation of ``F = R S`` by the scaled Newton iteration ``R ← ½(γR + γ⁻¹R⁻ᵀ)`` (Higham), batched.

    Requires ``det F > 0`` (the integrator rejects any state violating it); converges quadratically: the
    error after an update of size ``δ`` is about ``δ²/2``, so the loop stops once ``δ² < tol`` (one update
    fewer than testing ``δ < tol``). The 9 entries are held as ``[9, Ne]`` rows, so every operation is one
    vectorised pass over the elements (faster than per-element cross products).
    """
    n = F.shape[0]
    r = np.ascontiguousarray(F.reshape(n, 9).T)
    for _ in range(iterations):
        cof = r[_P] * r[_Q] - r[_S] * r[_T]
        det = r[0] * cof[0] + r[1] * cof[1] + r[2] * cof[2]
        g = np.cbrt(np.abs(det))  # 1/γ
        new = (0.5 / g) * r + (0.5 * g / det) * cof
        delta = float(np.abs(new - r).max())
        r = new
        if delta * delta < tol:
            break
    return np.ascontiguousarray(r.T).reshape(n, 3, 3)


@dataclass
class CorotationalP1:
    """Per-element reference data and the vectorised force / stiffness kernels (E1–E3)."""

    cells: np.ndarray  # [Ne, d+1]
    volume: np.ndarray  # [Ne]
    grads: np.ndarray  # [Ne, d+1, d] shape-function gradients g_a
    lam: float
    mu: float
    _k_iso: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def build(cls, nodes: np.ndarray, cells: np.ndarray, youngs_modulus: float, poisson_ratio: float):
        """Precompute reference volumes and gradients; validates material and mesh."""
        nodes = np.asarray(nodes, dtype=np.float64)
        d = nodes.shape[1]
        lam, mu = lame_parameters(youngs_modulus, poisson_ratio, d)
        cells = orient_and_check(nodes, cells)
        dm = np.swapaxes(nodes[cells[:, 1:]] - nodes[cells[:, :1]], 1, 2)  # columns X_k - X_0
        inv = np.linalg.inv(dm)  # rows are g_1..g_d
        grads = np.concatenate([-inv.sum(axis=1, keepdims=True), inv], axis=1)
        volume = _det(dm) / (2.0 if d == 2 else 6.0)
        return cls(cells, volume, grads, lam, mu)

    @property
    def dim(self) -> int:
        return int(self.grads.shape[2])

    def deformation_gradient(self, x: np.ndarray) -> np.ndarray:
        """``F [Ne, d, d] = Σ_a x_a g_aᵀ``."""
        return np.matmul(np.swapaxes(x[self.cells], 1, 2), self.grads)

    def jacobians(self, x: np.ndarray) -> np.ndarray:
        """``J = det F`` per element (positive iff the element is not inverted)."""
        return _det(self.deformation_gradient(x))

    @staticmethod
    def rotations(F: np.ndarray) -> np.ndarray:
        """Rotation factor ``R`` of the polar decomposition ``F = R S`` (closed form in 2D, SVD in 3D)."""
        if F.shape[-1] == 2:
            th = np.arctan2(F[:, 1, 0] - F[:, 0, 1], F[:, 0, 0] + F[:, 1, 1])
            c, s = np.cos(th), np.sin(th)
            return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
        return _polar_3d(F)

    def lumped_mass_shares(self) -> np.ndarray:
        """``[Ne, d+1]`` fraction of each element's mass given to each node (row-sum lumping: ``1/(d+1)``)."""
        return np.full(self.cells.shape, 1.0 / self.cells.shape[1])

    def energy(self, x: np.ndarray) -> float:
        """Total elastic energy (E1)."""
        F = self.deformation_gradient(x)
        R = self.rotations(F)
        tr = np.einsum("eij,eij->e", R, F) - self.dim
        psi = self.mu * ((F - R) ** 2).sum(axis=(1, 2)) + 0.5 * self.lam * tr**2
        return float((self.volume * psi).sum())

    def stress(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First Piola stress ``P [Ne, d, d]`` (E2) and the rotations ``R``."""
        F = self.deformation_gradient(x)
        R = self.rotations(F)
        tr = np.einsum("eij,eij->e", R, F) - self.dim
        return 2.0 * self.mu * (F - R) + (self.lam * tr)[:, None, None] * R, R

    def forces_and_rotations(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Element nodal forces ``[Ne, d+1, d] = −V P g_a`` (E2) and the rotations ``R``."""
        P, R = self.stress(x)
        P *= self.volume[:, None, None]
        return -np.matmul(self.grads, np.swapaxes(P, 1, 2)), R

    def nodal_forces(self, x: np.ndarray) -> np.ndarray:
        """Assembled internal forces ``[N, d] = −∂E/∂x``."""
        return scatter_nodes(self.cells, self.forces_and_rotations(x)[0], x.shape)

    def stiffness_blocks(self, R: np.ndarray | None = None) -> np.ndarray:
        """Element stiffness ``[Ne, (d+1)d, (d+1)d]`` in ``(node, dim)`` order: ``R K₀ Rᵀ`` (E3).

        ``R=None`` gives the small-strain stiffness ``K₀``.
        """
        g = self.grads
        ne, a, d = g.shape
        if self._k_iso is None:  # the rotation-invariant part V μ (g_a·g_b) I, computed once
            gg = np.matmul(g, np.swapaxes(g, 1, 2)) * (self.mu * self.volume)[:, None, None]
            self._k_iso = (gg[:, :, None, :, None] * np.eye(d)[None, None, :, None, :]).reshape(
                ne, a * d, a * d)
        h = (g if R is None else np.matmul(g, np.swapaxes(R, 1, 2))).reshape(ne, a * d)  # h_a = R g_a
        outer = (h * self.volume[:, None])[:, :, None] * h[:, None, :]  # [(a,i),(b,j)] = V h_ai h_bj
        k = self.lam * outer
        k += self.mu * outer.reshape(ne, a, d, a, d).transpose(0, 3, 2, 1, 4).reshape(ne, a * d, a * d)
        k += self._k_iso
        return k
