"""Scene / simulator / generator tests (docs/spec.md §1): full trajectories, declared effects only, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ltsgns_pyro.scenes import (
    CorotationalP1,
    DiskContact,
    EffectSpec,
    Gravity,
    Scene,
    SimulationError,
    Simulator,
    build_plate_scene,
    build_tissue_scene,
    generate_plate,
    generate_tissue,
    simulate,
    tissue_youngs_modulus,
)
from ltsgns_pyro.scenes import tissue as tissue_module
from ltsgns_pyro.scenes.contact import segment_gaps
from ltsgns_pyro.scenes.elements import element_model
from ltsgns_pyro.scenes.mesh import boundary_segments, edges_from_cells, grid_triangles, tet_slab_p2
from ltsgns_pyro.scenes.refinement import edge_penetration
from ltsgns_pyro.scenes.tissue import IMPERFECTION, MID_LAYER, N_LAYERS, N_SIDE, SETTLE_MAX_ITERATIONS, SETTLE_TOL

TISSUE_HALF = 30  # the default suite simulates 30 of the 100 tissue frames (4.5 mm gripper travel)
PENETRATION_TOL = 1e-4  # stiff penalty (kappa = 1e3): residual penetration ~1e-6 of the 0.01 approach per sub-step


@pytest.fixture(scope="module")
def plate():
    return generate_plate(3)


@pytest.fixture(scope="module")
def tissue_run():
    """Part of a tissue trajectory through the simulator, keeping the full tet state for Jacobian checks."""
    scene, params = build_tissue_scene(4)
    sim = Simulator(scene)
    sim.settle(SETTLE_MAX_ITERATIONS, tol=SETTLE_TOL)
    return scene, params, sim.run(TISSUE_HALF)


def disk_gaps(traj) -> np.ndarray:
    """``[T+1, S]`` gaps of the plate's boundary segments (closest points) to the disk."""
    segs = boundary_segments(traj.faces, 2)
    return np.stack([segment_gaps(x, segs, c, traj.params["collider_radius"])[0]
                     for x, c in zip(traj.mesh_pos, traj.collider_pos[:, 0], strict=True)])


def test_plate_trajectory_shapes_and_validity(plate):
    assert plate.mesh_pos.shape == (51, 81, 2) and plate.collider_pos.shape == (51, 57, 2)
    assert plate.faces.shape == (128, 3) and plate.edges.shape == (208, 2)
    assert plate.collider_faces.shape == (80, 3) and plate.youngs_modulus == 5000.0
    assert plate.poisson_ratio in (-0.9, 0.0, 0.49)
    assert np.isfinite(plate.mesh_pos).all()
    model = CorotationalP1.build(plate.mesh_pos[0], plate.faces, 1.0, 0.0)
    J = np.stack([model.jacobians(x) for x in plate.mesh_pos])
    assert J.min() > 0.05
    # bottom row fixed, disk moves -0.02 per frame
    np.testing.assert_array_equal(plate.mesh_pos[:, :9], np.broadcast_to(plate.mesh_pos[0, :9], (51, 9, 2)))
    np.testing.assert_allclose(np.diff(plate.collider_pos[:, 0, 1]), -0.02, atol=1e-12)


def test_plate_disk_indents_without_penetrating(plate):
    gaps = disk_gaps(plate)
    assert gaps.min() > -PENETRATION_TOL and edge_penetration(plate) < 1e-3
    in_contact = gaps.min(axis=1) < 1e-6
    assert in_contact.sum() >= 20 and in_contact[-1]
    top = plate.mesh_pos[:, 72:81, 1]
    assert top[0].max() - top[-1].min() > 0.4  # a substantial dent


def test_softer_penalty_penetrates_more():
    """The penalty is scaled to the system: kappa sets the residual penetration (1/kappa of the approach)."""
    scene, params = build_plate_scene(0, 0.49)
    depth = []
    segs = boundary_segments(scene.cells, 2)
    for kappa in (10.0, 1e3):
        scene.effects[-1] = EffectSpec("disk_contact", {**scene.effects[-1].params, "kappa": kappa})
        res = simulate(scene, 40)
        depth.append(-min(segment_gaps(x, segs, c, params["collider_radius"])[0].min()
                          for x, c in zip(res.positions, res.tracks["disk_contact"][:, 0], strict=True)))
    assert depth[0] > 20 * depth[1] > 0 and depth[1] < PENETRATION_TOL


