"""The task diagnostics (``ltsgns_pyro.diagnostics``) on hand-made cases, and the tissue task's well-posedness."""

from __future__ import annotations

import doctest
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from fakes import fake_plate

from ltsgns_pyro import diagnostics as diag
from ltsgns_pyro.data.hdf5 import DatasetError, Normalization, TrajectoryFile, write_trajectories
from ltsgns_pyro.families import family
from ltsgns_pyro.nn.prodmp import ProDMP
from ltsgns_pyro.scenes import Simulator, build_tissue_scene, generate_plate, generate_tissue
from ltsgns_pyro.scenes.tissue import (
    HEIGHT,
    MID_LAYER,
    N_SIDE,
    SETTLE_MAX_ITERATIONS,
    SETTLE_TOL,
    tissue_frame0_deflection,
    tissue_rest_surface,
)


def test_module_examples_run():
    """The usage examples in the docstrings execute and hold."""
    result = doctest.testmod(diag, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 4 and result.failed == 0


def _moving(tr, displacement: np.ndarray):
    """``tr`` with its free nodes moved by ``displacement [T+1, D]`` from frame 0 (prescribed nodes held)."""
    x = np.broadcast_to(tr.mesh_pos[:1], tr.mesh_pos.shape).copy()
    free = ~tr.prescribed_mask
    x[:, free] += displacement[:, None, :]
    return replace(tr, mesh_pos=x)


def test_ambiguity_floor_hand_made_cases():
    base = fake_plate(0, steps=10)
    ramp = np.linspace(0.0, 1.0, 11)[:, None] * np.array([0.1, -0.05])
    up, down = _moving(base, ramp), _moving(base, -ramp)
    assert diag.ambiguity_floor([[up, up, up]]) < 1e-25  # identical: the mean is each
    assert diag.ambiguity_floor([[up, up, up]], anchored=True) < 1e-25
    assert diag.ambiguity_floor([[up, down]]) == pytest.approx(1.0)  # opposite motions cancel: nothing moves
    # half the motion against the full one and against none: errors 1/4 and 1/4 of the full motion's
    still = _moving(base, 0 * ramp)
    assert diag.ambiguity_floor([[up, still]], member=0) == pytest.approx(0.25)
    assert diag.ambiguity_floor([[up, down]], start=[[6, 6]]) == pytest.approx(1.0)  # any frames: still 1
    err, ref = diag.rollout_errors(diag.nothing_moves(up), up)
    assert err == ref > 0  # nothing moves against the truth is the reference itself


def test_prodmp_floor_of_a_prodmp_trajectory_is_zero_and_of_a_kink_is_not():
    tr = fake_plate(1, steps=50)
    n, d = tr.mesh_pos.shape[1:]
    mp = ProDMP(num_basis=10, tau_min=0.3)
    gen = torch.Generator().manual_seed(0)
    w = 0.05 * torch.randn(n, d, 10, generator=gen, dtype=torch.float64)
    g = 0.1 * torch.randn(n, d, generator=gen, dtype=torch.float64)
    tau = torch.tensor(diag.PRODMP_TAUS, dtype=torch.float64)[torch.randint(0, 31, (n, 1), generator=gen)]
    y = mp.positions(w, g, tau, torch.as_tensor(tr.mesh_pos[0]), torch.linspace(0, 1, 51, dtype=torch.float64))
    made = replace(tr, mesh_pos=y.permute(2, 0, 1).numpy(), prescribed=None)
    assert diag.prodmp_projection_floor([made]) < 1e-12
    np.testing.assert_allclose(diag.prodmp_projection(made.mesh_pos), made.mesh_pos, atol=1e-8)
    kink = np.clip(np.arange(51) - 25, 0, None)[:, None] * np.array([0.01, 0.0])  # starts at rest, then moves
    hard = _moving(tr, kink)
    assert 1e-6 < diag.prodmp_projection_floor([hard]) < 0.5  # representable only approximately


def test_first_moving_frame_and_context_at_rest():
    tr = _moving(fake_plate(2, steps=50), np.clip(np.arange(51) - 25, 0, None)[:, None] * np.array([0.0, -0.01]))
    assert diag.first_moving_frame(tr) == 26
    assert diag.context_at_rest(tr, np.array([3, 10, 25])) == (True, 1)
    assert diag.context_at_rest(tr, np.array([3, 30, 40])) == (False, 31)
    frames = diag.evaluation_context_frames(0, 5, 50)
    assert frames.shape == (5,) and frames.min() >= 1 and frames.max() <= 50 and np.all(np.diff(frames) > 0)


def test_material_blind_prediction_in_the_files_coordinates(tmp_path):
    """Read normalised from its file, the oracle is the normalised mean of the re-simulated materials; with the
    wrong normalisation (or data of another scene) it refuses."""
    trajs = [generate_plate(s, nu=0.0, num_steps=30) for s in (3, 4)]
    norm = Normalization.fit(trajs)
    path = write_trajectories(tmp_path / "plate_test.h5", trajs, task="plate", split="test", normalization=norm,
                              base_seed=0, nu_mode="0.0")
    f = TrajectoryFile(path)
    blind = diag.material_blind_prediction(f[1], f.normalization)
    world = np.mean([generate_plate(4, nu=nu, num_steps=30).mesh_pos for nu in (-0.9, 0.0, 0.49)], axis=0)
    np.testing.assert_allclose(blind, norm.apply(world), rtol=0, atol=1e-12)
    np.testing.assert_allclose(diag.material_blind_prediction(trajs[1]), world, rtol=0, atol=1e-12)
    assert np.array_equal(diag.material_blind_prediction(f[1], f.normalization), blind)  # deterministic (cached)
    with pytest.raises(ValueError, match="frame 0 differs"):
        diag.material_blind_prediction(f[1])  # normalised positions taken for world ones


def test_tissue_files_of_the_old_generator_are_refused_and_plate_files_still_read(tmp_path):
    tissue = generate_tissue(4, num_steps=1)
    norm = Normalization.fit([tissue])
    path = write_trajectories(tmp_path / "tissue_train.h5", [tissue], task="tissue", split="train",
                              normalization=norm, base_seed=0, nu_mode="discrete")
    assert TrajectoryFile(path)[0].num_steps == 1
    with h5py.File(path, "a") as h:
        assert h.attrs["generator_version"] == family("tissue").generator_version == "7"
        h.attrs["generator_version"] = "6"
    with pytest.raises(DatasetError, match=r"tissue data of generator_version 6.*regenerate"):
        TrajectoryFile(path)
    plate = [fake_plate(0)]
    ppath = write_trajectories(tmp_path / "plate_train.h5", plate, task="plate", split="train",
                               normalization=Normalization.fit(plate), base_seed=0, nu_mode="discrete")
    for version in ("6", "5"):  # the plate's scene did not change: its files of earlier versions stay valid
        with h5py.File(ppath, "a") as h:
            h.attrs["generator_version"] = version
        assert len(TrajectoryFile(ppath)) == 1
    assert family("plate").generator_version == "6"


@pytest.mark.parametrize(("column", "nu"), [(0, -0.9), (0, 0.0), (0, 0.49), (9, 0.49)])
def test_tissue_frame0_is_a_converged_flat_equilibrium(nu, column):
    """The settled gravity state stays within 2 % of the flap height of the rest shape (an edge column at ν = 0.49
    is the worst case), and a 10x tighter settle and solver tolerance moves it by < 1e-6 of the height."""
    seed = next(s for s in range(100) if build_tissue_scene(s)[1]["gripper_column"] == column)
    per = N_SIDE * N_SIDE
    states = []
    for rtol, tol in ((None, SETTLE_TOL), (1e-9, 0.1 * SETTLE_TOL)):
        sim = Simulator(build_tissue_scene(seed, nu)[0])
        if rtol is not None:
            sim.solver.rtol = rtol
        sim.settle(SETTLE_MAX_ITERATIONS, tol=tol)
        states.append(sim.positions()[MID_LAYER * per:(MID_LAYER + 1) * per])
    rest = tissue_rest_surface(seed)
    assert np.abs(states[0][:, 2] - rest[:, 2]).max() <= 0.02 * HEIGHT
    assert np.abs(states[0] - states[1]).max() < 1e-6 * HEIGHT


def test_tissue_push_down_is_well_posed_short():
    """A downward push at ν = 0.49 (30 frames): a 1e-4 × size perturbation of the rest nodes and 10x tighter
    tolerances change the trajectory by < 1 % of its largest displacement; it buckles towards +z."""
    seed = next(s for s in range(100) if abs(build_tissue_scene(s)[1]["direction"] - 1.5 * np.pi) < 0.3)
    tr = generate_tissue(seed, nu=0.49, num_steps=30)
    sens = diag.perturbation_sensitivity(tr)
    assert set(sens) == {"rest", "tolerance"}
    assert max(sens.values()) < 0.01
    assert tissue_frame0_deflection(tr) <= 0.02


@pytest.mark.slow
@pytest.mark.parametrize("seed", (1, 2, 3))
def test_tissue_well_posed_materials_matter_and_motion_is_visible(seed):
    """Full trajectories at the three materials (the seeds of the earlier bifurcating task): well-posed, frame 0
    flat, the ν-averaged trajectory misses them by > 5 % of nothing moves, the motion is > 10 mm."""
    group = diag.material_group("tissue", seed)
    for tr in group:
        assert max(diag.perturbation_sensitivity(tr).values()) < 0.01
        assert tissue_frame0_deflection(tr) <= 0.02
        assert diag.largest_displacement(tr) > 0.01
    assert diag.ambiguity_floor([group]) > 0.05
