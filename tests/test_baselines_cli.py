"""``ltsgns train --method mgn|mgn-m|mgn-mp`` and ``ltsgns evaluate`` of a baseline run (docs/spec.md §7): one code
path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fakes import fake_plate

from ltsgns_pyro import cli
from ltsgns_pyro.baselines import BaselinePredictor, load_baseline, load_baseline_config, preset, rollout_metrics
from ltsgns_pyro.data.hdf5 import Normalization, TrajectoryFile, write_trajectories
from ltsgns_pyro.evaluate import read_rows


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("fakeplate")
    norm = Normalization(center=np.zeros(2), scale=1.0)
    for split, seeds in (("train", range(4)), ("val", range(50, 51)), ("test", range(100, 103))):
        write_trajectories(out / f"plate_{split}.h5", [fake_plate(s, steps=10) for s in seeds], task="plate",
                           split=split, normalization=norm, base_seed=0, nu_mode="x")
    return out


@pytest.mark.parametrize("method", ["mgn", "mgn-m", "mgn-mp"])
def test_cli_train_and_evaluate_a_baseline(method, data_dir, tmp_path, capsys):
    cfg = tmp_path / "b.toml"
    cfg.write_text(f'preset = "{method}-plate-tiny"\nnum_steps = 6\ncheckpoint_every = 3\nlog_every = 3\n')
    run = tmp_path / "run"
    args = ["train", "--method", method, "--config", str(cfg), "--data", str(data_dir), "--out", str(run), "--quiet"]
    assert cli.main(args) == 0
    assert f"method={method} steps=6" in capsys.readouterr().out
    assert load_baseline_config(run / "config.toml") == load_baseline(run).config
    assert cli.main(args) == 2 and "--resume" in capsys.readouterr().err  # an existing run needs --resume
    cfg.write_text(f'preset = "{method}-plate-tiny"\nnum_steps = 8\ncheckpoint_every = 3\nlog_every = 3\n')
    assert cli.main([*args, "--resume"]) == 0 and load_baseline(run).step == 8
    assert load_baseline_config(run / "config.toml").num_steps == 8
    cfg.write_text(f'preset = "{method}-plate-tiny"\nnum_steps = 9\nlr = 0.5\ncheckpoint_every = 3\nlog_every = 3\n')
    assert cli.main([*args, "--resume"]) == 2 and "lr" in capsys.readouterr().err  # refused, naming the field
    assert load_baseline_config(run / "config.toml").num_steps == 8  # config.toml still the run's
    out = tmp_path / "ev"
    assert cli.main(["evaluate", str(run), "--data", str(data_dir), "--context", "1,5", "--out", str(out),
                     "--quiet"]) == 0
    rows = read_rows(out / "eval.csv")
    assert [(r["method"], r["context_size"]) for r in rows] == [
        (method, 1), ("nothing_moves", 1), (method, 5), ("nothing_moves", 5)]
    # the same numbers as the baseline's own full-trajectory prediction: the context is ignored
    test = list(TrajectoryFile(data_dir / "plate_test.h5"))
    pred = BaselinePredictor(load_baseline(run)).predict(test)
    truth = torch.as_tensor(np.stack([t.mesh_pos for t in test]), dtype=pred.dtype)
    expect = rollout_metrics(pred, truth)["rollout_mse"].double().mean().item()
    for r in rows[::2]:
        assert r["rollout_mse"] == pytest.approx(expect, rel=1e-5)
    assert (out / "eval.json").is_file()
    assert cli.main(["evaluate", str(run), "--data", str(data_dir), "--method", "ltsgns", "--quiet"]) == 2
    assert "is a" in capsys.readouterr().err
    assert cli.main(["evaluate", str(run), "--data", str(data_dir), "--prediction-dtype", "bfloat16", "--quiet"]) == 2
    assert "only for LTS-GNS runs" in capsys.readouterr().err


def test_baseline_config_errors_name_key_and_file(data_dir, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('preset = "mgn-plate-tiny"\n[mgn]\nlatnt = 3\n')
    args = ["train", "--method", "mgn", "--config", str(bad), "--data", str(data_dir), "--out", str(tmp_path / "r")]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "latnt" in err and "bad.toml" in err
    bad.write_text('preset = "mgn-plate-tiny"\nlearning_rate = 3\n')
    assert cli.main(args) == 2 and "learning_rate" in capsys.readouterr().err
    assert cli.main(["train", "--method", "mgn-m", "--preset", "mgn-plate-tiny", "--data", str(data_dir),
                     "--out", str(tmp_path / "r")]) == 2
    assert "method" in capsys.readouterr().err
    assert preset("mgn-plate-tiny").to_toml().count("[mgn]") == 1


def test_ltsgns_and_baseline_runs_do_not_share_a_folder(data_dir, tmp_path, capsys, monkeypatch):
    cfg = tmp_path / "b.toml"
    cfg.write_text('preset = "mgn-plate-tiny"\nnum_steps = 2\ncheckpoint_every = 2\nlog_every = 2\n')
    run = tmp_path / "run"
    base = ["--data", str(data_dir), "--out", str(run), "--quiet"]
    assert cli.main(["train", "--method", "mgn", "--config", str(cfg), *base]) == 0
    capsys.readouterr()
    # LTS-GNS into a baseline's folder is refused before anything is written
    assert cli.main(["train", "--preset", "plate-tiny", *base]) == 2
    assert "holds a baseline run" in capsys.readouterr().err
    assert load_baseline_config(run / "config.toml").method == "mgn"
    # baselines train in one process: under torchrun (WORLD_SIZE > 1) they are refused
    monkeypatch.setenv("WORLD_SIZE", "2")
    other = ["train", "--method", "mgn", "--config", str(cfg), "--data", str(data_dir), "--out", str(tmp_path / "r2")]
    assert cli.main([*other, "--quiet"]) == 2
    assert "without torchrun" in capsys.readouterr().err
