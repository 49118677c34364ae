"""A test batch as a task-posterior problem for inference.compare (evaluate/posterior_problem.py)."""

from __future__ import annotations

import pyro.poutine as poutine
import pytest
import torch
from fakes import fake_plate

from inference import SemtruxConfig
from inference.compare import compare
from ltsgns_pyro.evaluate import rollout_mse
from ltsgns_pyro.evaluate.posterior_problem import (
    posterior_rollout_metrics,
    sample_rollout_mse,
    semtrux_options,
    task_posterior_model,
)
from ltsgns_pyro.graph import AnchorGraphBuilder
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.tasks import TaskSet, apply_prescribed

SMALL = ModelConfig(latent=16, num_blocks=2, repeats=1, decoder_hidden=16, sigma=0.1)


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    ts = TaskSet([fake_plate(s, steps=12) for s in range(3)], AnchorGraphBuilder.for_task("plate", 2),
                 dtype=torch.float64)
    model = LTSGNS(ts.graphs.spec, SMALL).double()
    for p in model.parameters():
        p.requires_grad_(False)
    return ts, model, next(ts.test_batches(4, batch_size=3))


def test_the_model_scores_the_task_posteriors_unscaled(setup):
    ts, model, batch = setup
    fn, args, enc = task_posterior_model(model, batch)
    z = torch.randn(3, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    tr = poutine.trace(poutine.condition(fn, data={"z": z})).get_trace(*args)
    tr.compute_log_prob()
    assert "trajectory" not in tr.nodes  # targets dropped: no trajectory site at every call
    logp = sum(site["log_prob"] for site in tr.nodes.values() if site["type"] == "sample")
    torch.testing.assert_close(logp, model.target(batch)(z), rtol=1e-10, atol=1e-8)  # plate scale 1
    sub = next(ts.test_batches(4, batch_size=2))
    with pytest.raises(ValueError, match="num_tasks_total=3"):
        task_posterior_model(model, sub)


def test_sample_rollout_mse_is_the_mean_over_samples(setup):
    _, model, batch = setup
    z = torch.randn(5, 3, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    got = sample_rollout_mse(model, batch, z)
    with torch.no_grad():
        each = torch.stack([rollout_mse(apply_prescribed(model.predict(batch, z[s]), batch), batch.target_pos,
                                        batch.target_steps) for s in range(5)])  # the boundary condition applied
    torch.testing.assert_close(got, each.mean(0), rtol=1e-12, atol=0)
    metrics = posterior_rollout_metrics(model, batch, num_samples=5, subset=[2])
    m = metrics(torch.cat([z, torch.full((3, 3, 8), 1e3, dtype=torch.float64)]))  # only the first 5 count
    assert m["rollout_mse"] == pytest.approx(float(each.mean()), rel=1e-12)
    assert m["rollout_mse_subset"] == pytest.approx(float(each[:, 2].mean()), rel=1e-12)
    assert metrics(torch.full((5, 3, 8), float("nan"), dtype=torch.float64))["rollout_mse"] == float("inf")


def test_compare_on_the_model_lowers_the_rollout_error(setup):
    _, model, batch = setup
    fn, args, enc = task_posterior_model(model, batch)
    opts = semtrux_options(SemtruxConfig(samples_per_component=6))
    assert "dim" not in opts and opts["samples_per_component"] == 6
    rows = compare(fn, args, methods=["SEMTRUX", "TaskMVN"], budgets=[1, 25], reference=None,
                   method_options={"SEMTRUX": opts, "TaskMVN": {"lr": 0.05, "num_particles": 4}},
                   num_eval_samples=8, elbo_particles=4,
                   extra_metrics=posterior_rollout_metrics(model, batch, enc, num_samples=8))
    assert all(not r["error"] for r in rows), rows
    sem = [r for r in rows if r["method"] == "SEMTRUX"]
    assert sem[1]["elbo"] > sem[0]["elbo"] and sem[1]["rollout_mse"] < sem[0]["rollout_mse"]
