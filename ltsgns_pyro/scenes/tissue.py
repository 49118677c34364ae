"""Tissue Manipulation task: a gripped tissue flap under gravity (docs/spec.md §1).

Design (documented choices where docs/spec.md §1 leaves room; ``docs/tasks.md`` has the measurements):

* Simulated body: a structured slab of 9 × 9 × 2 hexahedral cells split into 972 quadratic (10-node)
  Kuhn tetrahedra with mean-dilatation volumetric term (``quadratic.py``): 19 × 19 × 5 nodes (1805), two
  quadratic elements (five node layers) through the thickness, width and height ``0.1 m`` (x: width,
  y: height), thickness ``10 mm`` (z), as the flap of the public sofa_env tissue scene. The flap stands
  upright with its base row (``y = 0``, all layers) clamped; gravity ``(0, −9.81, 0) m/s²``,
  ``ρ = 1000 kg/m³``.
* Why 10 mm and twice the paper's stiffness: a 5 mm flap of the paper's gel is far above its self-weight
  buckling length (Greenhill: ~40 mm), so its converged gravity state was buckled several cm out of plane for
  ν = 0.49, and flat only by symmetry for the other materials. At 10 mm and the paper's E, a flap gripped
  at an edge column still buckles under its own weight at ν = 0.49 (35 mm out of plane); at twice the paper's
  E the settled state of every gripped column and material stays within 1 mm of the rest shape. A 15 mm flap
  at the paper's E also stands, but pushing down then compresses it instead of buckling it (2 mm out of plane).
* Designed imperfection: the rest shape is bowed out of plane, ``z += a sin(π y / H)`` with ``a = 1 mm``
  (1 % of the height), applied to the element corners (the P2 mid-edge nodes stay at their edges' midpoints:
  straight elements). When the gripper pushes down the flap buckles several cm out of plane; without the bow
  the side was set by sub-millimetre asymmetries of frame 0 (a bifurcation), with it every push buckles
  towards ``+z`` and a 1e-4 × size perturbation of the rest nodes changes a trajectory by a fraction of 1 %.
* Recorded mesh: the mid-surface, i.e. the middle node layer (those nodes *are* the mid-surface), 361 nodes,
  648 triangles of :func:`grid_triangles` and 1008 edges.
* Gripper: one of the 19 top nodes, ``i ~ U{0..18}``; the kinematic patch is that node and its top-row
  neighbours (``i−1, i, i+1`` clipped to the row), all layers. It moves at constant speed
  ``0.015 m/s`` (``1.5e-4 m`` per frame, 1.5 cm over the trajectory) in a random in-plane direction
  ``θ ~ U[0, 2π)``. At 0.02 m/s a downward push at ν = 0 crushed the element beside the gripped patch (seed 2:
  Jacobian 0.02 at frame 90, inverted at 95); at 0.015 m/s it ends at 0.10. The recorded gripper position
  ``[T+1, 1, 3]`` is the gripped node of the mid-surface.
* Material: ν from {−0.9, 0, 0.49} with E = 20 k, 160 k, 60 kPa (the paper's 10 k, 80 k, 30 kPa times
  ``STIFFNESS_SCALE``); for continuous ν, E is interpolated piecewise-linearly between those three points.
  Rayleigh α = β = 0.1; frame ``dt = 0.01 s``.
* Frame 0 is the quasi-static gravity-loaded state with the gripper holding its node, settled until an
  iteration moves no node by more than ``SETTLE_TOL`` (the corotated Newton steps converge linearly, slowest
  for ν = 0.49 at an edge column).
* All random draws happen in a fixed order whatever ``nu`` is, so a seed fixes the geometry.
* The settled frame 0 depends only on the gripped column and the material (not on the motion): a generating
  process keeps the last ``SETTLE_CACHE_SIZE`` of them (:func:`settled_simulator`). The data set has 19 × 3
  such scenes (discrete ν), so most of its trajectories skip the settle and are bit-identical to a fresh
  settle: the later sub-steps start from the same state with a solver that refactorises at the first sub-step
  either way.
* Well-posedness studies: ``rest_perturbation`` (random offsets of the rest element corners, a fraction of the
  width, from a seed-derived stream), ``solver_rtol`` and ``settle_tol`` of :func:`generate_tissue`.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np

from .integrator import Simulator
from .mesh import edges_from_cells, grid_triangles, tet_slab_p2
from .plate import NU_DISCRETE, draw_poisson
from .scene import EffectSpec, Scene
from .trajectory import Trajectory

N_SIDE = 19
CELLS_SIDE = (N_SIDE - 1) // 2
CELLS_THICK = 2
N_LAYERS = 2 * CELLS_THICK + 1
MID_LAYER = CELLS_THICK
MIN_SUBSTEPS = 2
WIDTH = HEIGHT = 0.1
THICKNESS = 0.01
IMPERFECTION = 1e-3  # amplitude of the out-of-plane bow of the rest shape (m)
DENSITY = 1000.0
GRIPPER_SPEED = 0.015  # m/s
TISSUE_DT = 0.01
TISSUE_STEPS = 100
STIFFNESS_SCALE = 2.0  # E relative to the paper's 10 k / 80 k / 30 kPa (see the module docstring)
TISSUE_E = tuple(STIFFNESS_SCALE * e for e in (10e3, 80e3, 30e3))
SETTLE_TOL = 1e-9  # m: the settle stops once an iteration moves no node by more (1e-8 of the width)
SETTLE_MAX_ITERATIONS = 200
SETTLE_CACHE_SIZE = 64  # settled positions (43 KB each) of the last scenes: 19 columns x 3 discrete ν fit
_settled: OrderedDict[tuple, np.ndarray] = OrderedDict()


def tissue_youngs_modulus(nu: float) -> float:
    """E for ν: 20k/160k/60k Pa at ν = −0.9/0/0.49, piecewise-linear in between (clamped outside)."""
    return float(np.interp(nu, NU_DISCRETE, TISSUE_E))


def build_tissue_scene(seed: int, nu: str | float = "discrete", substeps: int | None = None, *,
                       rest_perturbation: float = 0.0) -> tuple[Scene, dict]:
    """The tissue :class:`Scene` for ``seed`` and its scalar parameters (docs/spec.md §1, Tissue Manipulation).

    ``rest_perturbation``: offsets of the rest element corners, uniform in ``±rest_perturbation × WIDTH`` per
    coordinate from a stream derived from ``seed`` (mid-edge nodes follow: straight elements); 0: none.
    """
    rng = np.random.default_rng(seed)
    u_nu = float(rng.random())
    grip = int(rng.integers(N_SIDE))
    theta = float(rng.uniform(0.0, 2.0 * np.pi))
    poisson = draw_poisson(u_nu, nu)
    E = tissue_youngs_modulus(poisson)
    nodes, tets = tet_slab_p2(CELLS_SIDE, CELLS_SIDE, CELLS_THICK, WIDTH, HEIGHT, THICKNESS)
    corners = np.unique(tets[:, :4])
    nodes[corners, 2] += IMPERFECTION * np.sin(np.pi * nodes[corners, 1] / HEIGHT)
    if rest_perturbation:
        noise = np.random.default_rng([seed, 1]).uniform(-1, 1, (corners.size, 3))
        nodes[corners] += rest_perturbation * WIDTH * noise
    _straight_edges(nodes, tets)
    layers = N_SIDE * N_SIDE * np.arange(N_LAYERS)[:, None]
    base = (layers + np.arange(N_SIDE)).ravel()
    cols = np.arange(max(grip - 1, 0), min(grip + 2, N_SIDE))
    gripper = (layers + (N_SIDE - 1) * N_SIDE + cols).ravel()
    vel = GRIPPER_SPEED * np.array([np.cos(theta), np.sin(theta), 0.0])
    scene = Scene(
        nodes=nodes, cells=tets, youngs_modulus=E, poisson_ratio=poisson, density=DENSITY,
        boundary={"fixed": base, "gripper": gripper},
        effects=[
            EffectSpec("elasticity"),
            EffectSpec("lumped_mass"),
            EffectSpec("rayleigh_damping", {"alpha": 0.1, "beta": 0.1}),
            EffectSpec("gravity", {"g": (0.0, -9.81, 0.0)}),
            EffectSpec("fixed_nodes", {"nodes": "fixed"}),
            EffectSpec("kinematic_nodes", {"nodes": "gripper", "velocity": vel}),
        ],
        dt=TISSUE_DT, min_substeps=MIN_SUBSTEPS, substeps=substeps, seed=seed, name="tissue",
    )
    params = {"gripper_node": int((N_SIDE - 1) * N_SIDE + grip), "gripper_column": grip,
              "direction": theta, "velocity_x": float(vel[0]), "velocity_y": float(vel[1]),
              "speed": GRIPPER_SPEED, "width": WIDTH, "height": HEIGHT, "thickness": THICKNESS,
              "density": DENSITY, "gravity": 9.81, "dt": TISSUE_DT, "imperfection": IMPERFECTION}
    return scene, params


def _straight_edges(nodes: np.ndarray, tets: np.ndarray) -> None:
    """Move every mid-edge node of the P2 ``tets`` to its edge's midpoint, in place (straight elements)."""
    for m, (a, b) in enumerate(((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)), start=4):
        nodes[tets[:, m]] = 0.5 * (nodes[tets[:, a]] + nodes[tets[:, b]])


