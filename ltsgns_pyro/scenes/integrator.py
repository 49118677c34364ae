"""Linearly implicit backward Euler over the declared effects (SPEC §1, integrator).

One sub-step of length ``h`` solves, on the free DOFs only,

    (M + h D + h² K) Δv = h (f(x) − D v − h K v),   v ← v + Δv,   x ← x + h v        (I1)

(one Newton step of implicit Euler, as SOFA's ``EulerImplicitSolver``). Prescribed DOFs get
``Δv = (x_target(t₁) − x)/h − v`` and move to the right-hand side. The sparsity pattern, the CSR index
map of every element-matrix entry and the free/prescribed sub-matrix maps are built once; each
sub-step only fills data arrays (``np.bincount``) and factorises the free block with SuperLU.
Sub-steps are chosen so that every kinematic object moves less than 1/4 of the shortest edge per
sub-step. Every sub-step checks that all element Jacobians are positive and all positions finite.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .effects import Effect, overrides
from .elasticity import CorotationalP1
from .mesh import min_edge_length
from .registry import effect_class
from .scene import Scene, SimulationError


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
        self.ndof, self.nnz = ndof, uniq.size
        self.map = inv[: lin.size]
        self.block_index = inv[lin.size:].reshape(num_nodes, dim, dim)
        self.dof_diag = self.block_index[:, np.arange(dim), np.arange(dim)].ravel()
        rows = uniq // ndof
        self.indices = (uniq % ndof).astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=ndof))]).astype(np.int32)
        self.elem_dofs = dofs.ravel()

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
    k_elastic: np.ndarray | None = None
    k_elastic_v: np.ndarray | None = None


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
        self.geometry = CorotationalP1.build(nodes, scene.cells, 1.0, 0.0)  # validates mesh, for J checks
        pattern = Pattern(self.geometry.cells, self.num_nodes, self.dim)
        self.ctx = SystemContext(self.dim, self.num_nodes, pattern, min_edge_length(nodes, self.geometry.cells))
        built: list[Effect] = []
        for spec in scene.effects:
            cls = effect_class(spec.name)
            try:
                built.append(cls(scene, self.ctx, **spec.params))
            except TypeError as err:
                raise ValueError(f"effect {spec.name!r}: bad parameters {sorted(spec.params)}: {err}") from err
        self.effects = sorted(built, key=lambda e: e.order)
        self._assemblers = [e for e in self.effects if overrides(e, "assemble")]
        self._constraints = [e for e in self.effects if overrides(e, "constrained_nodes")]
        self._post = [e for e in self.effects if overrides(e, "post_step")]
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
        self.substeps = int(scene.substeps) if scene.substeps else max(auto, int(scene.min_substeps))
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
        self.ctx.k_elastic = self.ctx.k_elastic_v = None
        for e in self._assemblers:
            e.assemble(self.ctx, x, v, t1, h, A, rhs)
        dv = np.zeros_like(x)
        for e, dofs in zip(self._constraints, self._cdofs, strict=True):
            dv[dofs] = (e.target(t1).ravel() - x[dofs]) / h - v[dofs]
        b = rhs[self.free]
        if self.kdofs.size:
            self._fk.data = A[self._fk_idx]
            b = b - self._fk @ dv[self.kdofs]
        self._ff.data = A[self._ff_idx]
        dv[self.free] = splu(
            self._ff, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        ).solve(b)
        v += dv
        x += h * v
        for e in self._post:
            e.post_step(x, v, t1)
        self.t = t1
        self.check(frame)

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

    def settle(self, iterations: int = 8, h: float = 1e3) -> None:
        """Quasi-static pre-load (e.g. gravity sag) by huge implicit steps with the velocity reset.

        With ``h`` large, (I1) becomes a Newton step of ``K Δx = f`` on the free DOFs. Time is not advanced.
        """
        for _ in range(iterations):
            self.step(h, self.t, frame=0)
            self.v[:] = 0.0

    def run(self, num_steps: int) -> SimulationResult:
        """Record ``num_steps`` frames after the current state."""
        n, s = self.substeps, self.scene.dt / self.substeps
        pos = np.empty((num_steps + 1, self.num_nodes, self.dim))
        tracks = {e.name: [e.track(self.t)] for e in self._tracked}
        pos[0] = self.positions()
        jmin = self.check(0)
        t0 = self.t
        for f in range(1, num_steps + 1):
            for k in range(1, n + 1):
                self.step(s, t0 + ((f - 1) * n + k) * s, frame=f)
            jmin = min(jmin, self.check(f))
            pos[f] = self.positions()
            for e in self._tracked:
                tracks[e.name].append(e.track(self.t))
        return SimulationResult(pos, {k: np.stack(v) for k, v in tracks.items()}, n, jmin)


def simulate(scene: Scene, num_steps: int, settle_iterations: int = 0) -> SimulationResult:
    """Build ``scene``'s declared effects and record ``num_steps`` frames (SPEC §1).

    ``settle_iterations > 0`` first brings the scene to quasi-static equilibrium (e.g. under gravity) at
    ``t = 0``; frame 0 is that state.
    """
    sim = Simulator(scene)
    if settle_iterations:
        sim.settle(settle_iterations)
    return sim.run(num_steps)
