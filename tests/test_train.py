"""Meta-training (docs/spec.md §7): θ step, checkpoints, SIGKILL + resume bit-identical, divergence, refused
checkpoints,
evaluation outputs and a reduced main job."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from ltsgns_pyro import cli
from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.model import ModelConfig
from ltsgns_pyro.train import DataConfig, EvalConfig, RunConfig, TrainConfig, train
from ltsgns_pyro.train.checkpoint import load_checkpoint
from ltsgns_pyro.train.components import build_model, load_tasks
from ltsgns_pyro.train.loop import epoch_batches, make_guide
from ltsgns_pyro.train.main_job import main_job
from ltsgns_pyro.train.step import theta_step

ROOT = Path(__file__).resolve().parents[1]

MICRO = RunConfig(
    model=ModelConfig(latent=8, num_blocks=1, repeats=1, decoder_hidden=8, decoder_layers=1),
    data=DataConfig(num_anchors=3, batch_cost=6.0, context_max=8),
    train=TrainConfig(
        epochs=3, batches_per_epoch=3, lr=1e-3, z_samples=4, samples_per_component=4, validate_every=1, val_iters=2,
        checkpoint_every_steps=1,
    ),
    eval=EvalConfig(iters=2, samples_per_component=4, contexts=(1, 3), samples=2, calibration_samples=19),
)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("plate")
    generate_dataset("plate", d, sizes=(2, 1, 2), seed=3, workers=1, progress=False)
    return d


def _tensors(ck):
    out = {}
    for part in ("model", "guide"):
        out.update({f"{part}.{k}": v for k, v in ck[part].items()})
    for i, st in ck["optimizer"]["state"].items():
        out.update({f"adam.{i}.{k}": v for k, v in st.items()})
    return out


def _same(a, b):
    ta, tb = _tensors(a), _tensors(b)
    assert ta.keys() == tb.keys()
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k


def _train_cmd(cfg_file, data_dir, out, resume=False):
    cmd = [sys.executable, "-m", "ltsgns_pyro.cli", "train", "--config", str(cfg_file), "--data", str(data_dir),
           "--out", str(out), "--threads", "1", "--quiet"]
    return cmd + (["--resume"] if resume else [])


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_WAIT_POLICY": "PASSIVE"}


def test_sigkilled_run_resumes_bit_identical(data_dir, tmp_path):
    cfg_file = tmp_path / "micro.toml"
    cfg_file.write_text(MICRO.to_toml())
    ref = tmp_path / "ref"
    subprocess.run(_train_cmd(cfg_file, data_dir, ref), env=_env(), check=True, capture_output=True, timeout=300)
    run = tmp_path / "killed"
    p = subprocess.Popen(_train_cmd(cfg_file, data_dir, run), env=_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    metrics = run / "metrics.csv"
    deadline = time.time() + 240
    while time.time() < deadline and p.poll() is None:  # kill in the middle of epoch 1 (steps 4..6)
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 5:
            break
        time.sleep(0.02)
    assert p.poll() is None, "the run finished before it could be killed"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    killed_at = load_checkpoint(run / "last.pt")["step"]
    assert 0 < killed_at < 9
    subprocess.run(_train_cmd(cfg_file, data_dir, run, resume=True), env=_env(), check=True, capture_output=True,
                   timeout=300)
    a, b = load_checkpoint(ref / "last.pt"), load_checkpoint(run / "last.pt")
    assert a["step"] == b["step"] == 9 and a["epoch"] == b["epoch"] == 3
    _same(a, b)
    _same(load_checkpoint(ref / "best.pt"), load_checkpoint(run / "best.pt"))
    strip = lambda p: [ln.rsplit(",", 3)[0] for ln in p.read_text().splitlines()]  # noqa: E731 - drop timings
    assert strip(ref / "metrics.csv") == strip(run / "metrics.csv")
    assert len(strip(run / "metrics.csv")) == 10
    vstrip = lambda p: [ln.rsplit(",", 2)[0] for ln in p.read_text().splitlines()]  # noqa: E731
    assert vstrip(ref / "validation.csv") == vstrip(run / "validation.csv") and len(vstrip(ref / "validation.csv")) == 4


def test_checkpoint_from_other_config_or_data_is_refused(data_dir, tmp_path):
    out = tmp_path / "run"
    cfg = replace(MICRO, train=replace(MICRO.train, epochs=1))
    train(cfg, data_dir, out, progress=False, log=lambda s: None)
    with pytest.raises(ValueError, match="already holds a run"):
        train(cfg, data_dir, out, progress=False)
    other = replace(cfg, train=replace(cfg.train, lr=2e-3))
    with pytest.raises(ValueError, match=r"train\.lr is 0\.001 there, 0\.002 here"):
        train(other, data_dir, out, resume=True, progress=False)
    d2 = tmp_path / "other_data"
    generate_dataset("plate", d2, sizes=(2, 1, 1), seed=4, workers=1, progress=False)
    with pytest.raises(ValueError, match="another data set: the train file's fingerprint"):
        train(cfg, d2, out, resume=True, progress=False)
    with pytest.raises(ValueError, match="seed"):
        train(cfg, data_dir, out, resume=True, seed=5, progress=False)


def _fake_clock(monkeypatch, seconds=1.0):
    """The loop's wall clock advances exactly ``seconds`` per θ step and not otherwise (a deterministic clock
    for the wall-time budget, which times batch assembly + θ step)."""
    import time as real_time

    import ltsgns_pyro.train.loop as loop_mod

    class Clock:
        now = 0.0
        process_time = staticmethod(real_time.process_time)

        @classmethod
        def perf_counter(cls):
            return cls.now

    real = loop_mod.theta_step

    def step(*a, **k):
        out = real(*a, **k)
        Clock.now += seconds
        return replace(out, step_s=seconds)

    monkeypatch.setattr(loop_mod, "time", Clock)
    monkeypatch.setattr(loop_mod, "theta_step", step)
    step.clock = Clock
    return loop_mod, step


def test_wall_time_budget_stops_validates_and_resumes_to_the_same_run(data_dir, tmp_path, monkeypatch):
    loop_mod, step = _fake_clock(monkeypatch)
    cfg = replace(MICRO, train=replace(MICRO.train, max_wall_s=4.5, validate_every=0))  # 9 steps planned
    ref = train(cfg, data_dir, tmp_path / "ref", progress=False, log=lambda s: None)
    assert ref.budget_stop and ref.steps == 5 and ref.train_s == 5.0 and ref.epochs == 1  # mid-epoch 1 (3 per epoch)
    ck = load_checkpoint(tmp_path / "ref" / "last.pt")
    assert (ck["step"], ck["epoch"], ck["step_in_epoch"], ck["train_s"], ck["val_step"]) == (5, 1, 2, 5.0, 5)
    val_rows = (tmp_path / "ref" / "validation.csv").read_text().splitlines()
    assert len(val_rows) == 2 and val_rows[1].split(",")[1] == "5"  # validated once, at the budget's last step
    assert (tmp_path / "ref" / "best.pt").exists() and ref.best_val == ref.last_val < float("inf")
    again = train(cfg, data_dir, tmp_path / "ref", resume=True, progress=False, log=lambda s: None)
    assert again.steps == 5 and again.budget_stop  # a finished budget run resumed does nothing more
    assert (tmp_path / "ref" / "validation.csv").read_text().splitlines() == val_rows
    _same(ck, load_checkpoint(tmp_path / "ref" / "last.pt"))

    calls = {"n": 0}

    def dying(*a, **k):  # killed inside step 4 (steps 1..3 checkpointed)
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return step(*a, **k)

    monkeypatch.setattr(loop_mod, "theta_step", dying)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, data_dir, tmp_path / "killed", progress=False, log=lambda s: None)
    monkeypatch.setattr(loop_mod, "theta_step", step)
    res = train(cfg, data_dir, tmp_path / "killed", resume=True, progress=False, log=lambda s: None)
    assert res.steps == 5 and res.train_s == 5.0
    _same(ck, load_checkpoint(tmp_path / "killed" / "last.pt"))


def test_wall_time_budget_counts_batch_assembly(data_dir, tmp_path, monkeypatch):
    from ltsgns_pyro.tasks import BatchSpec

    _, step = _fake_clock(monkeypatch)
    real_build = BatchSpec.build

    def slow_build(self, *a, **k):  # assembling a batch costs 0.5 s on the loop's clock
        step.clock.now += 0.5
        return real_build(self, *a, **k)

    monkeypatch.setattr(BatchSpec, "build", slow_build)
    cfg = replace(MICRO, train=replace(MICRO.train, max_wall_s=4.4, validate_every=0, checkpoint_every_steps=0))
    res = train(cfg, data_dir, tmp_path / "run", progress=False, log=lambda s: None)
    assert (res.steps, res.train_s) == (3, 4.5)  # 1.5 s per step: the build is inside the budget, as for baselines
    assert res.cpu_s > 0


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_wall_time_budget_bad_values_name_the_field(bad):
    with pytest.raises(ValueError, match="max_wall_s"):
        TrainConfig(max_wall_s=bad)


def test_a_resume_may_lengthen_the_run_and_reads_older_checkpoints(data_dir, tmp_path):
    from ltsgns_pyro.train.checkpoint import save_checkpoint

    cfg = replace(MICRO, train=replace(MICRO.train, epochs=3))
    ref = train(cfg, data_dir, tmp_path / "ref", progress=False, log=lambda s: None)
    short = replace(cfg, train=replace(cfg.train, epochs=1))
    train(short, data_dir, tmp_path / "run", progress=False, log=lambda s: None)
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    del ck["config"]["train"]["budget_clock"]  # a checkpoint written before the field existed: its default
    save_checkpoint(tmp_path / "run" / "last.pt", ck)
    res = train(cfg, data_dir, tmp_path / "run", resume=True, progress=False, log=lambda s: None)
    assert res.steps == ref.steps == 9
    a, b = load_checkpoint(tmp_path / "ref" / "last.pt"), load_checkpoint(tmp_path / "run" / "last.pt")
    _same(a, b)  # extending a finished 1-epoch run to 3 epochs equals a 3-epoch run
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    ck["config"]["train"]["budget_clock"] = "cpu"
    save_checkpoint(tmp_path / "run" / "last.pt", ck)
    with pytest.raises(ValueError, match="budget_clock"):
        train(cfg, data_dir, tmp_path / "run", resume=True, progress=False)


def test_divergence_stops_naming_the_step_and_keeps_the_last_good_checkpoint(data_dir, tmp_path, monkeypatch):
    from ltsgns_pyro.model import LTSGNS

    real = LTSGNS.log_likelihood
    calls = {"n": 0}

    def poisoned(self, batch, z, encoding=None, sigma=None):
        out = real(self, batch, z, encoding, sigma)
        if torch.is_grad_enabled() and z.requires_grad is False and sigma == 1.0:  # the θ loss's call
            calls["n"] += 1
            if calls["n"] >= 5:
                return out * float("nan")
        return out

    monkeypatch.setattr(LTSGNS, "log_likelihood", poisoned)
    cfg = replace(MICRO, train=replace(MICRO.train, checkpoint_every_steps=0))
    lines = []
    r = train(cfg, data_dir, tmp_path / "run", progress=False, log=lines.append)
    assert r.diverged and "step 4" in r.diverged and "NaN" in r.diverged
    assert r.steps == 4
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ck["step"] == 3 and ck["epoch"] == 1  # the epoch-end checkpoint before the bad step
    assert all(torch.isfinite(v).all() for v in ck["model"].values())
    assert cli.main(["train", "--config", str(_write(tmp_path, cfg)), "--data", str(data_dir), "--out",
                     str(tmp_path / "run2"), "--quiet"]) == 3


def _write(tmp_path, cfg):
    f = tmp_path / "cfg.toml"
    f.write_text(cfg.to_toml())
    return f


def test_svi_theta_step_has_the_manual_gradient(data_dir):
    """Pyro's Trace_ELBO on the σ-rescaled model gives the manual θ gradient (posteriors made point masses so
    that both paths see the same z)."""
    cfg = replace(MICRO, data=replace(MICRO.data, dtype="float64"))
    tasks = load_tasks(data_dir, cfg, "train")
    batch = next(epoch_batches(tasks, cfg, 0, 0))
    grads = {}
    for mode in ("manual", "svi"):
        torch.manual_seed(0)
        model = build_model(tasks, cfg)
        guide = make_guide(model, tasks.num_train_tasks, cfg, 0)
        guide.chol.mul_(1e-7)
        guide.means.copy_(guide.means[:, :1].expand_as(guide.means))
        guide._sync_table()
        opt = torch.optim.SGD(model.parameters(), lr=0.0)
        tc = replace(cfg.train, theta_step=mode, semtrux_variant="SEMTRUX_STATIC", kl_bound=1e-12)
        theta_step(model, guide, opt, batch, tc, 0, 0)
        grads[mode] = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
    torch.testing.assert_close(grads["svi"], grads["manual"], rtol=1e-4, atol=1e-8)
    assert grads["manual"].abs().max() > 0


def test_evaluate_cli_writes_tables_and_figures(data_dir, tmp_path):
    out = tmp_path / "run"
    train(replace(MICRO, train=replace(MICRO.train, epochs=1)), data_dir, out, progress=False, log=lambda s: None)
    assert cli.main(["evaluate", str(out), "--data", str(data_dir), "--context", "1,4", "--iters", "3", "--samples",
                     "3", "--quiet", "--threads", "1"]) == 0
    ev = out / "eval_test_mesh"
    for name in ("eval.csv", "eval.json", "mse_vs_context.png", "error_over_time.png", "prediction_C4.png"):
        assert (ev / name).stat().st_size > 0, name
    from ltsgns_pyro.evaluate import read_rows

    rows = read_rows(ev / "eval.csv")
    assert [(r["method"], r["context_size"]) for r in rows] == [
        ("ltsgns", 1), ("nothing_moves", 1), ("ltsgns", 4), ("nothing_moves", 4)
    ]
    assert all(r["num_trajectories"] == 2 for r in rows)
    assert 0 <= rows[0]["coverage90"] <= 1 and rows[0]["inference_s_per_task"] > 0
    assert rows[1]["rollout_mse"] == rows[3]["rollout_mse"]  # nothing moves ignores the context
    # the bfloat16 prediction: recorded in eval.json, LTS-GNS rows close to float32 (bf16 rounding), nothing moves equal
    bf = tmp_path / "bf16"
    assert cli.main(["evaluate", str(out), "--data", str(data_dir), "--context", "1,4", "--iters", "3", "--samples",
                     "3", "--quiet", "--threads", "1", "--prediction-dtype", "bfloat16", "--out", str(bf)]) == 0
    rows16 = read_rows(bf / "eval.csv")
    assert json.loads((bf / "eval.json").read_text())["meta"]["prediction_dtype"] == "bfloat16"
    for a, b in zip(rows, rows16, strict=True):
        assert b["rollout_mse"] == pytest.approx(a["rollout_mse"], rel=0.1)
        if a["method"] == "nothing_moves":
            assert b["rollout_mse"] == a["rollout_mse"]
        else:
            assert b["rollout_mse"] != a["rollout_mse"]  # the option does something


def test_reduced_main_job(tmp_path):
    line = main_job(tmp_path, cfg=replace(MICRO, train=replace(MICRO.train, epochs=2)), sizes=(2, 1, 2),
                    contexts=(1, 3), progress=False)
    m = re.fullmatch(r"rollout_mse_c3=(\S+) nothing_moves_mse=(\S+) ratio=(\S+) minutes=(\S+)", line)
    assert m, line
    mse, ref, ratio = float(m[1]), float(m[2]), float(m[3])
    assert mse > 0 and ref > 0 and ratio == pytest.approx(ref / mse, rel=1e-2)
    report = (tmp_path / "report.md").read_text()
    assert "| nothing_moves | 3 |" in report and "| ltsgns | 1 |" in report
    assert "mse_vs_context.png" in report and (tmp_path / "eval" / "mse_vs_context.png").exists()


def test_a_step_budget_stops_mid_epoch_and_grows_on_resume_to_the_same_run(data_dir, tmp_path):
    cfg = replace(MICRO, train=replace(MICRO.train, epochs=100, validate_every=0, checkpoint_every_steps=0))
    ref = train(replace(cfg, train=replace(cfg.train, max_steps=7)), data_dir, tmp_path / "ref", progress=False,
                log=lambda s: None)
    assert ref.steps == 7 and ref.budget_stop and ref.epochs == 2  # 3 steps per epoch: stopped inside epoch 2
    assert not (tmp_path / "ref" / "best.pt").exists()  # validate_every = 0: no validation at the stop
    train(replace(cfg, train=replace(cfg.train, max_steps=4)), data_dir, tmp_path / "run", progress=False,
          log=lambda s: None)
    other_eval = replace(cfg.eval, iters=cfg.eval.iters + 1, calibration_samples=199)  # test-time settings only
    again = train(replace(cfg, train=replace(cfg.train, max_steps=4), eval=other_eval), data_dir, tmp_path / "run",
                  resume=True, progress=False, log=lambda s: None)
    assert again.steps == 4  # a finished step budget resumed does nothing more, whatever the eval section says
    res = train(replace(cfg, train=replace(cfg.train, max_steps=7)), data_dir, tmp_path / "run", resume=True,
                progress=False, log=lambda s: None)
    assert res.steps == 7
    _same(load_checkpoint(tmp_path / "ref" / "last.pt"), load_checkpoint(tmp_path / "run" / "last.pt"))


def test_evaluate_with_the_warm_start_and_a_stopping_rule(data_dir, tmp_path):
    out = tmp_path / "run"
    train(replace(MICRO, train=replace(MICRO.train, epochs=1)), data_dir, out, progress=False, log=lambda s: None)
    ev = tmp_path / "ev"
    assert cli.main(["evaluate", str(out), "--data", str(data_dir), "--context", "2", "--iters", "12", "--quiet",
                     "--threads", "1", "--start", "library", "--stop-rule", "elbo", "--out", str(ev)]) == 0
    doc = json.loads((ev / "eval.json").read_text())
    assert (doc["meta"]["start"], doc["meta"]["stop_rule"]) == ("library", "elbo")
    row = next(r for r in doc["rows"] if r["method"] == "ltsgns")
    assert math.isfinite(row["rollout_mse"]) and row["inference_s_per_task"] > 0
    with pytest.raises(ValueError, match="start in"):
        EvalConfig(start="nearest")
    with pytest.raises(ValueError, match="stop_rule in"):
        EvalConfig(stop_rule="never")
    from ltsgns_pyro.train.loop import make_predictor

    with pytest.raises(ValueError, match="training guide"):
        make_predictor(None, 1, replace(MICRO, eval=replace(MICRO.eval, start="library")), 0)
