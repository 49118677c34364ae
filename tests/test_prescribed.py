"""Prescribed mesh nodes (docs/spec.md §1, §7): the scenes' boundary sets on the recorded mesh, stored in the data
(schema 2, derived for schema 1 files), masked in MGN's noise and loss, following the data in rollouts; and
the same boundary condition for every evaluated method (``TaskBatch.prescribed_pos``, ``apply_prescribed``)."""

from __future__ import annotations

from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from fakes import fake_plate

from inference import SemtruxConfig
from ltsgns_pyro.baselines import BaselinePredictor, MeshStepModel, MGNConfig, TrajectoryTensors, preset, rollout
from ltsgns_pyro.baselines.train import Topology, TrainResult
from ltsgns_pyro.data.hdf5 import DatasetError, Normalization, TrajectoryFile, write_trajectories
from ltsgns_pyro.evaluate import (
    BaselineTaskPredictor,
    LTSGNSPredictor,
    NothingMovesPredictor,
    Prediction,
    evaluate,
    interval_coverage,
)
from ltsgns_pyro.families import family
from ltsgns_pyro.lazy_tasks import LazyTaskSet
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.scenes import (
    build_plate_scene,
    build_tissue_scene,
    generate_plate,
    plate_prescribed,
    tissue_prescribed,
)
from ltsgns_pyro.scenes.tissue import MID_LAYER, N_SIDE
from ltsgns_pyro.tasks import TaskSet, apply_prescribed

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
        h.attrs["generator_version"] = family("plate").generator_version + "-old"
    with pytest.raises(DatasetError, match=r"v1\.h5.*schema_version 1.*no prescribed-node mask.*regenerate"):
        TrajectoryFile(path)
    with h5py.File(path, "a") as h:
        h.attrs["schema_version"] = 2
        h.attrs["generator_version"] = family("plate").generator_version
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


# ---- the same boundary condition for every method at prediction time ---------------------------------------


def gripped_plate(seed: int, steps: int = 10):
    """``fake_plate`` with one top node gripped (its column depends on the seed, as the tissue's gripper) and
    moved along a scripted path, besides the fixed bottom row: prescribed nodes that do *not* stay put."""
    tr = fake_plate(seed, steps=steps)
    node = 3 * 4 + seed % 4
    mask, pos = tr.prescribed.copy(), tr.mesh_pos.copy()
    mask[node] = True
    pos[:, node] = pos[0, node] + np.linspace(0, 0.3, steps + 1)[:, None] * np.array([1.0, 0.5])
    return replace(tr, mesh_pos=pos, prescribed=mask)


TRAJS = [gripped_plate(s) for s in range(3)]


def _recorded(batch, trajs=TRAJS):
    """``[B, Q, N, D]`` recorded positions at the batch's target steps and ``[B, Q, N, D]`` prescribed mask."""
    pos = torch.as_tensor(np.stack([trajs[int(i)].mesh_pos for i in batch.traj_index]), dtype=batch.dtype)
    pos = pos[:, batch.target_steps]
    mask = torch.as_tensor(np.stack([trajs[int(i)].prescribed for i in batch.traj_index]))
    return pos, mask[:, None, :, None].expand_as(pos)


def _lts_model(tasks):
    torch.manual_seed(0)
    return LTSGNS(tasks.graphs.spec, ModelConfig(latent=16, num_blocks=2, repeats=1, decoder_hidden=16, z_dim=2))


