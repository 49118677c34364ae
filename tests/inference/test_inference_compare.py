"""SVI, NUTS and the comparison call end to end on the linear-Gaussian model (exact posterior known)."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from inference.compare import ROW_FIELDS, compare, time_to_threshold
from inference.metrics import posterior_accuracy
from inference.svi import SVIRunner
from inference.toy_models import make_linear_gaussian


@pytest.fixture(scope="module")
def problem():
    return make_linear_gaussian(4, 8, 8, 0.5, seed=30)


@pytest.mark.parametrize(
    "method, options",
    [
        ("AutoMultivariateNormal", {"lr": 0.03, "num_particles": 8}),
        ("AutoIAFNormal", {"lr": 0.01, "num_particles": 8}),
        ("GMMGradient", {"lr": 0.03, "num_particles": 4}),
        ("NUTS", {"seed": 1}),
    ],
)
def test_each_comparison_gets_close_to_the_exact_posterior(problem, method, options):
    budgets = [150] if method == "NUTS" else [20, 800]
    rows = compare(problem.model, problem.args, methods=[method], budgets=budgets, reference=problem,
                   num_eval_samples=2000, method_options={method: options}, elbo_particles=16)
    last = rows[-1]
    # starting point (the prior) is several posterior standard deviations away: mean_err ~ 3-5
    assert last["mean_err"] < 0.5 and last["cov_err"] < 0.5, last
    assert last["num_evals"] > 0 and last["wall_s"] > 0
    if method != "NUTS":
        assert rows[0]["moment_err"] > last["moment_err"]
        # the ELBO is bounded by the log evidence and close to it at a good fit
        log_z = float(problem.log_evidence.mean())
        assert log_z - 1.0 < last["elbo"] < log_z + 0.05, (last["elbo"], log_z)


def test_mean_field_on_a_diagonal_posterior():
    diag = make_linear_gaussian(4, 8, sigma=0.5, seed=31, spectrum=torch.linspace(2, 12, 8, dtype=torch.float64),
                                rotate=False)
    rows = compare(diag.model, diag.args, methods=["AutoNormal"], budgets=[600], reference=diag,
                   num_eval_samples=2000, method_options={"AutoNormal": {"lr": 0.03, "num_particles": 8}},
                   elbo_particles=0)
    assert rows[-1]["mean_err"] < 0.3 and rows[-1]["cov_err"] < 0.3, rows[-1]


def test_compare_writes_csv_and_plot(problem, tmp_path):
    rows = compare(problem.model, problem.args, methods=["SEMTRUX", "SEMTRUX_FIXED", "GMMGradient"],
                   budgets=[5, 40], reference=problem.exact_samples(1000), out_dir=tmp_path,
                   num_eval_samples=1000, elbo_particles=8)
    assert len(rows) == 6 and set(ROW_FIELDS) <= set(rows[0])
    with open(tmp_path / "compare.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 6 and table[0]["method"] == "SEMTRUX"
    assert (tmp_path / "compare.png").stat().st_size > 1000
    semtrux = [r for r in rows if r["method"] == "SEMTRUX"][-1]
    assert semtrux["moment_err"] < 0.35 and semtrux["num_evals"] == 40 * 3 * 40 * 4
    hits = time_to_threshold(rows, 0.35)
    assert hits["SEMTRUX"] is not None and hits["SEMTRUX"][1] <= semtrux["num_evals"]


def test_compare_rejects_bad_arguments(problem):
    with pytest.raises(ValueError, match="unknown method 'Laplace'"):
        compare(problem.model, problem.args, methods=["Laplace"], budgets=[1], reference=problem)
    with pytest.raises(ValueError, match="budget_kind"):
        compare(problem.model, problem.args, methods=["SEMTRUX"], budgets=[1], budget_kind="epochs",
                reference=problem)
    with pytest.raises(ValueError, match="positive"):
        compare(problem.model, problem.args, methods=["SEMTRUX"], budgets=[], reference=problem)
    with pytest.raises(ValueError, match="unknown SVI guide"):
        SVIRunner(problem.model, problem.args, guide="AutoLaplace")


def test_seconds_budget(problem):
    rows = compare(problem.model, problem.args, methods=["SEMTRUX"], budgets=[0.2], budget_kind="seconds",
                   reference=problem, num_eval_samples=500, elbo_particles=0)
    assert rows[0]["wall_s"] >= 0.2 and rows[0]["iterations"] >= 1



def test_reference_on_a_subset_of_tasks_and_no_reference(problem):
    """A reference for tasks [2, 0] is compared with those columns of each method's samples; ``reference=None``
    leaves the accuracy NaN and keeps the extra metrics."""
    exact = problem.exact_samples(1000)
    sub = {"mean": problem.mean[[2, 0]], "cov": problem.cov[[2, 0]], "samples": exact[:, [2, 0]]}
    seen = []

    def keep(z):
        seen.append(z.clone())
        return {"first_mean": float(z[:, 2, 0].mean())}

    kw = dict(methods=["SEMTRUX"], budgets=[3, 30], num_eval_samples=1000, elbo_particles=0, extra_metrics=keep)
    rows = compare(problem.model, problem.args, reference=sub, reference_tasks=[2, 0], **kw)
    for r, z in zip(rows, seen, strict=True):
        want = posterior_accuracy(z[:, [2, 0]], sub["mean"], sub["cov"], sub["samples"])
        assert z.shape[1] == 4 and r["moment_err"] == pytest.approx(want["moment_err"], rel=1e-12)
        assert r["swd"] == pytest.approx(want["swd"], rel=1e-12)
    assert rows[1]["moment_err"] < rows[0]["moment_err"]
    rows_none = compare(problem.model, problem.args, reference=None, **kw)
    assert all(math.isnan(r["moment_err"]) and math.isnan(r["swd"]) for r in rows_none)
    assert rows_none[0]["first_mean"] == pytest.approx(rows[0]["first_mean"], rel=1e-12)
    with pytest.raises(ValueError, match="reference_tasks"):
        compare(problem.model, problem.args, reference=sub, reference_tasks=[0, 1, 2], **kw)