@pytest.mark.parametrize("seed", [0, 5])
def test_plate_lateral_bulge_ordered_by_nu(seed):
    growth = []
    for nu in (-0.9, 0.0, 0.49):
        mid = generate_plate(seed, nu).mesh_pos[:, 27:54, 0]  # rows 3..5
        width = mid.max(axis=1) - mid.min(axis=1)
        growth.append(width[-1] - width[0])
    assert growth[0] < growth[1] < growth[2]
    assert growth[2] - growth[0] > 0.1  # visibly different
    assert growth[0] < 0 < growth[2]  # auxetic contracts, near-incompressible bulges


def test_plate_same_seed_bit_identical(plate):
    again = generate_plate(3)
    assert np.array_equal(again.mesh_pos, plate.mesh_pos)
    assert np.array_equal(again.collider_pos, plate.collider_pos)
    assert again.params == plate.params
    other = generate_plate(4)
    assert not np.array_equal(other.mesh_pos, plate.mesh_pos)


def test_nu_modes_share_geometry():
    _, p_disc = build_plate_scene(11, "discrete")
    s_uni, p_uni = build_plate_scene(11, "uniform")
    s_fix, p_fix = build_plate_scene(11, 0.2)
    assert p_disc == p_uni == p_fix
    assert -0.9 <= s_uni.poisson_ratio <= 0.49 and s_fix.poisson_ratio == 0.2
    nus = {build_plate_scene(s)[0].poisson_ratio for s in range(30)}
    assert nus == {-0.9, 0.0, 0.49}
    with pytest.raises(ValueError, match="nu must be 'discrete', 'uniform' or a float"):
        build_plate_scene(0, "gaussian")


def test_tissue_trajectory_valid(tissue_run):
    scene, params, res = tissue_run
    model = element_model(scene.nodes, scene.cells, 1.0, 0.0)
    J = np.stack([model.jacobians(x) for x in res.positions])
    assert J.min() > 0.05 and np.isfinite(res.positions).all()
    assert res.positions.shape == (TISSUE_HALF + 1, N_LAYERS * N_SIDE * N_SIDE, 3)
    # gravity sag at frame 0 (settled), base fixed, gripper follows its prescribed path
    assert res.positions[0, -N_SIDE:, 1].mean() < 0.1 - 1e-5
    base = scene.boundary["fixed"]
    np.testing.assert_array_equal(res.positions[:, base],
                                  np.broadcast_to(scene.nodes[base], (TISSUE_HALF + 1, N_LAYERS * N_SIDE, 3)))
    g = scene.boundary["gripper"]
    t = np.arange(TISSUE_HALF + 1) * scene.dt
    vel = np.array([params["velocity_x"], params["velocity_y"], 0.0])
    np.testing.assert_allclose(res.positions[:, g], scene.nodes[g] + t[:, None, None] * vel, atol=1e-12)
    moved = np.linalg.norm(res.positions[-1] - res.positions[0], axis=1)
    assert moved.max() > 0.004  # large deformation (4.5 mm gripper travel)