def test_batch_carries_the_recorded_path_of_prescribed_nodes_and_nothing_else():
    tasks = TaskSet(TRAJS)
    batch = next(tasks.test_batches(3))
    pos, fixed = _recorded(batch)
    assert batch.prescribed.shape == (3, 16) and batch.prescribed.sum(1).tolist() == [5, 5, 5]
    assert not torch.equal(batch.prescribed[0], batch.prescribed[1])  # per task: the gripped node differs
    assert batch.prescribed_pos.shape == pos.shape
    assert torch.equal(batch.prescribed_pos[fixed], pos[fixed])  # bit for bit the recorded path
    assert torch.equal(batch.prescribed_pos[fixed], batch.target_pos[fixed])
    assert float(batch.prescribed_pos[~fixed].abs().max()) == 0.0  # no truth of the predicted nodes
    assert float((pos[:, -1] - pos[:, 0])[fixed[:, 0]].abs().max()) > 0.1  # the gripped nodes move
    truthless = batch.without_truth()
    assert truthless.target_pos is None and truthless.prescribed_pos is batch.prescribed_pos
    train = next(tasks.train_batches(0, batch_cost=10))
    assert train.prescribed is not None and train.prescribed_pos is None  # no target steps, no path
    with pytest.raises(ValueError, match="prescribed_pos: must be 0 at nodes that are not prescribed"):
        replace(batch, prescribed_pos=batch.target_pos)
    with pytest.raises(ValueError, match="TaskBatch.prescribed_pos: expected"):
        replace(batch, prescribed_pos=batch.prescribed_pos[:, 1:])
    with pytest.raises(ValueError, match="prescribed_pos: given without target_steps"):
        replace(batch, target_steps=None, target_pos=None)


def test_apply_prescribed_overwrites_prescribed_nodes_only():
    batch = next(TaskSet(TRAJS).test_batches(3))
    pos, fixed = _recorded(batch)
    pred = torch.randn((4, *pos.shape), generator=torch.Generator().manual_seed(0))
    out = apply_prescribed(pred, batch)
    for s in range(4):
        assert torch.equal(out[s][fixed], pos[fixed]) and torch.equal(out[s][~fixed], pred[s][~fixed])
    with pytest.raises(ValueError, match=r"not \[\.\.\., B, Q, N, D\]"):
        apply_prescribed(pred[..., 1:, :, :], batch)
    train = next(TaskSet(TRAJS).train_batches(0, batch_cost=10))
    with pytest.raises(ValueError, match="no prescribed_pos; build it with target_steps"):
        apply_prescribed(pred[0, : train.num_tasks], train)


def test_lazy_batches_carry_the_same_boundary_condition(tmp_path):
    trajs = [gripped_plate(s, steps=100) for s in range(3)]  # 37 kB of positions each
    path = write_trajectories(tmp_path / "g.h5", trajs, task="plate", split="test",
                              normalization=Normalization(np.zeros(2), 1.0), base_seed=0, nu_mode="x")
    eager = TaskSet(TrajectoryFile(path), num_anchors=4)
    # no cache; and a graph store with a cache that keeps the static entries but no whole trajectory, so that
    # the masks of the second pass come from the static entries (LazyTaskSet._gather_frames)
    for kw in (dict(cache_mb=0.0), dict(cache_mb=0.03, graph_store=tmp_path / "store")):
        lazy = LazyTaskSet(path, num_anchors=4, **kw)
        for k in range(2):
            if k and "graph_store" in kw:
                assert len(lazy.static_cache) == 3 and len(lazy.cache) == 0
            pairs = [(next(eager.test_batches(5, batch_size=2)), next(lazy.test_batches(5, batch_size=2))),
                     (next(eager.train_batches(0)), next(lazy.train_batches(0)))]
            for a, b in pairs:
                assert torch.equal(a.prescribed, b.prescribed)
                assert (a.prescribed_pos is None) == (b.prescribed_pos is None)
                if a.prescribed_pos is not None:
                    assert a.prescribed_pos.dtype == b.prescribed_pos.dtype
                    assert torch.equal(a.prescribed_pos, b.prescribed_pos)


