"""Effects a scene can declare (docs/spec.md §1); ``registry.py`` maps their names to these classes.

Every effect is a small class, vectorised over its elements or nodes. The simulator calls only the hooks
an effect overrides:

* ``assemble(ctx, x, v, t1, h, A, rhs)`` adds its share to the linearly implicit backward-Euler system
  ``(M + h D + h² K) Δv = h (f − D v − h K v)`` (matrix data ``A`` on the shared sparsity pattern,
  right-hand side ``rhs``), evaluated at the start of the sub-step for the end time ``t1``;
* ``constrained_nodes()`` / ``target(t)``: prescribed positions (fixed or kinematic nodes);
* ``begin_step(x, v, h, t1)`` / ``refine(x1, v1, t1, h) -> bool``: effects that are re-linearised
  within a sub-step (contact): the step is re-solved while any ``refine`` returns True;
* ``max_speed()``: the speed of a kinematic object, for automatic sub-stepping;
* ``track(t)``: positions of a kinematic object to record (collider mesh, gripper).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import scipy.sparse as sp

from .elasticity import _polar_3d
from .elements import shared_element_model
from .operator import RotatedStiffness

if TYPE_CHECKING:
    from .scene import Scene
    from .system import SystemContext


class Effect:
    """Base class; subclasses set ``name`` and override the hooks they need."""

    name: ClassVar[str] = "effect"
    order: ClassVar[int] = 0  # assembly order: damping (10) needs the stiffness and mass of this sub-step

    def __init__(self, scene: Scene, ctx: SystemContext) -> None:
        self.scene = scene
        self.ctx = ctx

    def assemble(self, ctx, x, v, t1, h, A, rhs) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def constrained_nodes(self) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def target(self, t: float) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def begin_step(self, x: np.ndarray, v: np.ndarray, h: float, t1: float) -> None:  # pragma: no cover
        raise NotImplementedError

    def refine(self, x1: np.ndarray, v1: np.ndarray, t1: float, h: float) -> bool:  # pragma: no cover
        raise NotImplementedError

    def max_speed(self) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def track(self, t: float) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


def overrides(effect: Effect, hook: str) -> bool:
    """True if the effect's class implements ``hook`` (the simulator calls nothing else)."""
    return getattr(type(effect), hook) is not getattr(Effect, hook)


class Elasticity(Effect):
    """Corotational elasticity: P1 (plane-stress triangles, tetrahedra; ``elasticity.py``) or P2 tetrahedra
    with mean-dilatation volumetric term (``quadratic.py``), chosen by the cell width.

    P2 with ``ctx.matrix_free`` (the default) does not add ``h² K`` to the data array: it leaves the
    matrix-free :class:`~ltsgns_pyro.scenes.operator.RotatedStiffness` in ``ctx.k_operator`` and its
    coefficient in ``ctx.k_coef`` (the integrator solves with products and assembles ``K`` only when the
    linear solver refactorises).
    """

    name = "elasticity"

    def __init__(self, scene: Scene, ctx: SystemContext) -> None:
        super().__init__(scene, ctx)
        self.model = shared_element_model(scene.nodes, scene.cells, scene.youngs_modulus, scene.poisson_ratio)
        ctx.has_elasticity = True
        cells = self.model.cells
        ne, a = cells.shape
        # node-element incidence: Σ of the rotations of a node's elements as one sparse product
        self._incidence = sp.csr_matrix((np.ones(cells.size), (cells.ravel(), np.repeat(np.arange(ne), a))),
                                        shape=(ctx.num_nodes, ne))
        self._kron_scatter = None
        if hasattr(self.model, "stiffness_rotated"):  # P2: tangents in ((i,l),(a,b)) order, scattered as a CSR product
            d = ctx.dim
            dest = ctx.pattern.map.reshape(ne, a, d, a, d).transpose(0, 2, 4, 1, 3).ravel()
            self._kron_scatter = sp.csr_matrix((np.ones(dest.size), (dest, np.arange(dest.size))),
                                               shape=(ctx.pattern.nnz, dest.size))
        self._operator = None
        if self._kron_scatter is not None:
            self._operator = RotatedStiffness(self.model, ctx.num_nodes, self.stiffness_data)

    def stiffness_data(self, R: np.ndarray) -> np.ndarray:
        """CSR data (on ``ctx.pattern``) of the tangent stiffness ``Σ_e R K₀ Rᵀ`` at element rotations ``R``."""
        if self._kron_scatter is not None:
            return self._kron_scatter @ self.model.stiffness_rotated(R).ravel()
        return self.ctx.pattern.assemble(self.model.stiffness_blocks(R))

    def assemble(self, ctx, x, v, t1, h, A, rhs) -> None:
        fe, R = self.model.forces_and_rotations(x.reshape(-1, ctx.dim))
        if ctx.dim == 3:  # per-node rotations for the corotated preconditioner (solver.py)
            ctx.node_rotations = _polar_3d((self._incidence @ R.reshape(-1, 9)).reshape(-1, 3, 3))
        if self._operator is not None and ctx.matrix_free:
            self._operator.update(R)
            kv = self._operator.matvec(v)
            ctx.k_operator, ctx.k_coef, ctx.k_elastic_v = self._operator, ctx.k_coef + h * h, kv
        else:
            kdata = self.stiffness_data(R)
            kv = ctx.pattern.matvec(kdata, v)
            ctx.k_elastic, ctx.k_elastic_v = kdata, kv
            A += (h * h) * kdata
        rhs += h * ctx.pattern.scatter(fe) - (h * h) * kv


