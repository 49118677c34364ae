"""Experiment grids (ltsgns_pyro.experiment): config errors, kill/resume equivalence of results.csv, summary claims."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

import ltsgns_pyro.experiment.runner as runner_mod
import ltsgns_pyro.train.loop as loop_mod
from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.experiment import load_experiment, read_results, run_experiment
from ltsgns_pyro.experiment.results import write_results
from ltsgns_pyro.experiment.summary import aggregate, claims

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "experiments" / "plate_tiny.toml"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("expdata")
    generate_dataset("plate", d, sizes=(2, 1, 2), seed=3, workers=1, progress=False)
    return d


def _cfg(data_dir):
    cfg = load_experiment(TINY)
    return replace(cfg, methods=("ltsgns", "mgn"), context_types=("mesh",), data=replace(cfg.data, dir=str(data_dir)))


def _deterministic(rows):
    """Rows without wall-clock metrics, as comparable tuples."""
    return [tuple(r.values()) for r in rows if not r["metric"].endswith(("_s", "_s_per_task"))]


def test_every_file_in_experiments_parses():
    files = sorted((ROOT / "experiments").glob("*.toml"))
    assert TINY in files and len(files) >= 5
    for f in files:
        cfg = load_experiment(f)
        assert cfg.ltsgns.data.task == cfg.task


def test_one_training_budget_reaches_every_method(data_dir, tmp_path, monkeypatch):
    import ltsgns_pyro.baselines as baselines_mod
    import ltsgns_pyro.train as train_mod
    from ltsgns_pyro.experiment.methods import Cell, run_method

    cfg = load_experiment(ROOT / "experiments" / "plate_cpu.toml")
    assert (cfg.train_wall_s, cfg.budget_clock) == (240.0, "cpu")
    seen = {}

    class Stop(Exception):
        pass

    def fake_ltsgns(rc, *a, **k):
        seen["ltsgns"] = (rc.train.max_wall_s, rc.train.budget_clock)
        raise Stop

    def fake_baseline(bc, *a, **k):
        seen[bc.method] = (bc.max_wall_s, bc.budget_clock)
        raise Stop

    monkeypatch.setattr(train_mod, "train", fake_ltsgns)
    monkeypatch.setattr(baselines_mod, "train_baseline", fake_baseline)
    for m in ("ltsgns", "mgn", "mgn-m", "mgn-mp"):
        with pytest.raises(Stop):
            run_method(cfg, Cell(m, 0, "mesh" if m == "ltsgns" else "none"), data_dir, tmp_path / m)
    assert seen == {m: (240.0, "cpu") for m in ("ltsgns", "mgn", "mgn-m", "mgn-mp")}


def test_unknown_keys_and_bad_values_name_key_and_file(tmp_path):
    cases = {
        'task = "plate"\nmetods = ["mgn"]\n': "'metods'",
        '[data]\nsizez = [1, 1, 1]\n': "'sizez'",
        '[ltsgns.train]\nepoks = 3\n': "'epoks'",
        '[baselines]\nsize = "huge"\n': "BaselineSpec.size",
        'methods = ["mgn", "gns"]\n': "methods",
        'seeds = [0, "1"]\n': "ExperimentConfig.seeds",
        'train_wall_s = 10\n[baselines]\nmax_wall_s = 5\n': "not both",
        'train_wall_s = 10\nbudget_clock = "gpu"\n': "budget_clock",
        'task = "tissue"\n[ltsgns]\npreset = "plate-tiny"\n': "ltsgns.data.task == task",
    }
    for text, needle in cases.items():
        f = tmp_path / "bad.toml"
        f.write_text(text)
        with pytest.raises(ValueError) as e:
            load_experiment(f)
        assert needle in str(e.value) and str(f) in str(e.value), (text, str(e.value))


def test_killed_grid_resumes_to_the_same_results(data_dir, tmp_path, monkeypatch):
    cfg = _cfg(data_dir)
    ref = run_experiment(cfg, tmp_path / "ref", log=lambda s: None, summarize=False)
    ref_rows = read_results(ref)
    # 2 seeds × (ltsgns mesh + mgn); per run: train_s, train_cpu_s, train_steps; per ltsgns run: ltsgns × 2 C × 4
    # metrics, nothing-moves × 2 C × 3 metrics (its coverage is undefined); per mgn run: rollout, last step
    assert len(ref_rows) == 2 * (3 + 8 + 6) + 2 * 5
    runs = {r["run"] for r in ref_rows}
    assert runs == {"ltsgns_mesh_s0", "mgn_none_s0", "ltsgns_mesh_s1", "mgn_none_s1"}
    assert len({(r["run"], r["method"], r["C"], r["metric"]) for r in ref_rows}) == len(ref_rows)  # no duplicates
    assert all(math.isfinite(float(r["value"])) for r in ref_rows)

    out = tmp_path / "killed"
    real_step, calls = loop_mod.theta_step, {"n": 0}

    def dying_step(*a, **k):  # a kill inside the first run's training, after 3 θ steps were checkpointed
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real_step(*a, **k)

    monkeypatch.setattr(loop_mod, "theta_step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        run_experiment(cfg, out, log=lambda s: None, summarize=False)
    assert not (out / "results.csv").exists() and (out / "runs" / "ltsgns_mesh_s0" / "last.pt").exists()
    monkeypatch.setattr(loop_mod, "theta_step", real_step)

    real_write, writes = runner_mod.write_text_atomic, {"n": 0}

    def dying_marker(path, text):  # a kill after the 2nd run's rows were appended, before its done.json
        writes["n"] += 1
        if writes["n"] == 2:
            raise KeyboardInterrupt
        return real_write(path, text)

    monkeypatch.setattr(runner_mod, "write_text_atomic", dying_marker)
    logs = []
    with pytest.raises(KeyboardInterrupt):
        run_experiment(cfg, out, log=logs.append, summarize=False)
    assert "ltsgns_mesh_s0: resuming" in logs[0]
    assert {r["run"] for r in read_results(out / "results.csv")} == {"ltsgns_mesh_s0", "mgn_none_s0"}
    monkeypatch.setattr(runner_mod, "write_text_atomic", real_write)

    logs = []
    got = run_experiment(cfg, out, log=logs.append)
    assert any("dropped" in s for s in logs) and any("ltsgns_mesh_s0: done, skipped" in s for s in logs)
    assert _deterministic(read_results(got)) == _deterministic(ref_rows)
    assert (out / "summary.md").exists() and (out / "figures" / "rollout_mse_vs_C.png").stat().st_size > 1000
    assert (out / "figures" / "last_step_frames.png").stat().st_size > 1000  # LTS-GNS and MGN over the truth
    assert "last_step_frames.png" in (out / "summary.md").read_text()
    # a finished grid run again changes nothing
    before = read_results(got)
    run_experiment(cfg, out, log=lambda s: None, summarize=False)
    assert read_results(got) == before
    # another config into the same folder is refused, naming the field
    with pytest.raises(ValueError, match="field 'seeds' differs"):
        run_experiment(replace(cfg, seeds=(0, 1, 2)), out, log=lambda s: None, summarize=False)


def _rows(values):
    rows = []
    for (m, t, c), vs in values.items():
        for seed, v in enumerate(vs):
            rows.append({"run": f"{m}_{t}_s{seed}", "method": m, "seed": seed, "context_type": t, "C": c,
                         "metric": "rollout_mse", "value": repr(v)})
    return rows


def test_claims_verdicts_and_ratios_from_a_known_table(tmp_path):
    f = tmp_path / "results.csv"
    write_results(f, _rows({
        ("ltsgns", "mesh", 1): [1e-3, 3e-3], ("ltsgns", "mesh", 10): [1e-4, 3e-4],
        ("ltsgns", "pointcloud", 1): [4e-3, 4e-3], ("ltsgns", "pointcloud", 10): [8e-4, 8e-4],
        ("mgn", "none", 0): [8e-3, 8e-3], ("mgn-m", "none", 0): [1e-4, 1e-4],
    }))
    stats = aggregate(f)
    mean, std, n = stats[("ltsgns", "mesh", 1, "rollout_mse")]
    assert (mean, n) == (2e-3, 2) and std == pytest.approx(math.sqrt(2) * 1e-3)
    c = claims(stats, "plate")
    assert [v.split(" (")[0] for _, v, _, _ in c] == ["holds", "holds", "does not hold", "holds"]
    assert c[0][2] == "4" and c[0][3] == f"{6.99e-3 / 9.96e-4:.3g}"  # MGN / LTS-GNS(C=1): measured, paper
    assert c[1][2] == "10" and c[2][2] == "0.5"
    assert c[3][2] == "4; 10"  # point cloud / mesh at C=10; MGN / point cloud
