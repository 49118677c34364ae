"""Kinematic rigid disk / sphere colliders (SPEC §1, effects ``disk_contact`` and ``sphere_contact``).

Contact model (frictionless, node-to-collider):

1. **Implicit penalty.** At the start of each sub-step, every mesh node whose gap to the collider at the
   sub-step's *end* time, ``g = |x − c(t₁)| − r``, is negative is active. Each active node gets the
   penalty force ``f = −k g n`` (``n`` the outward normal) and its stiffness ``k n nᵀ`` is linearised into
   the backward-Euler system, so the mesh answers the collider within the same solve.
2. **Projection.** After the solve, any node still inside the collider is projected radially onto its
   surface and its normal velocity relative to the collider is clipped to be non-negative. Penetration
   of recorded nodes is therefore zero up to round-off; the penalty keeps the projection small, so it
   cannot invert elements.

The collider's mesh (for recording) moves rigidly with its centre.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from .effects import Effect

if TYPE_CHECKING:
    from .integrator import SystemContext
    from .scene import Scene


class DiskContact(Effect):
    """A kinematic disk (2D) moving at constant velocity: implicit penalty plus projection."""

    name = "disk_contact"
    dim = 2

    def __init__(self, scene: Scene, ctx: SystemContext, radius: float, center: Any, velocity: Any,
                 stiffness: float | None = None, nodes: Any = None, mesh: Any = None,
                 project: bool = True) -> None:
        super().__init__(scene, ctx)
        if ctx.dim != self.dim:
            raise ValueError(f"{type(self).__name__}: needs a {self.dim}D scene, got {ctx.dim}D")
        if not radius > 0:
            raise ValueError(f"{type(self).__name__}: radius must be positive, got {radius}")
        self.radius = float(radius)
        self.center = np.asarray(center, dtype=np.float64).reshape(self.dim)
        self.velocity = np.asarray(velocity, dtype=np.float64).reshape(self.dim)
        self.nodes = (np.arange(ctx.num_nodes) if nodes is None else scene.node_set(nodes))
        self.stiffness = float(stiffness) if stiffness is not None else 100.0 * scene.youngs_modulus * (
            ctx.min_edge ** (self.dim - 2))
        self.mesh = np.zeros((1, self.dim)) if mesh is None else np.asarray(mesh, dtype=np.float64)
        self.project = bool(project)
        d = self.dim
        self._dofs = (self.nodes[:, None] * d + np.arange(d)).ravel()

    def center_at(self, t: float) -> np.ndarray:
        return self.center + self.velocity * t

    def _gap(self, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.center_at(t)
        rel = x.reshape(-1, self.dim)[self.nodes] - c
        dist = np.linalg.norm(rel, axis=1)
        n = rel / np.maximum(dist, 1e-300)[:, None]
        return dist - self.radius, n, c

    def gaps(self, x: np.ndarray, t: float) -> np.ndarray:
        """Signed gaps ``|x − c(t)| − r`` of the contact nodes (negative = penetration)."""
        return self._gap(np.asarray(x, dtype=np.float64), t)[0]

    def assemble(self, ctx, x, v, t1, h, A, rhs) -> None:
        g, n, _ = self._gap(x, t1)
        act = np.flatnonzero(g < 0.0)
        if act.size == 0:
            return
        d, k = self.dim, self.stiffness
        nn = n[act]
        kc = k * nn[:, :, None] * nn[:, None, :]  # [a, d, d]
        nodes = self.nodes[act]
        A[ctx.pattern.block_index[nodes]] += (h * h) * kc
        dofs = (nodes[:, None] * d + np.arange(d)).ravel()
        va = v[dofs].reshape(-1, d)
        rhs[dofs] += (h * (-k * g[act][:, None] * nn) - (h * h) * np.einsum("aij,aj->ai", kc, va)).ravel()

    def post_step(self, x: np.ndarray, v: np.ndarray, t1: float) -> None:
        if not self.project:
            return
        g, n, c = self._gap(x, t1)
        act = np.flatnonzero(g < 0.0)
        if act.size == 0:
            return
        d = self.dim
        nodes = self.nodes[act]
        X = x.reshape(-1, d)
        V = v.reshape(-1, d)
        X[nodes] = c + self.radius * n[act]
        vn = np.einsum("ai,ai->a", V[nodes] - self.velocity, n[act])
        V[nodes] -= np.minimum(vn, 0.0)[:, None] * n[act]

    def max_speed(self) -> float:
        return float(np.linalg.norm(self.velocity))

    def track(self, t: float) -> np.ndarray:
        return self.center_at(t) + self.mesh


class SphereContact(DiskContact):
    """A kinematic sphere (3D) moving at constant velocity; same model as :class:`DiskContact`."""

    name = "sphere_contact"
    dim = 3
