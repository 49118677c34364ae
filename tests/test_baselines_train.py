"""Baseline training (docs/spec.md §7): deterministic seeding, checkpoint/resume, refusals, tiny end-to-end per
method."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from fakes import fake_plate

from ltsgns_pyro.baselines import BaselinePredictor, load_baseline, preset, rollout_metrics, train_baseline
from ltsgns_pyro.baselines.train import CHECKPOINT_NAME

TRAIN = [fake_plate(s, steps=10) for s in range(6)]
TEST = [fake_plate(100 + s, steps=10) for s in range(3)]


def params(model):
    return [p.detach().clone() for p in model.parameters()] + [b.clone() for b in model.buffers()]


@pytest.mark.parametrize("method", ["mgn", "mgn-mp"])
def test_resume_is_bit_identical_to_an_uninterrupted_run(method, tmp_path):
    cfg = replace(preset(f"{method}-plate-tiny"), num_steps=6, checkpoint_every=3, log_every=3)
    straight = train_baseline(cfg, TRAIN)
    first = train_baseline(replace(cfg, num_steps=3), TRAIN, out_dir=tmp_path)
    assert first.step == 3 and (tmp_path / CHECKPOINT_NAME).exists()
    resumed = train_baseline(cfg, TRAIN, out_dir=tmp_path)
    assert resumed.step == 6
    for a, b in zip(params(straight.model), params(resumed.model), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in straight.history]
    loaded = load_baseline(tmp_path)
    assert loaded.config == cfg and loaded.step == 6  # the resumed leg extended num_steps from 3 to 6
    # every field in its place: the loss history is the run's, the CPU time a number of its own
    assert loaded.history == resumed.history and loaded.cpu_s == pytest.approx(resumed.cpu_s)
    assert loaded.wall_s == pytest.approx(resumed.wall_s) and isinstance(loaded.cpu_s, float)
    for a, b in zip(params(straight.model), params(loaded.model), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_seed_fixes_the_run_and_changes_it():
    cfg = replace(preset("mgn-plate-tiny"), num_steps=3)
    a, b = train_baseline(cfg, TRAIN), train_baseline(cfg, TRAIN)
    c = train_baseline(replace(cfg, seed=1), TRAIN)
    assert all(torch.equal(x, y) for x, y in zip(params(a.model), params(b.model), strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(params(a.model), params(c.model), strict=True))


def test_resume_refuses_another_config_or_data(tmp_path):
    cfg = replace(preset("mgn-plate-tiny"), num_steps=2)
    train_baseline(cfg, TRAIN, out_dir=tmp_path)
    with pytest.raises(ValueError, match=r"field lr \(checkpoint 0.001, now 0.002\)"):
        train_baseline(replace(cfg, lr=2e-3), TRAIN, out_dir=tmp_path)
    with pytest.raises(ValueError, match="another training data set"):
        train_baseline(cfg, TRAIN[:-1], out_dir=tmp_path)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt: not a readable baseline checkpoint"):
        load_baseline(tmp_path / "bad.pt")


@pytest.mark.parametrize("method", ["mgn", "mgn-m", "mgn-mp"])
def test_tiny_train_and_rollout_beats_nothing_moves(method):
    # the auto-scaled phase basis starts MGN(MP) from larger random motions than a step model: more steps
    cfg = replace(preset(f"{method}-plate-tiny"), num_steps=200 if method == "mgn-mp" else 60)
    res = train_baseline(cfg, TRAIN)
    assert res.history[-1]["loss"] < 0.3 * res.history[0]["loss"]
    pred = BaselinePredictor(res).predict(TEST)
    truth = torch.as_tensor(np.stack([t.mesh_pos for t in TEST]), dtype=pred.dtype)
    m = rollout_metrics(pred, truth)
    still = rollout_metrics(truth[:, :1].expand_as(truth).clone(), truth)
    assert torch.isfinite(pred).all() and pred.shape == truth.shape
    assert float(m["rollout_mse"].mean()) < 0.7 * float(still["rollout_mse"].mean())
    assert float(m["last_mse"].mean()) < float(still["last_mse"].mean())


def test_max_wall_s_stops_training_and_a_resume_may_extend_it(tmp_path, monkeypatch):
    import ltsgns_pyro.baselines.train as train_mod

    class Clock:  # every perf_counter call advances 1 s: each optimiser step costs exactly 1 s of wall time
        now = 0.0  # and 0.75 s of CPU time
        cpu = 0.0

        @classmethod
        def perf_counter(cls):
            cls.now += 1.0
            return cls.now

        @classmethod
        def process_time(cls):
            cls.cpu += 0.75
            return cls.cpu

    monkeypatch.setattr(train_mod, "time", Clock)
    cfg = replace(preset("mgn-plate-tiny"), num_steps=50, max_wall_s=3.5, checkpoint_every=100)
    res = train_baseline(cfg, TRAIN, out_dir=tmp_path)
    assert res.step == 4 and res.wall_s == pytest.approx(4.0)  # steps start while wall_s < 3.5
    assert load_baseline(tmp_path).step == 4  # the final checkpoint is written on the wall-time stop
    more = train_baseline(replace(cfg, max_wall_s=6.0), TRAIN, out_dir=tmp_path)
    assert more.step == 6
    cpu = train_baseline(replace(cfg, budget_clock="cpu"), TRAIN, out_dir=tmp_path / "cpu")
    assert cpu.step == 5 and cpu.cpu_s == pytest.approx(3.75)  # the CPU clock: 0.75 s per step, 5 steps to 3.5 s
