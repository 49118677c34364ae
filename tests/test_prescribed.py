"""Prescribed mesh nodes (SPEC §1, §7): the scenes' boundary sets on the recorded mesh, stored in the data
(schema 2, derived for schema 1 files), masked in MGN's noise and loss, and following the data in rollouts."""

from __future__ import annotations

from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from fakes import fake_plate

from ltsgns_pyro.baselines import MeshStepModel, MGNConfig, TrajectoryTensors, rollout
from ltsgns_pyro.data.hdf5 import GENERATOR_VERSION, DatasetError, Normalization, TrajectoryFile, write_trajectories
from ltsgns_pyro.scenes import (
    build_plate_scene,
    build_tissue_scene,
    generate_plate,
    plate_prescribed,
    tissue_prescribed,
)
from ltsgns_pyro.scenes.tissue import MID_LAYER, N_SIDE

SMALL = MGNConfig(latent=16, num_blocks=2, decoder_hidden=16, decoder_layers=1, norm_max_updates=100)


def test_plate_mask_is_the_fixed_bottom_row_and_the_simulator_keeps_it():
    scene, _ = build_plate_scene(3)
    mask = plate_prescribed(scene)
    assert mask.shape == (81,) and mask.sum() == 9
    y = scene.nodes[:, 1]
    np.testing.assert_array_equal(np.flatnonzero(mask), np.flatnonzero(np.isclose(y, y.min())))
    tr = generate_plate(3, num_steps=2)
    np.testing.assert_array_equal(tr.prescribed, mask)
    assert np.abs(tr.mesh_pos[:, mask] - tr.mesh_pos[:1, mask]).max() == 0.0  # recorded path: fixed
    assert np.abs(tr.mesh_pos[:, ~mask] - tr.mesh_pos[:1, ~mask]).max() > 0.0


@pytest.mark.parametrize("seed", [0, 5])
def test_tissue_mask_is_the_base_row_and_the_gripped_patch(seed):
    scene, params = build_tissue_scene(seed)
    mask = tissue_prescribed(scene)
    per = N_SIDE * N_SIDE
    mid = scene.nodes[MID_LAYER * per:(MID_LAYER + 1) * per]
    base = np.isclose(mid[:, 1], mid[:, 1].min())
    assert mask.shape == (361,) and base.sum() == 19 and mask[base].all()
    assert mask[params["gripper_node"]]  # the recorded gripper position is this node's
    col = params["gripper_column"]
    patch = (N_SIDE - 1) * N_SIDE + np.arange(max(col - 1, 0), min(col + 2, N_SIDE))
    np.testing.assert_array_equal(np.flatnonzero(mask & ~base), patch)


def _write(path, trajs):
    return write_trajectories(path, trajs, task="plate", split="train", normalization=Normalization(np.zeros(2), 1.0),
                              base_seed=0, nu_mode="x")


def test_mask_round_trips_and_schema_1_files_get_a_derived_mask_or_a_clear_error(tmp_path):
    trajs = [fake_plate(s) for s in range(2)]
    f = TrajectoryFile(_write(tmp_path / "v2.h5", trajs))
    for a, b in zip(f, trajs, strict=True):
        np.testing.assert_array_equal(a.prescribed, b.prescribed)
    real = replace(generate_plate(4, num_steps=1), prescribed=None)  # a schema-1 writer stored no mask
    path = _write(tmp_path / "v1.h5", [real])
    with h5py.File(path, "a") as h:
        h.attrs["schema_version"] = 1
        del h["traj_00000/prescribed"]
    np.testing.assert_array_equal(TrajectoryFile(path)[0].prescribed, plate_prescribed(build_plate_scene(4)[0]))
    with h5py.File(path, "a") as h:
        h.attrs["generator_version"] = GENERATOR_VERSION + "-old"
    with pytest.raises(DatasetError, match=r"v1\.h5.*schema_version 1.*no prescribed-node mask.*regenerate"):
        TrajectoryFile(path)
    with h5py.File(path, "a") as h:
        h.attrs["schema_version"] = 2
        h.attrs["generator_version"] = GENERATOR_VERSION
    with pytest.raises(DatasetError, match="lacks dataset 'prescribed'"):
        TrajectoryFile(path)[0]


def test_rollout_keeps_prescribed_nodes_on_the_data_and_the_loss_ignores_them():
    torch.manual_seed(0)
    trajs = [fake_plate(s) for s in range(3)]
    tr = trajs[0]
    model = MeshStepModel.for_task("plate", 2, tr.edges, tr.collider_faces, SMALL).double()
    data = TrajectoryTensors.from_trajectories(trajs, dtype=torch.float64)
    assert data.prescribed.shape == (3, 16) and int(data.prescribed.sum()) == 12
    model.train()
    for b in range(3):
        steps = torch.arange(data.num_steps)
        model.loss(data.state(torch.full_like(steps, b), steps), data.mesh_pos[b, 1:])
    model.eval()
    pred = rollout(model, data)
    fixed = data.prescribed.unsqueeze(1).unsqueeze(-1).expand_as(pred)
    torch.testing.assert_close(pred[fixed], data.mesh_pos[fixed], rtol=0, atol=0)  # equal to the data
    assert float((pred - data.mesh_pos)[~fixed].abs().max()) > 0  # the free nodes are predicted
    # the loss does not see targets of prescribed nodes
    state = data.state(torch.tensor([0, 1]), torch.tensor([2, 5]))
    nxt = data.mesh_pos[[0, 1], [3, 6]]
    moved = torch.where(state.prescribed.unsqueeze(-1), nxt + 5.0, nxt)
    with torch.no_grad():
        torch.testing.assert_close(model.loss(state, moved), model.loss(state, nxt), rtol=0, atol=0)
        assert float(model.loss(state, nxt + 0.1)) != float(model.loss(state, nxt))


def test_a_diverged_rollout_raises_naming_frame_and_trajectory():
    trajs = [fake_plate(s) for s in range(2)]
    tr = trajs[0]
    model = MeshStepModel.for_task("plate", 2, tr.edges, tr.collider_faces, SMALL)
    data = TrajectoryTensors.from_trajectories(trajs)
    real, calls = model.step, []

    def step(state):
        out = real(state)
        calls.append(1)
        if len(calls) == 2:  # the second step (frame 1 -> 2) of trajectory 1 diverges
            out[1, 3, 0] = float("nan")
        return out

    model.step = step
    with pytest.raises(FloatingPointError, match=r"non-finite predicted positions at frame 2 .*trajectories \[1\]"):
        rollout(model, data)
