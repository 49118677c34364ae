"""Deformable Plate task: seeded random trapezoid plates pushed by a disk (docs/spec.md §1).

Design (documented choices where docs/spec.md §1 leaves room):

* Plate: 9×9 node grid, bottom row fixed on ``y = −1``, ``x ∈ [−1, 1]``; height 2 (top at ``y = 1``).
  Nine shapes = 3 top widths ``{0.8, 1.2, 1.6}`` × 3 top offsets ``{−0.4, 0, 0.4}``.
* Disk: 57-node mesh (centre + rings 8/16/32). Radius ``r = u · w_top`` with
  ``u ~ Triangular(0.15, 0.375, 0.60)`` (mode at the midpoint) and ``w_top`` the plate's top edge length,
  so the disk is always commensurate with the edge it presses on. Centre starts at
  ``(x₀, 1 + r + 0.5)`` with ``x₀ ~ U[top-left x, top-right x]`` and moves at ``−0.02`` per frame in y:
  it touches the plate at frame 25 and pushes 0.5 deep (a quarter of the plate height) by frame 50.
  Starting closer (deeper final dents) inverts corner elements for disks near a top corner — the
  corotational linear material has no barrier against inversion; with the 0.5 gap none of 600
  trajectories (300 seeds, discrete and uniform ν) failed, with 0.45 one of 300 did.
* Material ``E = 5000``, plane stress, ``ρ = 1``; Rayleigh α = β = 0.1; frame ``dt = 0.01``
  (velocity −2 per unit time), sub-steps automatic (at least 2).
* All random draws happen in a fixed order whatever ``nu`` is, so a seed fixes the geometry and
  ``nu="discrete"``, ``"uniform"`` or a float only change the material.
"""

from __future__ import annotations

import numpy as np

from .integrator import Simulator
from .mesh import disk_mesh, edges_from_cells, grid_triangles, trapezoid_plate
from .scene import EffectSpec, Scene
from .trajectory import Trajectory

NU_DISCRETE = (-0.9, 0.0, 0.49)
NU_RANGE = (-0.9, 0.49)
TOP_WIDTHS = (0.8, 1.2, 1.6)
TOP_OFFSETS = (-0.4, 0.0, 0.4)
PLATE_E = 5000.0
PLATE_STEPS = 50
PLATE_DT = 0.01
PLATE_VY = -0.02  # per frame
START_GAP = 0.5
N_GRID = 9


def draw_poisson(u: float, nu: str | float) -> float:
    """Map a uniform draw ``u ∈ [0, 1)`` to ν: ``"discrete"`` → {−0.9, 0, 0.49}, ``"uniform"`` → U[−0.9, 0.49],
    a float → that value (docs/spec.md §1)."""
    if isinstance(nu, str):
        if nu == "discrete":
            return float(NU_DISCRETE[min(int(u * 3), 2)])
        if nu == "uniform":
            return float(NU_RANGE[0] + u * (NU_RANGE[1] - NU_RANGE[0]))
        raise ValueError(f"nu must be 'discrete', 'uniform' or a float, got {nu!r}")
    return float(nu)


def build_plate_scene(seed: int, nu: str | float = "discrete", substeps: int | None = None, *,
                      rest_perturbation: float = 0.0) -> tuple[Scene, dict]:
    """The plate :class:`Scene` for ``seed`` and its scalar parameters (docs/spec.md §1, Deformable Plate).

    ``rest_perturbation``: offsets of the rest nodes, uniform in ``±rest_perturbation × 2`` (the plate's
    height) per coordinate from a stream derived from ``seed``; 0: none (the data set's scene).
    """
    rng = np.random.default_rng(seed)
    shape_id = int(rng.integers(9))
    u_nu = float(rng.random())
    u_r = float(rng.triangular(0.15, 0.375, 0.60))
    u_x = float(rng.random())
    width, offset = TOP_WIDTHS[shape_id // 3], TOP_OFFSETS[shape_id % 3]
    poisson = draw_poisson(u_nu, nu)
    radius = u_r * width
    x0 = offset - 0.5 * width + u_x * width
    y0 = 1.0 + radius + START_GAP
    nodes = trapezoid_plate(width, offset, N_GRID, 2.0)
    if rest_perturbation:
        nodes = nodes + rest_perturbation * 2.0 * np.random.default_rng([seed, 1]).uniform(-1, 1, nodes.shape)
    cells = grid_triangles(N_GRID, N_GRID)
    disk_nodes, _ = disk_mesh(radius)
    vy = PLATE_VY / PLATE_DT
    scene = Scene(
        nodes=nodes, cells=cells, youngs_modulus=PLATE_E, poisson_ratio=poisson, density=1.0,
        boundary={"fixed": np.arange(N_GRID)},
        effects=[
            EffectSpec("elasticity"),
            EffectSpec("lumped_mass"),
            EffectSpec("rayleigh_damping", {"alpha": 0.1, "beta": 0.1}),
            EffectSpec("fixed_nodes", {"nodes": "fixed"}),
            EffectSpec("disk_contact", {"radius": radius, "center": (x0, y0), "velocity": (0.0, vy),
                                        "mesh": disk_nodes}),
        ],
        dt=PLATE_DT, min_substeps=2, substeps=substeps, seed=seed, name="plate",
    )
    params = {"shape_id": shape_id, "top_width": width, "top_offset": offset, "height": 2.0,
              "collider_radius": radius, "radius_factor": u_r, "start_x": x0, "start_y": y0,
              "velocity_y": PLATE_VY, "dt": PLATE_DT}
    return scene, params


def plate_prescribed(scene: Scene) -> np.ndarray:
    """``[N]`` bool mask of the recorded nodes in the scene's ``boundary`` sets (the recorded mesh is the
    simulated one; the bottom row is fixed)."""
    mask = np.zeros(len(scene.nodes), dtype=bool)
    for nodes in scene.boundary.values():
        mask[np.asarray(nodes)] = True
    return mask


def plate_prescribed_for_seed(seed: int) -> np.ndarray:
    """:func:`plate_prescribed` of the scene of ``seed`` (no simulation; for files written before the mask)."""
    return plate_prescribed(build_plate_scene(seed)[0])


def generate_plate(seed: int, nu: str | float = "discrete", substeps: int | None = None,
                  num_steps: int = PLATE_STEPS, *, rest_perturbation: float = 0.0) -> Trajectory:
    """Simulate one Deformable Plate trajectory (50 steps after the initial state), deterministic in seed.

    ``substeps`` overrides the sub-steps per frame (default: 2, chosen by accuracy, docs/spec.md §1); ``num_steps``
    shortens the recording (refinement studies); ``rest_perturbation`` perturbs the rest nodes
    (:func:`build_plate_scene`, well-posedness studies).
    """
    scene, params = build_plate_scene(seed, nu, substeps, rest_perturbation=rest_perturbation)
    sim = Simulator(scene)
    res = sim.run(num_steps)
    params["substeps"] = res.substeps
    cells = grid_triangles(N_GRID, N_GRID)
    traj = Trajectory(
        task="plate", mesh_pos=res.positions, faces=cells, edges=edges_from_cells(cells),
        collider_pos=res.tracks["disk_contact"], collider_faces=disk_mesh(params["collider_radius"])[1],
        poisson_ratio=scene.poisson_ratio, youngs_modulus=scene.youngs_modulus, seed=int(seed), params=params,
        prescribed=plate_prescribed(scene),
    )
    traj.validate()
    return traj
