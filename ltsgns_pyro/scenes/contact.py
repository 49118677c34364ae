"""Kinematic rigid disk / sphere colliders (docs/spec.md §1, effects ``disk_contact`` and ``sphere_contact``).

Contact model (frictionless, inelastic, segment-to-collider, solved inside the implicit step):

* **Contact primitives** are the mesh's boundary segments (2D: boundary edges; 3D: edges of the boundary
  faces of the corner mesh). For a segment ``(a, b)`` the closest point to the collider centre ``c`` is
  ``p = (1 − s) x_a + s x_b``, ``s ∈ [0, 1]``, its gap ``g = |p − c(t₁)| − r`` and normal ``n``. This
  covers node contact (``s = 0`` or ``1``) and edge penetration (``0 < s < 1``) alike.
* **Stiff implicit penalty, scaled to the system.** Active segments (``g < 0`` at the current iterate)
  add ``f = −k g_lin(x₁) Jᵀ`` with ``J = [(1 − s) nᵀ, s nᵀ]`` and its tangent ``k JᵀJ`` to the
  backward-Euler system (C1). ``k = κ · diag(A)/h²`` with ``A = M + h D + h² K`` the rest of this
  sub-step's system and ``κ = 10³``, so the contact is ``κ`` times stiffer than what it acts against at
  *every* sub-step length: the residual penetration is ~1/κ of one sub-step's approach, and the contact
  becomes a hard constraint as κ grows, whatever ``h`` is (a fixed penalty becomes soft against
  ``h β K`` as ``h`` shrinks, so the result would depend on the step count).
* **Velocity-consistent.** There is no position projection: the contact only enters the solve for
  ``Δv``, and ``x₁ = x₀ + h v₁``, so every position correction is carried by the velocity (and seen by
  the damping).
* **Active-set Newton iteration.** The step is re-solved (only the contact re-linearised, at the new
  iterate) until the active set is stable and the linearised gaps match the true ones; this catches
  contacts that open or close within the sub-step. A segment stays active while its linearised gap is
  compressive (the true gap of a convex collider lies above its linearisation, so judging by the true
  gap alone would let the active set cycle); it is released when its linearised gap turns positive.
  After ``GROW_ONLY_AFTER`` iterations the active set may only grow, which ends any remaining cycling
  (a segment kept active then holds its node at the surface for that one sub-step).

The collider's mesh (for recording) moves rigidly with its centre.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from .effects import Effect
from .mesh import boundary_segments

if TYPE_CHECKING:
    from .scene import Scene
    from .system import SystemContext

KAPPA = 1e3
RELEASE_TOL = 1e-10  # hysteresis (relative to the shortest edge) so exactly touching segments do not cycle
GROW_ONLY_AFTER = 8  # Newton iterations after which a sub-step's active set only grows (no cycling)
GAP_TOL = 1e-6  # relative to the shortest edge: linearisation accuracy that ends the Newton iteration


def segment_gaps(points: np.ndarray, segments: np.ndarray, center: np.ndarray,
                 radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest-point gaps of ``segments [S, 2]`` of ``points [N, d]`` to a ball.

    Returns ``(g [S], s [S], n [S, d])``: signed gap ``|p − c| − r`` of the segment point ``p`` closest to
    the centre, its parameter ``s ∈ [0, 1]`` and the outward normal at ``p``.
    """
    xa, xb = points[segments[:, 0]], points[segments[:, 1]]
    e = xb - xa
    s = np.clip(np.einsum("si,si->s", center - xa, e) / np.maximum(np.einsum("si,si->s", e, e), 1e-300), 0.0, 1.0)
    rel = xa + s[:, None] * e - center
    dist = np.linalg.norm(rel, axis=1)
    return dist - radius, s, rel / np.maximum(dist, 1e-300)[:, None]