def tissue_prescribed(scene: Scene) -> np.ndarray:
    """``[361]`` bool mask of the recorded mid-surface nodes in the scene's ``boundary`` sets (the clamped base
    row and the gripped patch, which moves with the gripper)."""
    per_layer = N_SIDE * N_SIDE
    mask = np.zeros(per_layer, dtype=bool)
    for nodes in scene.boundary.values():
        nodes = np.asarray(nodes) - MID_LAYER * per_layer
        mask[nodes[(nodes >= 0) & (nodes < per_layer)]] = True
    return mask


def tissue_prescribed_for_seed(seed: int) -> np.ndarray:
    """:func:`tissue_prescribed` of the scene of ``seed`` (the geometry does not depend on ν; no simulation)."""
    return tissue_prescribed(build_tissue_scene(seed)[0])


def _settle_key(scene: Scene, gripper_column: int, solver_rtol: float | None, settle_tol: float) -> tuple:
    """What the settled frame 0 depends on: mesh, boundary sets, material, density, every effect's parameters
    except the gripper's velocity (the settle holds the gripper at rest), the solver's tolerance and the
    settle's — so a scene that differs in any of them settles afresh."""
    h = hashlib.sha1()
    for arr in (scene.nodes, scene.cells, *(scene.boundary[k] for k in sorted(scene.boundary))):
        a = np.ascontiguousarray(arr)
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    effects = tuple((e.name, repr(sorted((k, v) for k, v in e.params.items() if k != "velocity")))
                    for e in scene.effects)
    return (int(gripper_column), float(scene.poisson_ratio), float(scene.youngs_modulus), float(scene.density),
            tuple(sorted(scene.boundary)), effects, h.hexdigest(), solver_rtol, float(settle_tol),
            SETTLE_MAX_ITERATIONS)