def test_ltsgns_predictions_follow_the_recorded_path_and_are_unchanged_elsewhere():
    tasks = TaskSet(TRAJS)
    model = _lts_model(tasks)
    pred = LTSGNSPredictor(model, len(tasks), SemtruxConfig(num_components=1, dim=2, samples_per_component=4),
                           iters=2, calibration_samples=8)
    batch = next(tasks.test_batches(4)).without_truth()
    pos, fixed = _recorded(batch)
    out = pred(batch, 3)
    with torch.no_grad():  # the same z again (seeded streams): the raw decoder predictions
        enc = model.encode(batch)
        raw_single = model.predict(batch, pred._z(1, batch, 0)[0], encoding=enc)
        raw_mean = model.predict(batch, pred._z(3, batch, 1), encoding=enc).mean(0)
    for got, raw in ((out.single, raw_single), (out.mean, raw_mean)):
        assert torch.equal(got[fixed], pos[fixed]) and torch.equal(got[~fixed], raw[~fixed])
        assert float((raw - pos)[fixed].abs().max()) > 1e-3  # without the overwrite they would differ
    for d in out.draws:
        assert torch.equal(d[fixed], pos[fixed])
    spread = out.draws.std(0)  # the latent draws: z's spread only; the evaluation adds the noise σ
    assert float(spread[fixed].abs().max()) == 0.0 and float(spread[~fixed].max()) > 0.0
    assert out.noise_sigma == pred.sigma > 0


def test_mgn_mp_follows_the_recorded_path_and_mgn_rollouts_still_do():
    tasks = TaskSet(TRAJS)
    model = _lts_model(tasks)
    res = TrainResult(replace(preset("mgn-mp-plate-tiny"), mp=model.config), model, Topology.of(TRAJS[0]))
    full = BaselinePredictor(res).predict(TRAJS)  # frames 0..T
    data = torch.as_tensor(np.stack([t.mesh_pos for t in TRAJS]), dtype=full.dtype)
    fixed = torch.as_tensor(np.stack([t.prescribed for t in TRAJS]))[:, None, :, None].expand_as(full)
    batch = next(tasks.test_batches(2))
    with torch.no_grad():
        raw = model.predict(batch, torch.zeros(3, 2))
    assert torch.equal(full[fixed], data[fixed])
    torch.testing.assert_close(full[~fixed], raw[~fixed], rtol=1e-6, atol=1e-6)
    assert float((raw - data)[fixed].abs().max()) > 1e-3
    via_eval = BaselineTaskPredictor(res, tasks)(batch.without_truth(), 1)
    assert torch.equal(via_eval.single, full)
    # MGN: the rollout steps along the recorded path; the batch's boundary condition is that same path
    mgn = MeshStepModel.for_task("plate", 2, TRAJS[0].edges, TRAJS[0].collider_faces, SMALL)
    roll = rollout(mgn, TrajectoryTensors.from_trajectories(TRAJS))
    assert torch.equal(roll[fixed], data[fixed]) and float((roll - data)[~fixed].abs().max()) > 0
    assert torch.equal(apply_prescribed(roll, batch), roll)


def test_nothing_moves_holds_the_anchor_and_the_boundary_condition():
    batch = next(TaskSet(TRAJS).test_batches(1)).without_truth()
    pos, fixed = _recorded(batch)
    out = NothingMovesPredictor()(batch, 1).single
    anchor = batch.anchor_pos.unsqueeze(1).expand_as(out)
    assert torch.equal(out[fixed], pos[fixed]) and torch.equal(out[~fixed], anchor[~fixed])


def test_coverage_counts_free_nodes_only():
    # S = 101 draws spread over [-1, 1] at every coordinate; truth 0 (inside) at nodes 0, 1, 5 (outside) at 2
    draws = torch.linspace(-1, 1, 101).reshape(101, 1, 1, 1, 1).expand(101, 1, 3, 4, 2).clone()
    truth = torch.zeros(1, 3, 4, 2)
    truth[:, :, 2] = 5.0
    draws[:, :, :, 3] = 7.0  # node 3 is prescribed: zero spread, equal to its truth
    truth[:, :, 3] = 7.0
    steps = torch.arange(3)
    free = torch.tensor([[True, True, True, False]])
    assert float(interval_coverage(draws, truth, steps)) == pytest.approx(3 / 4)
    assert float(interval_coverage(draws, truth, steps, free=free)) == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="free must be a bool mask"):
        interval_coverage(draws, truth, steps, free=free[:, :3])


