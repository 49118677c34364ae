"""Linearly implicit backward Euler over the declared effects (docs/spec.md §1, integrator).

One sub-step of length ``h`` solves, on the free DOFs only,

    (M + h D + h² K) Δv = h (f(x) − D v − h K v),   v ← v + Δv,   x ← x + h v        (I1)

(one Newton step of implicit Euler, as SOFA's ``EulerImplicitSolver``). Prescribed DOFs get
``Δv = (x_target(t₁) − x)/h − v`` and move to the right-hand side. Contact effects (those with a
``refine`` hook) are re-linearised and the step re-solved until their active set is stable (see
``contact.py``); all other effects are linearised once per sub-step. The sparsity pattern, the CSR index
map of every element-matrix entry and the free/prescribed sub-matrix maps are built once; each sub-step
only fills data arrays (``np.bincount``) and solves the free block with :class:`StepSolver` (CG
preconditioned with a reused SuperLU factorisation). Sub-steps: ``scene.substeps`` if given, else the
larger of ``scene.min_substeps`` (each task's value is chosen by a refinement study, see
``benchmarks/bench_convergence.py``) and the count that moves every kinematic object less than 1/4 of
the shortest edge per sub-step. Every sub-step checks that all element Jacobians are positive and all
positions finite.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import comb

import numpy as np

from .effects import Effect, overrides
from .elements import shared_element_model
from .mesh import min_edge_length
from .operator import LazyMatrix
from .registry import effect_class
from .scene import Scene, SimulationError
from .solver import StepSolver
from .system import Pattern, SystemContext

MAX_CONTACT_ITERATIONS = 30
# Degree of the polynomial extrapolation of Δv giving CG's initial guess: each degree up to 4 cut the CG
# iterations of a tissue trajectory further, with the same solution to the CG tolerance (benchmarks/RESULTS.md).
WARM_START_ORDER = 4
# Basis size of the Galerkin initial guess (solver.galerkin_guess): the best approximation of this sub-step's Δv
# in the span of the last GALERKIN_BASIS sub-steps' Δv (one block product of that many vectors per solve; fewer CG
# iterations and factorisations than the extrapolation on the hard tissue seeds, benchmarks/RESULTS.md).
GALERKIN_BASIS = 8


@dataclass
class SimulationResult:
    """Recorded frames: ``positions [T+1, N, d]``, kinematic ``tracks`` by effect name, ``substeps``."""

    positions: np.ndarray
    tracks: dict[str, np.ndarray] = field(default_factory=dict)
    substeps: int = 1
    min_jacobian: float = np.inf


class Simulator:
    """Builds the scene's declared effects (and only those) and advances them with (I1)."""

    def __init__(self, scene: Scene) -> None:
        nodes = np.asarray(scene.nodes, dtype=np.float64)
        if nodes.ndim != 2 or nodes.shape[1] not in (2, 3):
            raise ValueError(f"{scene.where()}: nodes must be [N, 2] or [N, 3], got {nodes.shape}")
        self.scene = scene
        self.dim, self.num_nodes = nodes.shape[1], nodes.shape[0]
        self.geometry = shared_element_model(nodes, scene.cells, 1.0, 0.0)  # validates mesh, for J checks
        pattern = Pattern.shared(self.geometry.cells, self.num_nodes, self.dim)
        self.ctx = SystemContext(self.dim, self.num_nodes, pattern, min_edge_length(nodes, self.geometry.cells))
        built: list[Effect] = []
        for spec in scene.effects:
            cls = effect_class(spec.name)
            try:
                built.append(cls(scene, self.ctx, **spec.params))
            except TypeError as err:
                raise ValueError(f"effect {spec.name!r}: bad parameters {sorted(spec.params)}: {err}") from err
        self.effects = sorted(built, key=lambda e: e.order)
        self._iterative = [e for e in self.effects if overrides(e, "refine")]
        self._assemblers = [e for e in self.effects if overrides(e, "assemble") and e not in self._iterative]
        self._constraints = [e for e in self.effects if overrides(e, "constrained_nodes")]
        self._tracked = [e for e in self.effects if overrides(e, "track")]
        if not any(overrides(e, "assemble") for e in self.effects):
            raise ValueError(f"{scene.where()}: declares no force effect, nothing to simulate")
        if self.ctx.mass is None:
            raise ValueError(f"{scene.where()}: the implicit integrator needs a 'lumped_mass' effect")

        d = self.dim
        fixed = [e.constrained_nodes() for e in self._constraints]
        allc = np.concatenate(fixed) if fixed else np.zeros(0, dtype=np.int64)
        if np.unique(allc).size != allc.size:
            raise ValueError(f"{scene.where()}: a node is constrained by more than one effect")
        self._cdofs = [(n[:, None] * d + np.arange(d)).ravel() for n in fixed]
        self.kdofs = np.concatenate(self._cdofs) if fixed else np.zeros(0, dtype=np.int64)
        mask = np.ones(pattern.ndof, dtype=bool)
        mask[self.kdofs] = False
        self.free = np.flatnonzero(mask)
        self._ff_idx, self._ff = pattern.submatrix_map(self.free, self.free, "csc")
        self._fk_idx, self._fk = pattern.submatrix_map(self.free, self.kdofs, "csr")

        speeds = [e.max_speed() for e in self.effects if overrides(e, "max_speed")]
        travel = max(speeds, default=0.0) * scene.dt
        auto = int(np.floor(travel / (0.25 * self.ctx.min_edge))) + 1
        self.substeps = int(scene.substeps) if scene.substeps is not None else max(auto, int(scene.min_substeps))
        self.solver = StepSolver()
        self.solver.node_coords = nodes[self.free[:: self.dim] // self.dim]  # nested-dissection ordering
        self.matrix_free = True
        self.warm_start = True  # CG initial guess extrapolated from earlier sub-steps' Δv (see _guess)
        self.warm_start_order = WARM_START_ORDER
        self.galerkin_basis = GALERKIN_BASIS  # 0: the extrapolated guess only (see _basis)
        self._history: list[np.ndarray] = []  # Δv on the free DOFs of the latest sub-steps of length _history_h
        self._history_h: float | None = None
        self.contact_iterations = 0
        self.last_min_jacobian = np.inf
        self.x = nodes.ravel().copy()
        self.v = np.zeros_like(self.x)
        self.t = 0.0

    @property
    def effect_names(self) -> list[str]:
        return [e.name for e in self.effects]

    def positions(self) -> np.ndarray:
        return self.x.reshape(self.num_nodes, self.dim).copy()

    def step(self, h: float, t1: float, frame: int = 0) -> None:
        """One sub-step (I1) ending at time ``t1``; raises :class:`SimulationError` on J ≤ 0 or NaN."""
        x, v = self.x, self.v
        A = np.zeros(self.ctx.pattern.nnz)
        rhs = np.zeros_like(x)
        self.ctx.k_elastic = self.ctx.k_elastic_v = self.ctx.node_rotations = self.ctx.k_operator = None
        self.ctx.k_coef = 0.0
        for e in self._assemblers:
            e.assemble(self.ctx, x, v, t1, h, A, rhs)
        dv = np.zeros_like(x)
        for e, dofs in zip(self._constraints, self._cdofs, strict=True):
            dv[dofs] = (e.target(t1).ravel() - x[dofs]) / h - v[dofs]
        guess = self._guess(h)
        if not self._iterative:
            dv[self.free] = self._solve(A, rhs, dv, h, reuse=True, x0=guess, basis=self._basis(h))
        else:
            for e in self._iterative:
                e.begin_step(x, v, h, t1)
            for _ in range(MAX_CONTACT_ITERATIONS):
                Ai, rhsi = A.copy(), rhs.copy()
                for e in self._iterative:
                    e.assemble(self.ctx, x, v, t1, h, Ai, rhsi)
                dv[self.free] = self._solve(Ai, rhsi, dv, h, reuse=True, x0=guess)
                guess = dv[self.free]  # the next contact iteration starts from this one's solution
                self.contact_iterations += 1
                v1 = v + dv
                if not any([e.refine(x + h * v1, v1, t1, h) for e in self._iterative]):
                    break
        v += dv
        x += h * v
        self.t = t1
        self._remember(h, dv[self.free])
        self.last_min_jacobian = self.check(frame)

    def _guess(self, h: float) -> np.ndarray | None:
        """Initial CG guess for this sub-step's ``Δv_f``: the polynomial of degree ``k − 1`` through the last
        ``k ≤ warm_start_order + 1`` sub-steps of the same length, evaluated one step ahead
        (``Σ_j (−1)^{j+1} C(k, j) Δv_{n−j}``: ``2Δv₁ − Δv₂`` for ``k = 2``); ``None`` (the preconditioner's
        guess) after a change of step length or when disabled. Only CG's starting point: the stopping test
        ``‖b − A x‖ ≤ rtol ‖b‖`` is unchanged, so the solution changes only within the solver tolerance."""
        if not self.warm_start or self._history_h != h or not self._history:
            return None
        hist = self._history
        k = min(len(hist), self.warm_start_order + 1)  # polynomial of degree k-1 through the last k values
        coef = [(-1) ** (j + 1) * comb(k, j) for j in range(1, k + 1)]
        return sum(c * hist[-j] for j, c in enumerate(coef, start=1))

    def _basis(self, h: float) -> np.ndarray | None:
        """``[n_free, m]``: the last ``m ≤ galerkin_basis`` sub-steps' ``Δv_f`` (same step length), for CG's
        Galerkin initial guess (``solver.galerkin_guess``); ``None`` when disabled or fewer than 2 are known."""
        if not (self.warm_start and self.galerkin_basis) or self._history_h != h or len(self._history) < 2:
            return None
        return np.stack(self._history[-self.galerkin_basis:], axis=1)

    def _remember(self, h: float, dv_free: np.ndarray) -> None:
        if self._history_h != h:
            self._history, self._history_h = [], h
        keep = max(self.warm_start_order + 1, self.galerkin_basis) - 1
        self._history = [*self._history[-keep:], dv_free.copy()]

    @property
    def matrix_free(self) -> bool:
        """Solve with matrix-free products of the P2 stiffness (``operator.py``), assembling it only when the
        linear solver refactorises (default); ``False``: assemble the step matrix every sub-step. Always
        ``False`` in a scene with contact effects: their penalty scale reads the assembled ``diag(A)``."""
        return self.ctx.matrix_free

    @matrix_free.setter
    def matrix_free(self, value: bool) -> None:
        self.ctx.matrix_free = bool(value) and not self._iterative

    def _solve(self, A: np.ndarray, rhs: np.ndarray, dv: np.ndarray, h: float, reuse: bool,
               x0: np.ndarray | None = None, basis: np.ndarray | None = None) -> np.ndarray:
        """``Δv`` on the free DOFs: ``A_ff Δv_f = rhs_f − A_fk Δv_k`` (step matrix ``A + k_coef K`` when the
        stiffness is matrix-free)."""
        rot = None
        if self.ctx.node_rotations is not None and reuse:
            rot = self.ctx.node_rotations[self.free[:: self.dim] // self.dim]
        kop = self.ctx.k_operator
        if kop is not None:
            diag = A[self.ctx.pattern.dof_diag]
            # the rest of A is diagonal (mass, damping)? (bit patterns: a −0.0 counts as an entry, conservatively)
            if np.count_nonzero(A.view(np.int64)) == np.count_nonzero(diag.view(np.int64)):
                return self.solver.solve(*self._free_operator(A, diag, rhs, dv), key=h, reuse=reuse, rot=rot, x0=x0,
                                         basis=basis)
            A = A + self.ctx.k_coef * kop.data()  # other couplings in A: assemble the whole step matrix
        b = rhs[self.free]
        if self.kdofs.size:
            self._fk.data = A[self._fk_idx]
            b = b - self._fk @ dv[self.kdofs]
        self._ff.data = A[self._ff_idx]
        return self.solver.solve(self._ff, b, key=h, reuse=reuse, rot=rot, x0=x0, basis=basis)

    def _free_operator(self, A: np.ndarray, diag: np.ndarray, rhs: np.ndarray,
                       dv: np.ndarray) -> tuple[LazyMatrix, np.ndarray]:
        """``(A_ff, b)`` for the step matrix ``diag(d) + c K`` with ``K`` matrix-free: products act on the free DOFs
        (prescribed DOFs zero, ``RotatedStiffness.free_matvec``); the CSC block is assembled only on demand."""
        kop, c, free, n = self.ctx.k_operator, self.ctx.k_coef, self.free, self.ctx.pattern.ndof

        def full(p: np.ndarray) -> np.ndarray:
            return diag * p + c * kop.matvec(p)

        kff, diag_f = kop.free_matvec(free), diag[free]

        def matvec(pf: np.ndarray) -> np.ndarray:  # pf [n_free] or a block [n_free, m]
            return (diag_f if pf.ndim == 1 else diag_f[:, None]) * pf + c * kff(pf)

        def assemble():
            self._ff.data = (A + c * kop.data())[self._ff_idx]
            return self._ff

        b = rhs[free]
        if self.kdofs.size:
            p = np.zeros(n)
            p[self.kdofs] = dv[self.kdofs]
            b = b - full(p)[free]
        return LazyMatrix(free.size, matvec, assemble), b

    def check(self, frame: int) -> float:
        """Raise :class:`SimulationError` naming seed, frame and element if any J ≤ 0 or any NaN."""
        if not np.isfinite(self.x).all() or not np.isfinite(self.v).all():
            raise SimulationError(f"{self.scene.where()}: NaN/Inf in the state at frame {frame}")
        J = self.geometry.jacobians(self.x.reshape(-1, self.dim))
        e = int(np.argmin(J))
        if not J[e] > 0:
            raise SimulationError(
                f"{self.scene.where()}: element {e} inverted (Jacobian J={J[e]:.3g} <= 0) at frame {frame}; "
                "trajectory rejected"
            )
        return float(J[e])

    def settle(self, iterations: int = 8, h: float = 1e3, tol: float | None = None) -> int:
        """Quasi-static pre-load (e.g. gravity sag) by huge implicit steps with the velocity reset.

        With ``h`` large, (I1) becomes a Newton step of ``K Δx = f`` on the free DOFs (with the corotated
        stiffness, not the exact tangent: the increments shrink linearly, not quadratically). Time is not
        advanced. ``tol``: stop once an iteration moves no node coordinate by more than ``tol`` and raise
        :class:`SimulationError` if ``iterations`` do not get there; ``None``: exactly ``iterations`` steps.
        Returns the iterations done.
        """
        for k in range(1, iterations + 1):
            before = self.x.copy() if tol is not None else None
            self.step(h, self.t, frame=0)
            self.v[:] = 0.0
            self._history = []  # Newton increments, not a smooth sequence: no extrapolated guess
            if before is not None and np.abs(self.x - before).max() <= tol:
                return k
        if tol is not None:
            raise SimulationError(f"{self.scene.where()}: the quasi-static settle did not converge to {tol:g} "
                                  f"in {iterations} iterations")
        return iterations

    def run(self, num_steps: int) -> SimulationResult:
        """Record ``num_steps`` frames after the current state."""
        n, s = self.substeps, self.scene.dt / self.substeps
        if n < 1:
            raise ValueError(f"{self.scene.where()}: substeps must be >= 1, got {n}")
        pos = np.empty((num_steps + 1, self.num_nodes, self.dim))
        tracks = {e.name: [e.track(self.t)] for e in self._tracked}
        pos[0] = self.positions()
        jmin = self.check(0)
        t0 = self.t
        for f in range(1, num_steps + 1):
            for k in range(1, n + 1):
                self.step(s, t0 + ((f - 1) * n + k) * s, frame=f)
            jmin = min(jmin, self.last_min_jacobian)  # the state the last sub-step checked
            pos[f] = self.positions()
            for e in self._tracked:
                tracks[e.name].append(e.track(self.t))
        return SimulationResult(pos, {k: np.stack(v) for k, v in tracks.items()}, n, jmin)


def simulate(scene: Scene, num_steps: int, settle_iterations: int = 0) -> SimulationResult:
    """Build ``scene``'s declared effects and record ``num_steps`` frames (docs/spec.md §1).

    ``settle_iterations > 0`` first brings the scene to quasi-static equilibrium (e.g. under gravity) at
    ``t = 0``; frame 0 is that state.
    """
    sim = Simulator(scene)
    if settle_iterations:
        sim.settle(settle_iterations)
    return sim.run(num_steps)