def test_tissue_generator_deterministic_and_shaped(tissue_run):
    a = generate_tissue(4, num_steps=TISSUE_HALF)
    _, params, res = tissue_run
    assert a.mesh_pos.shape == (TISSUE_HALF + 1, 361, 3) and a.collider_pos.shape == (TISSUE_HALF + 1, 1, 3)
    assert a.faces.shape == (648, 3) and a.edges.shape == (1008, 2)
    per = N_SIDE * N_SIDE
    mid = res.positions[:, MID_LAYER * per:(MID_LAYER + 1) * per]  # the recorded mid-surface of a second run
    assert np.array_equal(a.mesh_pos, mid) and np.array_equal(a.collider_pos[:, 0], mid[:, params["gripper_node"]])
    scene, _ = build_tissue_scene(4)
    rest = scene.nodes[MID_LAYER * per:(MID_LAYER + 1) * per]  # the mid-surface, bowed by the imperfection:
    rows = np.linspace(0.0, rest[:, 1].max(), (N_SIDE + 1) // 2)  # a sine on the element corners, straight edges
    bow = np.interp(rest[:, 1], rows, IMPERFECTION * np.sin(np.pi * rows / rows[-1]))
    np.testing.assert_allclose(rest[:, 2], bow, rtol=0, atol=1e-15)
    assert a.youngs_modulus == tissue_youngs_modulus(a.poisson_ratio)
    def areas(x):
        return 0.5 * np.linalg.norm(np.cross(x[a.faces[:, 1]] - x[a.faces[:, 0]], x[a.faces[:, 2]] - x[a.faces[:, 0]]),
                                    axis=1)
    assert (areas(a.mesh_pos[-1]) / areas(a.mesh_pos[0])).min() > 0.5  # the recorded surface is not crushed


def test_tissue_settled_state_is_cached_and_bit_identical(monkeypatch):
    """A scene with the gripped column and material of an earlier one starts from its cached settled state:
    no settle, and the trajectory is bit-identical to one settled afresh; another material settles anew."""
    tissue_module._settled.clear()
    settles = []
    real = Simulator.settle
    monkeypatch.setattr(Simulator, "settle", lambda sim, *a, **k: settles.append(1) or real(sim, *a, **k))
    seed = 5
    scene, params = build_tissue_scene(seed)
    fresh = Simulator(scene)
    real(fresh, SETTLE_MAX_ITERATIONS, tol=SETTLE_TOL)
    ref = fresh.run(2).positions
    first = generate_tissue(seed, num_steps=2)
    assert len(settles) == 1
    again = generate_tissue(seed, num_steps=2)
    assert len(settles) == 1  # cached
    per = N_SIDE * N_SIDE
    np.testing.assert_array_equal(again.mesh_pos, first.mesh_pos)
    np.testing.assert_array_equal(first.mesh_pos, ref[:, MID_LAYER * per:(MID_LAYER + 1) * per])
    other = generate_tissue(seed, nu=0.2, num_steps=2)  # same column, another material
    assert len(settles) == 2 and not np.array_equal(other.mesh_pos[0], first.mesh_pos[0])
    col = params["gripper_column"]
    other_seed = next(s for s in range(6, 200) if build_tissue_scene(s)[1]["gripper_column"] != col
                      and build_tissue_scene(s)[0].poisson_ratio == scene.poisson_ratio)
    generate_tissue(other_seed, num_steps=2)  # same material, another gripped column: settles anew
    assert len(settles) == 3
    heavier = dataclasses.replace(scene, density=2 * scene.density)  # same column and material, another density
    tissue_module.settled_simulator(heavier, col)
    assert len(settles) == 4


def test_tissue_youngs_modulus_interpolation():
    assert [tissue_youngs_modulus(v) for v in (-0.9, 0.0, 0.49)] == [20e3, 160e3, 60e3]  # twice the paper's
    assert tissue_youngs_modulus(-0.45) == pytest.approx(90e3)


def test_automatic_substeps_limit_collider_travel():
    scene, _ = build_plate_scene(2)
    sim = Simulator(scene)
    travel = 0.02 / sim.substeps
    assert travel < 0.25 * sim.ctx.min_edge and sim.substeps >= scene.min_substeps
    fast = Scene(**{**scene.__dict__, "dt": 0.1, "min_substeps": 1})
    sim_fast = Simulator(fast)
    assert 0.2 / sim_fast.substeps < 0.25 * sim_fast.ctx.min_edge
    assert 0.2 / (sim_fast.substeps - 1) >= 0.25 * sim_fast.ctx.min_edge


def test_declared_effects_only(monkeypatch):
    calls = {"contact_init": 0, "contact": 0, "gravity": 0}
    orig_init, orig_asm, orig_post = DiskContact.__init__, DiskContact.assemble, DiskContact.refine
    orig_grav = Gravity.assemble

    def count(key, fn):
        def wrapped(*args, **kwargs):
            calls[key] += 1
            return fn(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(DiskContact, "__init__", count("contact_init", orig_init))
    monkeypatch.setattr(DiskContact, "assemble", count("contact", orig_asm))
    monkeypatch.setattr(DiskContact, "refine", count("contact", orig_post))
    monkeypatch.setattr(Gravity, "assemble", count("gravity", orig_grav))

    scene, _ = build_plate_scene(1)
    bare = scene.without("disk_contact")
    sim = Simulator(bare)
    assert sim.effect_names == ["elasticity", "lumped_mass", "fixed_nodes", "rayleigh_damping"]
    sim.run(3)
    assert calls == {"contact_init": 0, "contact": 0, "gravity": 0}

    sim = Simulator(scene)
    assert "disk_contact" in sim.effect_names and "gravity" not in sim.effect_names
    sim.run(3)
    assert calls["contact_init"] == 1 and calls["contact"] == 2 * 3 * sim.substeps  # no contact: one solve
    assert calls["gravity"] == 0

    tscene, _ = build_tissue_scene(0)
    tsim = Simulator(tscene)
    assert "gravity" in tsim.effect_names and "disk_contact" not in tsim.effect_names
    tsim.run(1)
    assert calls["gravity"] == tsim.substeps and calls["contact_init"] == 1 and calls["contact"] == 6 * sim.substeps


def test_unknown_effect_name_is_rejected():
    scene, _ = build_plate_scene(0)
    scene.effects.append(EffectSpec("magnetism"))
    with pytest.raises(ValueError, match=r"unknown effect 'magnetism'; known effects: .*disk_contact.*gravity"):
        Simulator(scene)


def test_bad_effect_parameters_are_rejected():
    scene, _ = build_plate_scene(0)
    scene.effects.append(EffectSpec("gravity", {"strength": 3.0}))
    with pytest.raises(ValueError, match=r"effect 'gravity': bad parameters \['strength'\]"):
        Simulator(scene)


def test_gravity_without_mass_is_rejected():
    scene, _ = build_plate_scene(0)
    scene.effects = [EffectSpec("elasticity"), EffectSpec("gravity")]
    with pytest.raises(ValueError, match="needs the 'lumped_mass' effect"):
        Simulator(scene)


@pytest.mark.parametrize("gen,nu", [(generate_plate, 1.0), (generate_plate, -1.0), (generate_tissue, 0.5)])
def test_nu_out_of_range_is_rejected(gen, nu):
    with pytest.raises(ValueError, match=f"Poisson's ratio nu={nu} outside the valid range"):
        gen(0, nu)


def test_degenerate_triangle_in_scene_is_rejected():
    nodes = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2.0, 0.0]])
    scene = Scene(nodes, np.array([[0, 1, 2], [0, 1, 3]]), 100.0, 0.3,
                  effects=[EffectSpec("elasticity"), EffectSpec("lumped_mass")])
    with pytest.raises(ValueError, match=r"degenerate \(zero-area\) triangle 1"):
        Simulator(scene)


