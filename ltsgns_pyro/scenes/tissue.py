"""Tissue Manipulation task: a gripped tissue flap under gravity (SPEC §1).

Design (documented choices where SPEC §1 leaves room):

* Simulated body: a structured slab of 19 × 19 × 2 nodes (722 nodes, 1944 Kuhn tetrahedra), width and
  height ``0.1 m`` (x: width, y: height) and thickness ``5 mm`` (z). The flap stands upright with its base
  row (``y = 0``, both layers, 38 nodes) clamped; gravity ``(0, −9.81, 0) m/s²``, ``ρ = 1000 kg/m³``.
* Recorded mesh: the mid-surface, i.e. the average of the two node layers, 361 nodes, 648 triangles of
  :func:`grid_triangles` (which coincide with the Kuhn split's in-plane face diagonals) and 1008 edges.
* Gripper: one of the 19 top nodes, ``i ~ U{0..18}``; the kinematic patch is that node and its top-row
  neighbours (``i−1, i, i+1`` clipped to the row), both layers. It moves at constant speed
  ``0.02 m/s`` (``2e-4 m`` per frame, 2 cm over the trajectory) in a random in-plane direction
  ``θ ~ U[0, 2π)``. Pushing down compresses the flap, which then buckles out of its plane (several cm),
  so the motion is genuinely 3D. At 0.03 m/s, 4 of 150 trajectories (ν = 0.49, downward pushes) inverted
  an element late in the trajectory; at 0.02 m/s none of 150 (50 seeds × 3 ν, min J ≈ 0.19) did.
  The recorded gripper position ``[T+1, 1, 3]`` is the mid-point of the gripped node.
* Material: ν from {−0.9, 0, 0.49} with E = 10 k, 80 k, 30 kPa; for continuous ν, E is interpolated
  piecewise-linearly between those three points. Rayleigh α = β = 0.1; frame ``dt = 0.01 s``.
* Frame 0 is the quasi-static gravity-loaded state with the gripper holding its node (``settle``).
* All random draws happen in a fixed order whatever ``nu`` is, so a seed fixes the geometry.
"""

from __future__ import annotations

import numpy as np

from .mesh import edges_from_cells, grid_triangles, tet_slab
from .plate import NU_DISCRETE, draw_poisson
from .scene import EffectSpec, Scene
from .trajectory import Trajectory

N_SIDE = 19
WIDTH = HEIGHT = 0.1
THICKNESS = 0.005
DENSITY = 1000.0
GRIPPER_SPEED = 0.02  # m/s
TISSUE_DT = 0.01
TISSUE_STEPS = 100
TISSUE_E = (10e3, 80e3, 30e3)
SETTLE_ITERATIONS = 6


def tissue_youngs_modulus(nu: float) -> float:
    """E for ν: 10k/80k/30k Pa at ν = −0.9/0/0.49, piecewise-linear in between (clamped outside)."""
    return float(np.interp(nu, NU_DISCRETE, TISSUE_E))


def build_tissue_scene(seed: int, nu: str | float = "discrete") -> tuple[Scene, dict]:
    """The tissue :class:`Scene` for ``seed`` and its scalar parameters (SPEC §1, Tissue Manipulation)."""
    rng = np.random.default_rng(seed)
    u_nu = float(rng.random())
    grip = int(rng.integers(N_SIDE))
    theta = float(rng.uniform(0.0, 2.0 * np.pi))
    poisson = draw_poisson(u_nu, nu)
    E = tissue_youngs_modulus(poisson)
    nodes, tets = tet_slab(N_SIDE, N_SIDE, WIDTH, HEIGHT, THICKNESS)
    per_layer = N_SIDE * N_SIDE
    base = np.concatenate([np.arange(N_SIDE), per_layer + np.arange(N_SIDE)])
    cols = np.arange(max(grip - 1, 0), min(grip + 2, N_SIDE))
    top = (N_SIDE - 1) * N_SIDE + cols
    gripper = np.concatenate([top, per_layer + top])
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
        dt=TISSUE_DT, seed=seed, name="tissue",
    )
    params = {"gripper_node": int((N_SIDE - 1) * N_SIDE + grip), "gripper_column": grip,
              "direction": theta, "velocity_x": float(vel[0]), "velocity_y": float(vel[1]),
              "speed": GRIPPER_SPEED, "width": WIDTH, "height": HEIGHT, "thickness": THICKNESS,
              "density": DENSITY, "gravity": 9.81, "dt": TISSUE_DT}
    return scene, params


def generate_tissue(seed: int, nu: str | float = "discrete") -> Trajectory:
    """Simulate one Tissue Manipulation trajectory (100 steps after the initial state), deterministic in seed."""
    from .integrator import Simulator

    scene, params = build_tissue_scene(seed, nu)
    sim = Simulator(scene)
    sim.settle(SETTLE_ITERATIONS)
    res = sim.run(TISSUE_STEPS)
    params["substeps"] = res.substeps
    per_layer = N_SIDE * N_SIDE
    mid = 0.5 * (res.positions[:, :per_layer] + res.positions[:, per_layer:])
    g = params["gripper_node"]
    grip = 0.5 * (res.positions[:, g] + res.positions[:, per_layer + g])[:, None, :]
    faces = grid_triangles(N_SIDE, N_SIDE)
    traj = Trajectory(
        task="tissue", mesh_pos=mid, faces=faces, edges=edges_from_cells(faces), collider_pos=grip,
        collider_faces=np.zeros((0, 3), dtype=np.int64), poisson_ratio=scene.poisson_ratio,
        youngs_modulus=scene.youngs_modulus, seed=int(seed), params=params,
    )
    traj.validate()
    return traj