def settled_simulator(scene: Scene, gripper_column: int, solver_rtol: float | None = None,
                      settle_tol: float = SETTLE_TOL) -> Simulator:
    """A :class:`Simulator` of ``scene`` (built by :func:`build_tissue_scene`) at its quasi-static frame 0
    (``settle`` to ``settle_tol``), the settled positions taken from the process's cache when a scene with the
    same gripped column and material was settled before (docs/spec.md §1, Tissue Manipulation; see the module
    docstring). ``solver_rtol``: the CG tolerance of the simulator's linear solves (``None``: the default)."""
    sim = Simulator(scene)
    if solver_rtol is not None:
        sim.solver.rtol = float(solver_rtol)
    key = _settle_key(scene, gripper_column, solver_rtol, settle_tol)
    x = _settled.get(key)
    if x is None:
        sim.settle(SETTLE_MAX_ITERATIONS, tol=settle_tol)
        _settled[key] = sim.x.copy()
        while len(_settled) > SETTLE_CACHE_SIZE:
            _settled.popitem(last=False)
    else:
        _settled.move_to_end(key)  # one thread per process (generation forks workers); not thread-safe
        sim.x[:] = x  # settle leaves v = 0 and t = 0
    return sim


def generate_tissue(seed: int, nu: str | float = "discrete", substeps: int | None = None,
                   num_steps: int = TISSUE_STEPS, *, rest_perturbation: float = 0.0,
                   solver_rtol: float | None = None, settle_tol: float = SETTLE_TOL) -> Trajectory:
    """Simulate one Tissue Manipulation trajectory (100 steps after the initial state), deterministic in seed.

    ``substeps`` overrides the sub-steps per frame (default: ``MIN_SUBSTEPS``, chosen by accuracy, docs/spec.md §1);
    ``num_steps`` shortens the recording (refinement studies). ``rest_perturbation``, ``solver_rtol`` and
    ``settle_tol`` vary the rest shape and the tolerances for well-posedness studies
    (:func:`build_tissue_scene`, :func:`settled_simulator`); the defaults give the data set's trajectory.
    """
    scene, params = build_tissue_scene(seed, nu, substeps, rest_perturbation=rest_perturbation)
    sim = settled_simulator(scene, params["gripper_column"], solver_rtol, settle_tol)
    res = sim.run(num_steps)
    params["substeps"] = res.substeps
    per_layer = N_SIDE * N_SIDE
    mid = res.positions[:, MID_LAYER * per_layer:(MID_LAYER + 1) * per_layer]
    grip = mid[:, params["gripper_node"]][:, None, :]
    faces = grid_triangles(N_SIDE, N_SIDE)
    traj = Trajectory(
        task="tissue", mesh_pos=mid, faces=faces, edges=edges_from_cells(faces), collider_pos=grip,
        collider_faces=np.zeros((0, 3), dtype=np.int64), poisson_ratio=scene.poisson_ratio,
        youngs_modulus=scene.youngs_modulus, seed=int(seed), params=params, prescribed=tissue_prescribed(scene),
    )
    traj.validate()
    return traj


def tissue_rest_surface(seed: int) -> np.ndarray:
    """``[361, 3]`` rest positions of the recorded mid-surface of the scene of ``seed`` (the bowed rest shape)."""
    per_layer = N_SIDE * N_SIDE
    return build_tissue_scene(seed)[0].nodes[MID_LAYER * per_layer:(MID_LAYER + 1) * per_layer]


def tissue_frame0_deflection(traj: Trajectory) -> float:
    """Out-of-plane deflection of frame 0 (the settled gravity state, world coordinates) from the rest shape:
    the largest ``|z₀ − z_rest|`` over the recorded nodes, as a fraction of the flap height."""
    return float(np.abs(traj.mesh_pos[0, :, 2] - tissue_rest_surface(traj.seed)[:, 2]).max() / HEIGHT)