class LumpedMass(Effect):
    """Lumped mass: P1 row-sum (``ρ V / (d+1)`` per node), P2 HRZ (corners 1/36, mid-edge nodes 4/27)."""

    name = "lumped_mass"

    def __init__(self, scene: Scene, ctx: SystemContext) -> None:
        super().__init__(scene, ctx)
        ref = shared_element_model(scene.nodes, scene.cells, 1.0, 0.0)
        if not (np.isfinite(scene.density) and scene.density > 0):
            raise ValueError(f"LumpedMass: density must be positive and finite, got {scene.density}")
        share = scene.density * ref.volume[:, None] * ref.lumped_mass_shares()
        m = np.bincount(ref.cells.ravel(), weights=share.ravel(), minlength=ctx.num_nodes)
        ctx.mass = np.repeat(m, ctx.dim)

    def assemble(self, ctx, x, v, t1, h, A, rhs) -> None:
        A[ctx.pattern.dof_diag] += ctx.mass


class RayleighDamping(Effect):
    """Rayleigh damping ``D = α M + β K`` (elastic stiffness of the sub-step), α = β = 0.1 (SOFA)."""

    name = "rayleigh_damping"
    order = 10

    def __init__(self, scene: Scene, ctx: SystemContext, alpha: float = 0.1, beta: float = 0.1) -> None:
        super().__init__(scene, ctx)
        for field_name, val in (("alpha", alpha), ("beta", beta)):
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"RayleighDamping: {field_name} must be finite and >= 0, got {val}")
        self.alpha, self.beta = float(alpha), float(beta)

    def assemble(self, ctx, x, v, t1, h, A, rhs) -> None:
        if self.alpha and ctx.mass is not None:
            A[ctx.pattern.dof_diag] += (h * self.alpha) * ctx.mass
            rhs -= (h * self.alpha) * ctx.mass * v
        if self.beta and ctx.k_elastic_v is not None:
            if ctx.k_elastic is not None:
                A += (h * self.beta) * ctx.k_elastic
            else:  # matrix-free elastic stiffness: the step matrix is A + k_coef K
                ctx.k_coef += h * self.beta
            rhs -= (h * self.beta) * ctx.k_elastic_v


class Gravity(Effect):
    """Constant body force ``m g`` on every node (needs ``lumped_mass`` declared before it)."""

    name = "gravity"

    def __init__(self, scene: Scene, ctx: SystemContext, g: Any = None) -> None:
        super().__init__(scene, ctx)
        if ctx.mass is None:
            raise ValueError("Gravity: needs the 'lumped_mass' effect declared before 'gravity'")
        gvec = np.zeros(ctx.dim) if g is None else np.asarray(g, dtype=np.float64)
        if g is None:
            gvec[1] = -9.81
        if gvec.shape != (ctx.dim,):
            raise ValueError(f"Gravity: g must have {ctx.dim} components, got {gvec.shape}")
        if not np.isfinite(gvec).all():
            raise ValueError(f"Gravity: g must be finite, got {gvec.tolist()}")
        self.force = ctx.mass * np.tile(gvec, ctx.num_nodes)

    def assemble(self, ctx, x, v, t1, h, A, rhs) -> None:
        rhs += h * self.force


class FixedNodes(Effect):
    """Nodes held at their rest positions (zero velocity)."""

    name = "fixed_nodes"

    def __init__(self, scene: Scene, ctx: SystemContext, nodes: Any = "fixed") -> None:
        super().__init__(scene, ctx)
        self.nodes = scene.node_set(nodes)
        self.rest = np.asarray(scene.nodes, dtype=np.float64)[self.nodes]

    def constrained_nodes(self) -> np.ndarray:
        return self.nodes

    def target(self, t: float) -> np.ndarray:
        return self.rest


class KinematicNodes(Effect):
    """Nodes moving with prescribed constant velocity ``X + velocity · (t − start)`` (the gripper)."""

    name = "kinematic_nodes"

    def __init__(self, scene: Scene, ctx: SystemContext, nodes: Any = "gripper", velocity: Any = None,
                 start: float = 0.0) -> None:
        super().__init__(scene, ctx)
        self.nodes = scene.node_set(nodes)
        self.rest = np.asarray(scene.nodes, dtype=np.float64)[self.nodes]
        self.velocity = np.zeros(ctx.dim) if velocity is None else np.asarray(velocity, dtype=np.float64)
        if self.velocity.shape != (ctx.dim,) or not np.isfinite(self.velocity).all():
            raise ValueError(f"KinematicNodes: velocity must have {ctx.dim} finite components, got {self.velocity}")
        self.start = float(start)

    def constrained_nodes(self) -> np.ndarray:
        return self.nodes

    def target(self, t: float) -> np.ndarray:
        return self.rest + self.velocity * max(t - self.start, 0.0)

    def max_speed(self) -> float:
        return float(np.linalg.norm(self.velocity))

    def track(self, t: float) -> np.ndarray:
        return self.target(t)
