"""MGN, MGN(M), MGN(MP) (docs/spec.md §7): noise correction, normalisers, rollouts, rebuilt graphs, ν input, z ≡ 0."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from fakes import fake_plate

from ltsgns_pyro.baselines import (
    BaselineConfig,
    BaselinePredictor,
    MeshStepModel,
    MGNConfig,
    OnlineNormalizer,
    TrajectoryTensors,
    future_batch,
    mgn_mp_loss,
    noisy_training_pair,
    predict_mgn_mp,
    preset,
    preset_names,
    rollout,
    zero_latent,
)
from ltsgns_pyro.baselines.train import Topology, TrainResult
from ltsgns_pyro.graph import AnchorGraphBuilder, GraphSpec, build_graph, unbatch_graphs
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.tasks import TaskSet, apply_prescribed

SMALL = MGNConfig(latent=16, num_blocks=2, decoder_hidden=16, decoder_layers=1)


def fake_tissue(seed: int, steps: int = 8) -> Trajectory:
    """A 3D tissue-like trajectory: the fake plate lifted to z = 0 and bent out of plane, one gripper node."""
    p = fake_plate(seed, steps=steps)
    t = np.linspace(0, 1, steps + 1)[:, None, None]
    z = 0.1 * t * (p.mesh_pos[..., 1:2] + 1) ** 2
    grip = p.mesh_pos[:, -1:, :]
    return replace(
        p, task="tissue", mesh_pos=np.concatenate([p.mesh_pos, z], 2),
        collider_pos=np.concatenate([grip, z[:, -1:]], 2), collider_faces=np.zeros((0, 3), dtype=np.int64),
    )


def make_model(trajs, config=SMALL, dtype=torch.float64, warm=True):
    torch.manual_seed(0)
    tr = trajs[0]
    model = MeshStepModel.for_task(tr.task, tr.dim, tr.edges, tr.collider_faces, config).to(dtype)
    data = TrajectoryTensors.from_trajectories(trajs, dtype=dtype)
    if warm:  # fill the normalisers with data statistics, as training does
        steps = torch.arange(data.num_steps)
        for b in range(data.num_trajectories):
            model.train()
            model.loss(data.state(torch.full_like(steps, b), steps), data.mesh_pos[b, 1:])
        model.eval()
    return model, data


# ---- noise and target correction ---------------------------------------------------------------------


def test_noise_free_target_is_the_increment_and_reproduces_the_next_state():
    model, data = make_model([fake_plate(s) for s in range(2)])
    traj, step = torch.tensor([0, 1, 1]), torch.tensor([0, 4, 9])
    state, nxt = data.state(traj, step), data.mesh_pos[traj, step + 1]
    same, target = noisy_training_pair(state, nxt, 0.0)
    assert same.pos is state.pos
    torch.testing.assert_close(target, nxt - state.pos, rtol=0, atol=0)
    # a model whose output is the normalised target reproduces the next state exactly (identity case)
    torch.testing.assert_close(model.integrate(state, model.target_norm(target)), nxt, rtol=0, atol=1e-12)


def test_noisy_target_is_corrected_back_to_the_true_next_state():
    model, data = make_model([fake_plate(s) for s in range(2)])
    traj, step = torch.zeros(10, dtype=torch.long), torch.arange(10)
    state, nxt = data.state(traj, step), data.mesh_pos[traj, step + 1]
    g = torch.Generator().manual_seed(3)
    noisy, target = noisy_training_pair(state, nxt, 0.01, g)
    eps = noisy.pos - state.pos
    free = state.free()
    assert int((~free).sum()) == 10 * 4 and float(eps[~free].abs().max()) == 0.0  # prescribed nodes: no noise
    e = eps[free]
    assert abs(float(e.std()) - 0.01) < 0.001 and abs(float(e.mean())) < 0.003  # 240 draws: ~4 standard errors
    torch.testing.assert_close(noisy.prev, state.prev, rtol=0, atol=0)  # only the current positions move
    torch.testing.assert_close(target, (nxt - state.pos) - eps, rtol=0, atol=1e-15)
    torch.testing.assert_close(model.integrate(noisy, model.target_norm(target)), nxt, rtol=0, atol=1e-12)
    again, _ = noisy_training_pair(state, nxt, 0.01, torch.Generator().manual_seed(3))
    torch.testing.assert_close(again.pos, noisy.pos, rtol=0, atol=0)  # seeded


# ---- normalisers -------------------------------------------------------------------------------------


def test_normalizer_statistics_freezing_and_floor():
    norm = OnlineNormalizer(3, max_updates=2, epsilon=1e-6)
    x = torch.ones(2, 3)
    torch.testing.assert_close(norm(x), x)  # identity before any update
    rng = np.random.default_rng(0)
    a, b = rng.normal(2.0, 3.0, size=(50, 3)), rng.normal(-1.0, 0.5, size=(4, 5, 3))
    a[:, 2] = 7.0  # a constant feature in the first batch ...
    b[..., 2] = 7.0  # ... and the second
    norm.update(torch.as_tensor(a, dtype=torch.float32))
    assert not norm.frozen
    norm.update(torch.as_tensor(b))
    assert norm.frozen and int(norm.num_updates) == 2
    rows = np.concatenate([a, b.reshape(-1, 3)])
    np.testing.assert_allclose(norm.mean().numpy(), rows.mean(0), rtol=1e-6)
    np.testing.assert_allclose(norm.std().numpy()[:2], rows.std(0)[:2], rtol=1e-6)
    assert float(norm.std()[2]) == 1e-6  # floored, so the constant feature maps to 0, not inf
    before = (norm.mean().clone(), norm.std().clone())
    norm.update(torch.full((100, 3), 1e3))  # frozen: ignored
    torch.testing.assert_close((norm.mean(), norm.std()), before, rtol=0, atol=0)
    y = norm(torch.as_tensor(rows))
    np.testing.assert_allclose(y[:, :2].mean(0).numpy(), 0, atol=1e-6)  # a went in as float32
    np.testing.assert_allclose(y[:, :2].std(0, unbiased=False).numpy(), 1, rtol=1e-6)
    assert torch.all(y[:, 2].abs() < 1e-6)
    torch.testing.assert_close(norm.inverse(y), torch.as_tensor(rows))
    other = OnlineNormalizer(3, max_updates=2, epsilon=1e-6)
    other.load_state_dict(norm.state_dict())  # travels with checkpoints
    assert other.frozen and torch.equal(other.mean(), norm.mean())


def test_normalisers_accumulate_only_in_training_loss():
    model, data = make_model([fake_plate(0)], warm=False)
    state, nxt = data.state(torch.tensor([0, 0]), torch.tensor([1, 2])), data.mesh_pos[0, 2:4]
    model.train()
    model.loss(state, nxt)
    counts = [int(n.num_updates) for n in (model.node_norm, model.edge_norm, model.target_norm)]
    assert counts == [1, 1, 1]
    model.eval()
    model.loss(state, nxt)
    rollout(model, data)
    assert [int(n.num_updates) for n in (model.node_norm, model.edge_norm, model.target_norm)] == counts


# ---- rollouts ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("make_traj", [fake_plate, fake_tissue], ids=["plate", "tissue"])
def test_rollout_shape_determinism_and_batching(make_traj):
    trajs = [make_traj(s) for s in range(3)]
    model, data = make_model(trajs, dtype=torch.float32)
    pred = rollout(model, data)
    t, n, d = data.num_steps, trajs[0].mesh_pos.shape[1], trajs[0].dim
    assert pred.shape == (3, t + 1, n, d) and torch.isfinite(pred).all()
    torch.testing.assert_close(pred[:, 0], data.mesh_pos[:, 0], rtol=0, atol=0)
    assert not pred.requires_grad
    torch.testing.assert_close(rollout(model, data), pred, rtol=0, atol=0)  # deterministic
    one = TrajectoryTensors.from_trajectories(trajs[1:2])
    torch.testing.assert_close(rollout(model, one)[0], pred[1], rtol=1e-4, atol=1e-5)  # batching is exact
    part = rollout(model, data, anchor=3, num_steps=4)
    assert part.shape == (3, 5, n, d)
    torch.testing.assert_close(part[:, 0], data.mesh_pos[:, 3], rtol=0, atol=0)
    with pytest.raises(ValueError, match="anchor"):
        rollout(model, data, anchor=5, num_steps=t)


def test_rollout_rebuilds_collider_edges_from_predicted_positions():
    trajs = [fake_plate(s) for s in range(2)]
    model, data = make_model(trajs)
    seen = []
    build = model.builder.__call__

    class Recorder:
        spec = model.builder.spec

        def __call__(self, *args):
            g = build(*args)
            seen.append(([a.clone() for a in args], g))
            return g

    model.builder = Recorder()
    pred = rollout(model, data)
    assert len(seen) == data.num_steps
    spec = model.spec
    for k, ((rest, now, coll, vel), g) in enumerate(seen):
        torch.testing.assert_close(now, pred[:, k], rtol=0, atol=0)  # the graph of step k sees the prediction
        torch.testing.assert_close(coll, data.collider_pos[:, k], rtol=0, atol=0)  # kinematic: recorded path
        for b, part in enumerate(unbatch_graphs(g)):
            ref = build_graph(spec, rest[b].numpy(), now[b].numpy(), trajs[b].edges, coll[b].numpy(),
                              vel[b].numpy(), trajs[b].collider_faces, dtype=torch.float64)
            torch.testing.assert_close(part.edge_index, ref.edge_index, rtol=0, atol=0)
            torch.testing.assert_close(part.edge_features, ref.edge_features, rtol=0, atol=1e-12)


# ---- MGN(M) ------------------------------------------------------------------------------------------


def test_mgn_m_prediction_depends_on_nu_and_mgn_does_not():
    trajs = [fake_plate(0)]
    for use, changes in ((True, True), (False, False)):
        model, data = make_model(trajs, replace(SMALL, use_material=use))
        state = data.state(torch.tensor([0]), torch.tensor([3]))
        a = model.step(state)
        b = model.step(replace(state, nu=state.nu + 0.5))
        assert (not torch.allclose(a, b, atol=1e-9)) == changes
    with_nu = MeshStepModel.for_task("plate", 2, trajs[0].edges, None, replace(SMALL, use_material=True))
    assert with_nu.node_dim == model.node_dim + 1


# ---- MGN(MP) -----------------------------------------------------------------------------------------


def _mp_model():
    torch.manual_seed(0)
    trajs = [fake_plate(s, steps=12) for s in range(3)]
    tasks = TaskSet(trajs, AnchorGraphBuilder.for_task("plate", 2))
    return trajs, tasks, LTSGNS(tasks.graphs.spec, ModelConfig(latent=16, num_blocks=2, repeats=2, decoder_hidden=16))


def test_mgn_mp_is_ltsgns_with_zero_latent():
    trajs, tasks, model = _mp_model()
    batch = next(tasks.test_batches(4))
    z0 = torch.zeros(batch.num_tasks, model.config.z_dim)
    torch.testing.assert_close(predict_mgn_mp(model, batch), model.predict(batch, z0), rtol=0, atol=0)
    assert not torch.allclose(model.predict(batch, torch.ones_like(z0)), model.predict(batch, z0))
    # the predictor evaluates the same z = 0 model from frame 0 on all frames 0..T
    res = TrainResult(replace(preset("mgn-mp-plate-tiny"), mp=model.config), model, Topology.of(trajs[0]))
    full = BaselinePredictor(res).predict(trajs)
    steps = torch.arange(tasks.num_steps + 1)
    # prescribed nodes (the bottom row) take their recorded path (the boundary condition, test_prescribed.py)
    torch.testing.assert_close(full, apply_prescribed(model.predict(batch, z0, steps=steps), batch), rtol=1e-6,
                               atol=1e-6)


def test_mgn_mp_loss_is_the_zero_z_gaussian_nll():
    _, tasks, model = _mp_model()
    batch = future_batch(tasks, [0, 2], anchor=3)
    assert batch.context_size == tasks.num_steps - 3
    mse = mgn_mp_loss(model, batch)
    count = batch.context_pos.numel()
    nll = -model.log_likelihood(batch, zero_latent(model, 2), sigma=1.0).sum()
    torch.testing.assert_close(nll, 0.5 * count * (mse + math.log(2 * math.pi)), rtol=1e-5, atol=0)


# ---- configs -----------------------------------------------------------------------------------------


def test_presets_are_valid_and_round_trip():
    names = preset_names()
    assert len(names) == 18
    for name in names:
        cfg = preset(name)
        assert BaselineConfig.from_dict(cfg.to_dict()) == cfg
    paper = preset("mgn-tissue-paper")
    assert (paper.mgn.latent, paper.mgn.num_blocks, paper.mgn.repeats, paper.lr) == (128, 5, 1, 5e-4)
    assert paper.mgn.noise_std == 0.01 and not paper.mgn.use_material and preset("mgn-m-plate-paper").mgn.use_material
    mp = preset("mgn-mp-tissue-paper").mp
    assert (mp.latent, mp.num_blocks, mp.repeats, mp.decoder_hidden) == (128, 5, 2, 256)
    assert preset("mgn-mp-plate-paper").mp.decoder_hidden == 128
    from ltsgns_pyro.train.config import preset as ltsgns_preset

    for task, budget in (("plate", 1800.0), ("tissue", 3600.0)):  # one budget for every *-cpu method
        assert ltsgns_preset(f"{task}-cpu").train.max_wall_s == budget
        assert preset(f"mgn-mp-{task}-cpu").mp == ltsgns_preset(f"{task}-cpu").model  # LTS-GNS with z = 0
        assert all(preset(f"{m}-{task}-cpu").max_wall_s == budget for m in ("mgn", "mgn-m", "mgn-mp"))


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="use_material"):
        BaselineConfig(method="mgn-m", task="plate")
    with pytest.raises(ValueError, match="method"):
        BaselineConfig(method="gns", task="plate")
    with pytest.raises(ValueError, match="noise_std"):
        MGNConfig(noise_std=-1.0)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['lattent'\] in \[mgn\]"):
        BaselineConfig.from_dict({"method": "mgn", "task": "plate", "mgn": {"lattent": 3}}, source="x.toml")
    with pytest.raises(ValueError, match="unknown baseline preset"):
        preset("mgn-plate-huge")
    with pytest.raises(ValueError, match="world_edges"):
        MeshStepModel(GraphSpec.for_task("plate", 2), np.zeros((1, 2), dtype=np.int64), None)