def test_unknown_boundary_set_is_rejected():
    scene, _ = build_plate_scene(0)
    scene.effects[3] = EffectSpec("fixed_nodes", {"nodes": "clamp"})
    with pytest.raises(ValueError, match="unknown boundary set 'clamp'"):
        Simulator(scene)


def test_inversion_raises_simulation_error_naming_seed_and_frame():
    # a node dragged straight through the opposite edge must invert its triangle
    nodes = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 1.0]])
    scene = Scene(nodes, np.array([[0, 1, 2]]), 10.0, 0.3, boundary={"base": [0, 1], "tip": [2]},
                  effects=[EffectSpec("elasticity"), EffectSpec("lumped_mass"),
                           EffectSpec("fixed_nodes", {"nodes": "base"}),
                           EffectSpec("kinematic_nodes", {"nodes": "tip", "velocity": (0.0, -20.0)})],
                  dt=0.01, seed=7, name="squash")
    with pytest.raises(SimulationError, match=r"'squash' \(seed 7\): element 0 inverted .* at frame 5"):
        simulate(scene, 10)


def test_user_scene_with_sphere_contact_3d():
    nodes, cells = tet_slab_p2(3, 3, 1, 0.06, 0.06, 0.006)
    scene = Scene(nodes, cells, 3e4, 0.3, density=1000.0, boundary={"base": np.flatnonzero(nodes[:, 1] < 1e-12)},
                  effects=[EffectSpec("elasticity"), EffectSpec("lumped_mass"), EffectSpec("rayleigh_damping"),
                           EffectSpec("fixed_nodes", {"nodes": "base"}),
                           EffectSpec("sphere_contact", {"radius": 0.01, "center": (0.0, 0.045, 0.0135),
                                                         "velocity": (0.0, 0.0, -0.1)})],
                  dt=0.01, name="poke")
    res = simulate(scene, 10)
    segs = boundary_segments(cells, 3)
    assert np.isin(np.unique(segs), cells[:, 4:]).any()  # P2: boundary edges split at their mid-edge nodes
    centres = res.tracks["sphere_contact"][:, 0]
    gaps = np.stack([segment_gaps(x, segs, c, 0.01)[0] for x, c in zip(res.positions, centres, strict=True)])
    assert gaps.min() > -PENETRATION_TOL * 0.01 and gaps[-1].min() < 1e-6
    assert res.positions[-1, :, 2].min() < -0.003  # pushed out of plane


def test_mesh_helpers_counts():
    tri = grid_triangles(9, 9)
    assert tri.shape == (128, 3) and edges_from_cells(tri).shape == (208, 2)