class DiskContact(Effect):
    """A kinematic disk (2D) moving at constant velocity: stiff implicit segment penalty (C1)."""

    name = "disk_contact"
    order = 20  # after mass, stiffness and damping: the penalty scale reads this sub-step's diag(A)
    dim = 2

    def __init__(self, scene: Scene, ctx: SystemContext, radius: float, center: Any, velocity: Any,
                 kappa: float = KAPPA, nodes: Any = None, mesh: Any = None) -> None:
        super().__init__(scene, ctx)
        cls = type(self).__name__
        if ctx.dim != self.dim:
            raise ValueError(f"{cls}: needs a {self.dim}D scene, got {ctx.dim}D")
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"{cls}: radius must be positive and finite, got {radius}")
        if not (np.isfinite(kappa) and kappa > 0):
            raise ValueError(f"{cls}: kappa must be positive and finite, got {kappa}")
        self.radius, self.kappa = float(radius), float(kappa)
        self.center = np.asarray(center, dtype=np.float64).reshape(self.dim)
        self.velocity = np.asarray(velocity, dtype=np.float64).reshape(self.dim)
        for field_name, val in (("center", self.center), ("velocity", self.velocity)):
            if not np.isfinite(val).all():
                raise ValueError(f"{cls}: {field_name} must be finite, got {val.tolist()}")
        segs = boundary_segments(scene.cells, self.dim)
        if nodes is not None:
            keep = np.isin(segs, scene.node_set(nodes)).all(axis=1)
            segs = segs[keep]
        self.segments = segs
        self.mesh = np.zeros((1, self.dim)) if mesh is None else np.asarray(mesh, dtype=np.float64)
        d = self.dim
        # pattern indices of the node-pair blocks [S, 2, 2, d, d] (a,a) (a,b) (b,a) (b,b)
        pairs = np.stack([segs[:, [0, 0]], segs[:, [0, 1]], segs[:, [1, 0]], segs[:, [1, 1]]], 1).reshape(-1, 2)
        self._blocks = ctx.pattern.block_indices(pairs[:, 0], pairs[:, 1]).reshape(-1, 2, 2, d, d)
        self._dofs = (segs[:, :, None] * d + np.arange(d)).reshape(-1, 2 * d)
        self._x_lin: np.ndarray | None = None
        self._active = np.zeros(segs.shape[0], dtype=bool)
        self._pred: np.ndarray | None = None
        self.iterations = 0

    def center_at(self, t: float) -> np.ndarray:
        return self.center + self.velocity * t

    def gaps(self, x: np.ndarray, t: float) -> np.ndarray:
        """Signed gaps ``|x − c(t)| − r`` of all mesh nodes (negative = penetration)."""
        return np.linalg.norm(np.asarray(x, dtype=np.float64).reshape(-1, self.dim) - self.center_at(t), axis=1) \
            - self.radius

    def segment_gaps(self, x: np.ndarray, t: float) -> np.ndarray:
        """Signed gaps of the boundary segments (their closest points) at time ``t``."""
        return segment_gaps(np.asarray(x, dtype=np.float64).reshape(-1, self.dim), self.segments,
                            self.center_at(t), self.radius)[0]

    def begin_step(self, x: np.ndarray, v: np.ndarray, h: float, t1: float) -> None:
        """Linearise at the predictor ``x + h v``; active = its penetrating segments."""
        self._x_lin = x + h * v
        self._active = self.segment_gaps(self._x_lin, t1) < 0.0
        self.iterations = 0

    def assemble(self, ctx, x, v, t1, h, A, rhs) -> None:
        act = np.flatnonzero(self._active)
        self._pred = None
        if act.size == 0:
            return
        d = self.dim
        pts = self._x_lin.reshape(-1, d)
        g, s, n = segment_gaps(pts, self.segments[act], self.center_at(t1), self.radius)
        w = np.stack([1.0 - s, s], 1)  # [a, 2]
        jac = (w[:, :, None] * n[:, None, :]).reshape(-1, 2 * d)  # J = [(1-s) n, s n]
        dofs = self._dofs[act]
        diag = A[ctx.pattern.dof_diag][dofs].max(axis=1)
        k = self.kappa * diag / (h * h)
        x_free = (x + h * v)[dofs]
        g0 = g + np.einsum("aj,aj->a", jac, x_free - self._x_lin[dofs])  # linearised gap at Δv = 0
        self._pred = (act, g0, jac, x_free)
        kjj = (h * h) * k[:, None, None] * jac[:, :, None] * jac[:, None, :]  # [a, 2d, 2d]
        blocks = kjj.reshape(-1, 2, d, 2, d).transpose(0, 1, 3, 2, 4)
        np.add.at(A, self._blocks[act].ravel(), blocks.ravel())
        np.add.at(rhs, dofs.ravel(), (-h * (k * g0)[:, None] * jac).ravel())

    def refine(self, x1: np.ndarray, v1: np.ndarray, t1: float, h: float) -> bool:
        """Re-linearise at the new iterate ``x₁``; ``True`` if the step must be solved again (the active set
        changed, or the linearised gaps of the active segments miss the true ones by more than
        ``GAP_TOL · shortest edge``)."""
        self.iterations += 1
        g = self.segment_gaps(x1, t1)
        active = g < 0.0
        mismatch = 0.0
        if self._pred is not None:
            act, g0, jac, x_free = self._pred
            g_lin = g0 + np.einsum("aj,aj->a", jac, x1[self._dofs[act]] - x_free)
            mismatch = float(np.abs(g_lin - g[act]).max())
            # compressive in this solve: stays active (g is convex in x); released only when clearly separating
            active[act[g_lin < RELEASE_TOL * self.ctx.min_edge]] = True
        if self.iterations >= GROW_ONLY_AFTER:  # guarantee termination: the active set may only grow now
            active |= self._active
        changed = bool((active != self._active).any()) or mismatch > GAP_TOL * self.ctx.min_edge
        self._x_lin = x1.copy()
        self._active = active
        return changed

    def max_speed(self) -> float:
        return float(np.linalg.norm(self.velocity))

    def track(self, t: float) -> np.ndarray:
        return self.center_at(t) + self.mesh


class SphereContact(DiskContact):
    """A kinematic sphere (3D) moving at constant velocity; same model as :class:`DiskContact`."""

    name = "sphere_contact"
    dim = 3
