"""The inference benchmark's protocol: every problem has a tuning twin that shares no data with the
evaluation tasks, and the capped tuning grid picks what the full grid would pick."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_inference.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_inference", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("quick", [True, False])
def test_every_problem_has_a_tuning_twin_of_its_family(bench, quick):
    specs = bench.problems(quick)
    assert set(specs) == {"linear_gaussian", "bimodal", "banana"}
    for name, spec in specs.items():
        ev, tu = spec["eval"], spec["tune"]
        assert tu is not None and tu.model is ev.model, name  # same family (model), another draw
        assert tu.mean.shape[1] == ev.mean.shape[1] == 8
        data_ev = [a for a in ev.args if isinstance(a, torch.Tensor) and a.is_floating_point() and a.dim() == 3]
        data_tu = [a for a in tu.args if isinstance(a, torch.Tensor) and a.is_floating_point() and a.dim() == 3]
        n = min(data_ev[0].shape[0], data_tu[0].shape[0])
        assert not torch.allclose(data_ev[0][:n], data_tu[0][:n]), name  # no evaluation task reused
        assert ev.mean.shape[0] == {"linear_gaussian": 16 if quick else 64}.get(name, 8 if quick else 16)


def test_capped_tuning_grid_picks_what_the_full_grid_picks(bench, monkeypatch):
    # scripted error curves per learning rate: 0.03 reaches the threshold after 55 steps, 0.1 after 42
    curves = {0.01: lambda n: 1.0, 0.03: lambda n: 0.2 if n >= 55 else 0.5, 0.1: lambda n: 0.2 if n >= 42 else 0.5,
              0.3: lambda n: 0.25 if n >= 42 else 0.6}
    seen: dict[str, list[int]] = {}

    def fake_compare(model, args, methods, budgets, method_options, stop_when, **_):
        (label,) = methods
        lr = method_options[label]["lr"] * (3 if label.startswith("TaskFlow") else 1)
        seen[label] = list(budgets)
        rows = []
        for b in budgets:
            rows.append({"method": label, "iterations": b, "error": "", "swd": curves[round(lr, 6)](b)})
            if stop_when(rows[-1]):
                break
        return rows

    monkeypatch.setattr(bench, "compare", fake_compare)
    prob = bench.make_linear_gaussian(2, 8, 8, 0.5, seed=100)
    best = bench.tune(prob, "swd", 0.3, quick=False, n_eval=10)
    assert all(b["lr"] * (3 if g == "TaskFlow" else 1) == pytest.approx(0.1) for g, b in best.items())
    labels = [k for k in seen if k.startswith("TaskMVN")]  # lr 0.01, 0.03, 0.1, 0.3 x decay 1.0, 0.995
    assert all(max(seen[k]) > 500 for k in labels[:3])  # the whole grid until a setting reaches the threshold
    hit = min(b for b in bench.geometric(25, 800, 1.3) if b >= 55)
    assert math.isfinite(hit) and max(seen[labels[3]]) <= hit  # then capped at the best steps so far
    assert all(max(seen[k]) <= 42 for k in labels[5:])