def test_evaluate_gives_predictors_the_boundary_condition_but_not_the_truth():
    seen = []

    class Spy:
        name = "spy"

        def __call__(self, batch, num_samples):
            seen.append((batch.target_pos, batch.prescribed_pos))
            pred = apply_prescribed(torch.zeros_like(batch.prescribed_pos), batch)
            return Prediction(pred, pred, None, 0.0, 0.0)

    tasks = TaskSet(TRAJS)
    res = evaluate([Spy(), NothingMovesPredictor()], tasks, [2], batch_size=2)
    assert len(seen) == 2 and all(t is None and p is not None for t, p in seen)
    # MSE over all mesh nodes: the prescribed ones add 0 (the spy predicts 0 at the free nodes)
    truth = torch.as_tensor(np.stack([t.mesh_pos for t in TRAJS]), dtype=torch.float32)
    free = ~torch.as_tensor(np.stack([t.prescribed for t in TRAJS]))[:, None, :, None].expand_as(truth)
    want = (truth[:, 1:] * free[:, 1:]).square().double().mean(dim=(1, 2, 3)).mean()
    assert res.row("spy", 2)["rollout_mse"] == pytest.approx(float(want), rel=1e-6)


def test_coverage_is_one_fraction_per_task_with_its_own_free_nodes():
    # two tasks with different free-node counts: task 0 counts nodes 0-2 (2 of 3 inside), task 1 nodes 0-1 (both)
    draws = torch.linspace(-1, 1, 101).reshape(101, 1, 1, 1, 1).expand(101, 2, 3, 4, 2).clone()
    truth = torch.zeros(2, 3, 4, 2)
    truth[0, :, 2] = 5.0
    truth[:, :, 3] = 9.0
    free = torch.tensor([[True, True, True, False], [True, True, False, False]])
    cov = interval_coverage(draws, truth, torch.arange(3), free=free)
    assert cov.shape == (2,)
    torch.testing.assert_close(cov, torch.tensor([2 / 3, 1.0], dtype=torch.float64))


def test_ltsgns_bfloat16_prediction_is_close_to_float32_and_keeps_the_recorded_path():
    """``prediction_dtype="bfloat16"``: the same inference (float32, same seeded streams), the prediction under
    autocast within bf16 rounding of the float32 one, returned in the model's dtype, the recorded path exact."""
    tasks = TaskSet(TRAJS)
    model = _lts_model(tasks)
    cfg = SemtruxConfig(num_components=1, dim=2, samples_per_component=4)
    batch = next(tasks.test_batches(4)).without_truth()
    pos, fixed = _recorded(batch)
    out32 = LTSGNSPredictor(model, len(tasks), cfg, iters=2, calibration_samples=8)(batch, 3)
    out16 = LTSGNSPredictor(model, len(tasks), cfg, iters=2, calibration_samples=8, prediction_dtype="bfloat16")(
        batch, 3)
    for a, b in ((out32.single, out16.single), (out32.mean, out16.mean), (out32.draws, out16.draws)):
        assert b.dtype == a.dtype == next(model.parameters()).dtype
        # bf16 keeps 8 bits (relative 0.4 %) of every matrix-product input, the coordinates included (|x| ~ 1)
        assert 0 < float((a - b).abs().max()) <= 2e-2 * float(a.abs().max())
    for got in (out16.single, out16.mean, *out16.draws):
        assert torch.equal(got[fixed], pos[fixed])
    with pytest.raises(ValueError, match="prediction_dtype"):
        LTSGNSPredictor(model, len(tasks), cfg, prediction_dtype="float16")
    with pytest.raises(ValueError, match="float32 model"):  # autocast would leave a float64 model as it is
        LTSGNSPredictor(model.double(), len(tasks), cfg, prediction_dtype="bfloat16")(batch.to(dtype=torch.float64), 3)
