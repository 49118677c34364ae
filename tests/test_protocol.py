"""The claims protocol (ltsgns_pyro.experiment.protocol, .claims): tuning, selection, resume, statistics, gate."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.experiment import load_experiment
from ltsgns_pyro.experiment.claims import claims_table, ratio_interval, verdict, write_claims_summary
from ltsgns_pyro.experiment.config import experiment_from_dict
from ltsgns_pyro.experiment.protocol import (
    Cell,
    SanityGateFailed,
    Trainer,
    best_up_to,
    chosen,
    main_cells,
    read_cell,
    run_cell,
    run_protocol,
    sanity_gate,
    train_with_validation,
    tuning_cells,
)

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "experiments" / "plate_protocol_tiny.toml"
TIMING = ("cpu_s", "wall_s", "val_s", "cell_wall_s", "train_cpu_s", "train_wall_s", "inference_s_per_task",
          "prediction_s_per_task")


def _same_cell(a, b, path: str = "") -> None:
    """Two cell documents agree but for their timings; numbers to 1e-5 (multi-threaded float sums may differ in
    their last bits from run to run), everything else exactly."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            if k not in TIMING:
                _same_cell(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same_cell(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-5), path
    else:
        assert a == b, path


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("protodata")
    generate_dataset("plate", d, sizes=(3, 2, 3), seed=3, workers=1, progress=False)
    return d


@pytest.fixture(scope="module")
def cfg(data_dir):
    c = load_experiment(TINY)
    return replace(c, data=replace(c.data, dir=str(data_dir)))


@pytest.fixture(scope="module")
def grid(cfg, data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("protogrid")
    n = run_protocol(cfg, out, data_dir, log=lambda s: None, poll_s=0.01)
    return out, n


def test_the_grid_runs_every_tuning_and_main_cell(cfg, grid):
    out, n = grid
    mgn_second = 2 * (len(cfg.protocol.lrs) - 1)  # MGN and MGN(M): the other learning rates at the chosen σ
    assert n == len(tuning_cells(cfg)) + mgn_second + len(main_cells(cfg))
    for c in main_cells(cfg):
        doc = read_cell(out, c.key)
        assert doc is not None and doc["hyper"] == chosen(cfg, c.method, out)


def test_tuning_picks_the_lowest_validation_mse(cfg, grid):
    out, _ = grid
    for m in cfg.methods:
        docs = [json.loads(p.read_text()) for p in (out / "cells").glob(f"tune_{m}_lr*.json")]
        docs = [d for d in docs if d["method"] == m]
        best = min(docs, key=lambda d: d["best_val"])
        assert chosen(cfg, m, out) == best["hyper"]
    # MGN: σ first at the middle learning rate, then the learning rates at the chosen σ
    sigmas = {d["hyper"].get("noise") for d in (json.loads(p.read_text()) for p in (out / "cells").glob("tune_mgn_lr*"))
              if d["method"] == "mgn"}
    assert sigmas == set(cfg.protocol.mgn_noise)


def test_main_cells_are_evaluated_at_their_best_validation(cfg, grid):
    out, _ = grid
    p = cfg.protocol
    doc = read_cell(out, "ltsgns_s0")  # the scaling seed: trained to 2x, evaluated at 0.5x, 1x, 2x
    assert set(doc["test"]) == {"0.5", "1", "2"} and doc["steps"] == 2 * p.steps_ltsgns
    for mark, res in doc["test"].items():
        budget = round(p.steps_ltsgns * float(mark))
        assert res["selected_step"] == best_up_to(doc["validations"], budget)["step"] <= budget
        mesh = res["mesh"]["per_trajectory"]
        assert len(mesh["ltsgns@C=1"]["rollout_mse"]) == 3  # the whole test split
        if mark != "1":  # the extra budget marks: mesh context at the scaling contexts only
            assert "pointcloud" not in res and set(mesh) == {"ltsgns@C=1", "nothing_moves@C=1"}
            continue
        assert set(mesh) == {f"{m}@C={c}" for m in ("ltsgns", "nothing_moves") for c in cfg.contexts}
        assert len(res["pointcloud"]["per_trajectory"]["ltsgns@C=1"]["rollout_mse"]) == p.pointcloud_trajectories
        row = next(r for r in res["mesh"]["rows"] if r["method"] == "ltsgns")
        assert row["coverage_nominal"] == pytest.approx(0.9) and 0 <= row["coverage90_latent"] <= row["coverage90"]
        assert math.isfinite(row["rollout_mse_pp_mean"])
    assert set(read_cell(out, "ltsgns_s1")["test"]) == {"1"}


def test_the_summary_states_claims_with_intervals(cfg, grid, data_dir):
    out, _ = grid
    path = write_claims_summary(cfg, out, data_dir, log=lambda s: None)
    text = path.read_text()
    assert "| claim [ratio] | ratio | 95 % interval |" in text and "nothing moves" in text
    assert (out / "figures" / "rollout_mse_vs_C.png").exists() and (out / "figures" / "learning_curves.png").exists()
    assert (out / "figures" / "rollout_mse_vs_budget.png").exists()
    rows = (out / "results.csv").read_text().splitlines()
    assert rows[0] == "run,method,seed,context_type,C,metric,value" and len(rows) > 20


def test_a_killed_cell_resumes_to_the_uninterrupted_result(cfg, data_dir, grid, tmp_path, monkeypatch):
    out, _ = grid
    cell = Cell("main", "mgn", 1)
    # tuning results as in the finished grid, so that the cell's hyper-parameters are the same
    (tmp_path / "cells").mkdir()
    for p in (out / "cells").glob("tune_*.json"):
        (tmp_path / "cells" / p.name).write_text(p.read_text())
    calls = {"n": 0}
    real = Trainer.validate

    def dying(self):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # killed inside the second validation
        return real(self)

    monkeypatch.setattr(Trainer, "validate", dying)
    with pytest.raises(KeyboardInterrupt):
        run_cell(cfg, cell, data_dir, tmp_path, lambda s: None)
    assert read_cell(tmp_path, cell.key) is None and (tmp_path / "runs" / cell.key / "protocol.json").exists()
    monkeypatch.setattr(Trainer, "validate", real)
    resumed = run_cell(cfg, cell, data_dir, tmp_path, lambda s: None)
    _same_cell(resumed, read_cell(out, cell.key))


def test_train_with_validation_snapshots_only_new_bests(cfg, data_dir, tmp_path, monkeypatch):
    scores = iter([3.0, 1.0, 2.0, 0.5])
    monkeypatch.setattr(Trainer, "validate", lambda self: next(scores))
    t = Trainer(cfg, "mgn", 0, 1e-3, 1e-3, Path(data_dir), tmp_path / "r")
    state = train_with_validation(t, 8, 2, lambda s: None)
    assert [v["step"] for v in state["validations"]] == [2, 4, 6, 8]
    assert sorted(p.name for p in (tmp_path / "r" / "snapshots").glob("*.pt")) == ["step2.pt", "step4.pt", "step8.pt"]
    assert best_up_to(state["validations"], 7)["step"] == 4 and best_up_to(state["validations"], 8)["step"] == 8


def test_the_sanity_gate_stops_a_method_that_does_not_beat_nothing_moves(cfg, grid, tmp_path):
    out, _ = grid
    (tmp_path / "cells").mkdir()
    for p in (out / "cells").glob("tune_*.json"):
        doc = json.loads(p.read_text())
        if doc["method"] == "mgn":
            doc["best_val"] += 10 * doc["val_nothing_moves"]  # every candidate worse, their order kept
        (tmp_path / "cells" / p.name).write_text(json.dumps(doc))
    gated = replace(cfg, protocol=replace(cfg.protocol, sanity_gate=True))
    with pytest.raises(SanityGateFailed, match="mgn"):
        sanity_gate(gated, "mgn", tmp_path)
    sanity_gate(cfg, "mgn", tmp_path)  # a smoke run without the gate passes


def test_ratio_interval_is_paired_by_trajectory():
    rng = np.random.default_rng(0)
    base = {s: {t: float(rng.lognormal()) for t in range(40)} for s in range(3)}
    # A is B times 1.1 on every trajectory: paired, the interval is the point (trajectory spread cancels)
    a = {s: {t: 1.1 * v for t, v in d.items()} for s, d in base.items()}
    r, lo, hi, n = ratio_interval(a, base)
    assert n == 3 and r == pytest.approx(1.1) and lo == pytest.approx(1.1) and hi == pytest.approx(1.1)
    # unpaired noise of the same size: an interval around the ratio
    b = {s: {t: float(rng.lognormal()) for t in range(40)} for s in range(3)}
    r, lo, hi, _ = ratio_interval(b, base)
    assert lo < r < hi


def test_verdicts_read_the_interval():
    assert verdict(1.2, 1.5, True) == "holds"
    assert verdict(0.5, 0.9, True) == "fails"
    assert verdict(0.9, 1.1, True) == "unresolved"
    assert verdict(1.2, 1.5, False) == "untested"
    assert verdict(float("nan"), float("nan"), None) == "not measured"


def test_a_claim_whose_baseline_does_not_beat_nothing_moves_is_untested():
    trajs = range(30)
    nm = {0: {t: 1.0 for t in trajs}, 1: {t: 1.0 for t in trajs}}
    data = {("nothing_moves", "mesh", 1): nm, ("nothing_moves", "mesh", 10): nm,
            ("mgn", "none", 0): {s: {t: 1.2 for t in trajs} for s in nm},  # worse than nothing moves
            ("ltsgns", "mesh", 1): {s: {t: 0.5 for t in trajs} for s in nm},
            ("ltsgns", "mesh", 10): {s: {t: 0.4 for t in trajs} for s in nm}}
    rows = {r["claim"][:2]: r for r in claims_table(data, "plate", (1, 10))}
    assert rows["1."]["verdict"] == "untested" and rows["1."]["ratio"] == pytest.approx(2.4)
    assert rows["2."]["verdict"] == "holds" and rows["3."]["verdict"] == "not measured"


def test_protocol_table_errors_name_the_key():
    doc = {"task": "plate", "protocol": {"steps_ltsgns": 10, "bogus": 1}}
    with pytest.raises(ValueError, match="bogus"):
        experiment_from_dict(doc, "x.toml")
    with pytest.raises(ValueError, match="pp_samples >= 16"):
        experiment_from_dict({"task": "plate", "protocol": {"pp_samples": 4}}, "x.toml")
    with pytest.raises(ValueError, match="train_wall_s"):
        experiment_from_dict({"task": "plate", "train_wall_s": 10.0, "protocol": {}}, "x.toml")
    with pytest.raises(ValueError, match="lrs"):
        experiment_from_dict({"task": "plate", "protocol": {"lrs": ["a"]}}, "x.toml")


def test_a_single_candidate_needs_no_tuning_run(tmp_path):
    cfg = load_experiment(ROOT / "experiments" / "plate_paper.toml")
    assert tuning_cells(cfg) == []
    assert chosen(cfg, "ltsgns", tmp_path) == {"lr": 5e-4}
    assert chosen(cfg, "mgn", tmp_path) == {"lr": 5e-4, "noise": 1e-2}
    sanity_gate(cfg, "mgn", tmp_path)  # nothing was tuned, so there is no tuning run to read
    from ltsgns_pyro.experiment.protocol import baseline_config, ltsgns_config

    assert ltsgns_config(cfg, 5e-4).model.latent == 128 and ltsgns_config(cfg, 5e-4).model.repeats == 2
    assert baseline_config(cfg, "mgn", 0, 5e-4, 1e-2).mgn.repeats == 1  # each method's own paper network


def test_a_diverging_candidate_is_recorded_and_never_chosen(cfg, data_dir, tmp_path, monkeypatch):
    from ltsgns_pyro.experiment.protocol import DivergedError

    real = Trainer.train_to

    def train_to(self, steps):
        if self.lr == 2e-3:
            raise DivergedError("non-finite loss")
        return real(self, steps)

    monkeypatch.setattr(Trainer, "train_to", train_to)
    for c in [c for c in tuning_cells(cfg) if c.method == "ltsgns"]:
        doc = run_cell(cfg, c, data_dir, tmp_path, lambda s: None)
        assert ("diverged" in doc) == (c.lr == 2e-3) and math.isfinite(doc["best_val"]) == (c.lr != 2e-3)
    assert chosen(cfg, "ltsgns", tmp_path) == {"lr": 1e-3}
    # a non-finite validation is the worst score: never selected, never snapshotted
    scores = iter([float("nan"), 2.0])
    monkeypatch.setattr(Trainer, "train_to", real)
    monkeypatch.setattr(Trainer, "validate", lambda self: next(scores))
    state = train_with_validation(Trainer(cfg, "mgn", 0, 1e-3, 1e-3, Path(data_dir), tmp_path / "n"), 4, 2,
                                  lambda s: None)
    assert best_up_to(state["validations"], 2) is None and best_up_to(state["validations"], 4)["step"] == 4


def test_crossed_bootstrap_keeps_the_trajectory_effect_shared_by_seeds():
    # every seed sees the same per-trajectory ratio: resampling trajectories per seed would average it away
    rng = np.random.default_rng(1)
    effect = rng.lognormal(0, 0.5, size=60)
    b = {s: {t: 1.0 for t in range(60)} for s in range(5)}
    a = {s: {t: float(effect[t] * rng.lognormal(0, 0.05)) for t in range(60)} for s in range(5)}
    r, lo, hi, n = ratio_interval(a, b)
    se = effect.std() / np.sqrt(60)  # the trajectory effect's standard error, not divided by the seeds
    assert n == 5 and hi - lo > 3 * se


def test_claims_summary_pairs_point_clouds_on_their_trajectories():
    # mesh on 4 trajectories, point clouds on the first 2: the ratio uses the common 2 only
    mesh = {0: {0: 1.0, 1: 1.0, 2: 100.0, 3: 100.0}}
    pc = {0: {0: 2.0, 1: 2.0}}
    assert ratio_interval(pc, mesh)[0] == pytest.approx(2.0)
