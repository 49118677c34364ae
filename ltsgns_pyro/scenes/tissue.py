"""Tissue Manipulation task: a gripped tissue flap under gravity (SPEC §1).

Design (documented choices where SPEC §1 leaves room):

* Simulated body: a structured slab of 9 × 9 × 2 hexahedral cells split into 972 quadratic (10-node)
  Kuhn tetrahedra with mean-dilatation volumetric term (``quadratic.py``): 19 × 19 × 5 nodes (1805), two
  quadratic elements (five node layers) through the thickness, width and height ``0.1 m`` (x: width,
  y: height), thickness ``5 mm`` (z). A cantilever strip of this discretisation bends within 4 % of beam
  theory at ν = 0 … 0.49 (the earlier one-tet-thick linear slab was 4.7×/42× too stiff: it locked).
  The flap stands upright with its base row (``y = 0``, all layers) clamped; gravity
  ``(0, −9.81, 0) m/s²``, ``ρ = 1000 kg/m³``.
* Recorded mesh: the mid-surface, i.e. the middle node layer (those nodes *are* the mid-surface), 361 nodes,
  648 triangles of :func:`grid_triangles` and 1008 edges.
* Gripper: one of the 19 top nodes, ``i ~ U{0..18}``; the kinematic patch is that node and its top-row
  neighbours (``i−1, i, i+1`` clipped to the row), all layers. It moves at constant speed
  ``0.02 m/s`` (``2e-4 m`` per frame, 2 cm over the trajectory) in a random in-plane direction
  ``θ ~ U[0, 2π)``. Pushing down compresses the flap, which then buckles out of its plane (several cm),
  so the motion is genuinely 3D. At 0.03 m/s, 4 of 150 trajectories (ν = 0.49, downward pushes) inverted
  an element late in the trajectory; at 0.02 m/s none of 150 (50 seeds × 3 ν, min J ≈ 0.19) did.
  The recorded gripper position ``[T+1, 1, 3]`` is the gripped node of the mid-surface.
* Material: ν from {−0.9, 0, 0.49} with E = 10 k, 80 k, 30 kPa; for continuous ν, E is interpolated
  piecewise-linearly between those three points. Rayleigh α = β = 0.1; frame ``dt = 0.01 s``.
* Frame 0 is the quasi-static gravity-loaded state with the gripper holding its node (``settle``).
* All random draws happen in a fixed order whatever ``nu`` is, so a seed fixes the geometry.
* The settled frame 0 depends only on the gripped column and the material (not on the motion): a generating
  process keeps the last ``SETTLE_CACHE_SIZE`` of them (:func:`settled_simulator`). The data set has 19 × 3
  such scenes (discrete ν), so most of its trajectories skip the settle (5–12 % of a trajectory's CPU time)
  and are bit-identical to a fresh settle: the later sub-steps start from the same state with a solver that
  refactorises at the first sub-step either way.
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
THICKNESS = 0.005
DENSITY = 1000.0
GRIPPER_SPEED = 0.02  # m/s
TISSUE_DT = 0.01
TISSUE_STEPS = 100
TISSUE_E = (10e3, 80e3, 30e3)
SETTLE_ITERATIONS = 6
SETTLE_CACHE_SIZE = 64  # settled positions (43 KB each) of the last scenes: 19 columns x 3 discrete ν fit
_settled: OrderedDict[tuple, np.ndarray] = OrderedDict()


def tissue_youngs_modulus(nu: float) -> float:
    """E for ν: 10k/80k/30k Pa at ν = −0.9/0/0.49, piecewise-linear in between (clamped outside)."""
    return float(np.interp(nu, NU_DISCRETE, TISSUE_E))


def build_tissue_scene(seed: int, nu: str | float = "discrete", substeps: int | None = None) -> tuple[Scene, dict]:
    """The tissue :class:`Scene` for ``seed`` and its scalar parameters (SPEC §1, Tissue Manipulation)."""
    rng = np.random.default_rng(seed)
    u_nu = float(rng.random())
    grip = int(rng.integers(N_SIDE))
    theta = float(rng.uniform(0.0, 2.0 * np.pi))
    poisson = draw_poisson(u_nu, nu)
    E = tissue_youngs_modulus(poisson)
    nodes, tets = tet_slab_p2(CELLS_SIDE, CELLS_SIDE, CELLS_THICK, WIDTH, HEIGHT, THICKNESS)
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
              "density": DENSITY, "gravity": 9.81, "dt": TISSUE_DT}
    return scene, params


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


def _settle_key(scene: Scene, gripper_column: int) -> tuple:
    """What the settled frame 0 depends on: mesh, boundary sets, material, density, every effect's parameters
    except the gripper's velocity (the settle holds the gripper at rest), the solver's defaults and
    ``SETTLE_ITERATIONS`` — so a scene that differs in any of them settles afresh."""
    h = hashlib.sha1()
    for arr in (scene.nodes, scene.cells, *(scene.boundary[k] for k in sorted(scene.boundary))):
        a = np.ascontiguousarray(arr)
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    effects = tuple((e.name, repr(sorted((k, v) for k, v in e.params.items() if k != "velocity")))
                    for e in scene.effects)
    return (int(gripper_column), float(scene.poisson_ratio), float(scene.youngs_modulus), float(scene.density),
            tuple(sorted(scene.boundary)), effects, h.hexdigest(), SETTLE_ITERATIONS)


def settled_simulator(scene: Scene, gripper_column: int) -> Simulator:
    """A :class:`Simulator` of ``scene`` (built by :func:`build_tissue_scene`) at its quasi-static frame 0
    (``settle``), the settled positions taken from the process's cache when a scene with the same gripped
    column and material was settled before (SPEC §1, Tissue Manipulation; see the module docstring)."""
    sim = Simulator(scene)
    key = _settle_key(scene, gripper_column)
    x = _settled.get(key)
    if x is None:
        sim.settle(SETTLE_ITERATIONS)
        _settled[key] = sim.x.copy()
        while len(_settled) > SETTLE_CACHE_SIZE:
            _settled.popitem(last=False)
    else:
        _settled.move_to_end(key)  # one thread per process (generation forks workers); not thread-safe
        sim.x[:] = x  # settle leaves v = 0 and t = 0
    return sim


def generate_tissue(seed: int, nu: str | float = "discrete", substeps: int | None = None,
                   num_steps: int = TISSUE_STEPS) -> Trajectory:
    """Simulate one Tissue Manipulation trajectory (100 steps after the initial state), deterministic in seed.

    ``substeps`` overrides the sub-steps per frame (default: ``MIN_SUBSTEPS``, chosen by accuracy, SPEC §1);
    ``num_steps`` shortens the recording (refinement studies).
    """
    scene, params = build_tissue_scene(seed, nu, substeps)
    sim = settled_simulator(scene, params["gripper_column"])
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
