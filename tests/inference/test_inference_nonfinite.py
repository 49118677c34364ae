"""Targets with forbidden regions and NaN (docs/spec.md §6): the nonfinite policy, errors that name the cause,
GMMGradient staying finite and compare() recording failures."""

from __future__ import annotations

import math
import warnings

import pyro
import pyro.distributions as dist
import pytest
import torch

from inference import GMMGuide, SemtruxConfig, SVIRunner, compare
from inference.semtrux import NonFiniteTargetError
from inference.toy_models import make_linear_gaussian


def constrained_model(A, y, sigma):
    """The issue's example: linear-Gaussian with the half-space z_1 > 0 allowed only."""
    with pyro.plate("tasks", A.shape[0], dim=-1):
        z = pyro.sample("z", dist.Normal(A.new_zeros(8), 1.0).to_event(1))
        pyro.sample("y", dist.Normal((A @ z.unsqueeze(-1)).squeeze(-1), sigma).to_event(1), obs=y)
        pyro.factor("c", torch.where(z[..., 0] > 0, 0.0, -math.inf))


def nan_model(A, y, sigma):
    with pyro.plate("tasks", A.shape[0], dim=-1):
        z = pyro.sample("z", dist.Normal(A.new_zeros(8), 1.0).to_event(1))
        pyro.sample("y", dist.Normal((A @ z.unsqueeze(-1)).squeeze(-1), sigma).to_event(1), obs=y)
        pyro.factor("c", torch.where(z[..., 0] > 0, 0.0, math.nan))


@pytest.fixture(scope="module")
def problem():
    return make_linear_gaussian(4, 8, 8, 0.5, seed=3)


def truncated_mean(prob) -> torch.Tensor:
    """Exact mean of the Gaussian posterior truncated to z_1 > 0 (one linear constraint)."""
    m, C = prob.mean, prob.cov
    s1 = C[:, 0, 0].sqrt()
    alpha = -m[:, 0] / s1
    std = torch.distributions.Normal(torch.zeros((), dtype=torch.float64), 1.0)
    e1 = m[:, 0] + s1 * std.log_prob(alpha).exp() / (1 - std.cdf(alpha))
    return m + C[:, :, 0] / C[:, 0, 0:1] * (e1 - m[:, 0])[:, None]


def test_penalize_reaches_the_truncated_posterior_mean(problem):
    A, y, sigma, _ = problem.args
    target_mean = truncated_mean(problem)
    assert float(problem.mean[:, 0].min()) < -0.4  # the unconstrained posterior is mostly forbidden in 2 tasks
    cfg = SemtruxConfig(num_components=3, nonfinite="penalize", samples_per_component=200)
    guide = GMMGuide(constrained_model, 4, config=cfg, seed=0)
    res = guide.update(A, y, sigma, num_iters=150)
    mean, _ = guide.moments()
    assert float((mean - target_mean).abs().max()) < 0.1, (mean - target_mean)
    z = guide.sample_latent(20000, generator=torch.Generator().manual_seed(0))
    assert float((z[..., 0] < 0).double().mean(0).max()) < 0.05  # the mixture left the forbidden region
    assert res.num_nonfinite is not None and int(res.num_nonfinite.sum()) > 0
    # "warn" ignores the region and fits the unconstrained posterior: far from the truncated mean
    with pytest.warns(RuntimeWarning, match="not finite"):
        warned = GMMGuide(constrained_model, 4, config=SemtruxConfig(num_components=3, nonfinite="warn"), seed=0)
        warned.update(A, y, sigma, num_iters=60)
    assert float((warned.moments()[0] - target_mean)[:, 0].abs().max()) > 0.5


def test_warn_reports_counts_and_raise_raises(problem):
    A, y, sigma, _ = problem.args
    warn = SemtruxConfig(num_components=3, samples_per_component=20, nonfinite="warn")
    guide = GMMGuide(constrained_model, 4, config=warn, seed=1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = guide.update(A, y, sigma, num_iters=3)
    msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(msgs) == 1  # one summary per update call
    counts = torch.stack([i.num_nonfinite for i in res.infos])  # [iters, B]
    assert counts.shape == (3, 4) and int(counts.sum()) > 0 and int(counts.max()) <= 60
    assert f"{int(counts.sum())} of {3 * 4 * 60} target evaluations were not finite" in msgs[0]
    # the counts are the forbidden samples: recount them from the same per-task random stream
    first = GMMGuide(constrained_model, 4, config=warn, seed=1)
    from inference.semtrux import draw_fresh

    z = draw_fresh(first.gmm(), 20, 1, torch.arange(4), first.step)
    assert torch.equal((z[..., 0] <= 0).sum(0), counts[0])
    strict = GMMGuide(constrained_model, 4, config=SemtruxConfig(nonfinite="raise"), seed=1)
    with pytest.raises(NonFiniteTargetError, match="not finite"):
        strict.update(A, y, sigma, num_iters=1)
    with pytest.raises(ValueError, match="nonfinite"):
        SemtruxConfig(nonfinite="ignore")


def half_space(n=3):
    """z ~ N(0, I_2) per task with only z_1 > 0 allowed: the posterior is the half-normal in z_1."""
    with pyro.plate("tasks", n, dim=-1):
        z = pyro.sample("z", dist.Normal(torch.zeros(2), 1.0).to_event(1))
        pyro.factor("c", torch.where(z[..., 0] > 0, 0.0, -math.inf))


#: E[z_1 | z_1 > 0] for z_1 ~ N(0, 1)
HALF_NORMAL_MEAN = math.sqrt(2 / math.pi)
#: The mean of the best 2-component mixture under the default penalty (P = 50): the minimiser of
#: KL(q || N(0, 1) e^{-P [z_1 < 0]}) over 2-component 1-d mixtures, by quadrature and Nelder-Mead from 6 starts
#: (KL 0.927, 0.10 % mass below 0). A mixture cannot reach the boundary without leaking, so it sits 0.073 above.
BEST_MIXTURE_MEAN = 0.871


def test_default_treats_minus_inf_as_a_hard_constraint():
    cfg = SemtruxConfig(dim=2, num_components=2)
    assert cfg.nonfinite == "penalize"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a -inf is a constraint, not a fault: no warning
        guide = GMMGuide(half_space, 3, config=cfg, seed=0)
        res = guide.update(num_iters=200)
    assert int(res.num_nonfinite.sum()) > 0 and torch.equal(
        sum(i.num_forbidden for i in res.infos), res.num_nonfinite)
    z = guide.sample_latent(200_000, generator=torch.Generator().manual_seed(0))
    forbidden = (z[..., 0] <= 0).double().mean(0)
    assert float(forbidden.max()) <= 0.01, forbidden
    mean = guide.moments()[0]
    # per task: the Monte-Carlo spread of a task's E[z_1] after 200 iterations is sd 0.05 (60 tasks), so 3 sd
    # around the best mixture's mean; the average of the 3 tasks (sd 0.03) within 0.1 of the truncated mean
    assert float((mean[:, 0] - BEST_MIXTURE_MEAN).abs().max()) < 0.15, mean
    assert abs(float(mean[:, 0].mean()) - HALF_NORMAL_MEAN) < 0.1, mean
    assert float(mean[:, 1].abs().max()) < 0.15  # the free coordinate stays at its N(0, 1) mean


def test_warn_keeps_the_old_behaviour_on_a_hard_constraint():
    guide = GMMGuide(half_space, 3, config=SemtruxConfig(dim=2, num_components=2, nonfinite="warn"), seed=0)
    with pytest.warns(RuntimeWarning, match="dropped"):
        guide.update(num_iters=200)
    z = guide.sample_latent(200_000, generator=torch.Generator().manual_seed(0))
    assert float((z[..., 0] <= 0).double().mean()) > 0.4  # the region is ignored: about half the mass in it
    assert float(guide.moments()[0][:, 0].abs().max()) < 0.15


def test_penalize_warns_about_nan_but_not_about_minus_inf():
    def logp(z):  # the half-space as a plain callable; NaN in a slab of the allowed side: a fault of the target
        lp = -0.5 * (z * z).sum(-1)
        lp = torch.where(z[..., 0] > 0, lp, torch.full_like(lp, -math.inf))
        return torch.where((z[..., 1] > 2.0) & (z[..., 0] > 0), torch.full_like(lp, math.nan), lp)

    guide = GMMGuide(half_space, 3, config=SemtruxConfig(dim=2, num_components=2), seed=0)
    with pytest.warns(RuntimeWarning, match="fault of the target") as caught:
        res = guide.update(num_iters=20, target=logp)
    assert len(caught) == 1
    nan = sum(int(i.num_nan.sum()) for i in res.infos)
    assert nan > 0 and f"({nan} NaN" in str(caught[0].message)


def test_nan_from_the_model_names_the_real_cause(problem):
    A, y, sigma, _ = problem.args
    guide = GMMGuide(problem.model, 4, seed=0)  # validated on the clean model, evaluated on the NaN one
    guide.site_info(*problem.args)
    from inference.target import PyroModelTarget

    target = PyroModelTarget(nan_model, (A, y, sigma), info=guide.site_info(*problem.args))
    with pytest.raises(ValueError, match="NaN") as err:
        guide.update(target=target, num_iters=1)
    assert "task_ids" not in str(err.value) and "not a task-plate mismatch" in str(err.value)


def test_gmm_gradient_stays_finite_on_a_forbidden_region(problem):
    A, y, sigma, _ = problem.args
    r = SVIRunner(constrained_model, (A, y, sigma), guide="GMMGradient", lr=0.02, num_particles=4)
    for _ in range(30):
        r.step()
    for p in (r.guide.logits, r.guide.loc, r.guide.scale_tril):
        assert torch.isfinite(p).all()
    assert math.isfinite(r.last_loss)
    assert torch.isfinite(r.samples(100)).all()


def test_compare_records_a_failed_method_and_goes_on(problem):
    A, y, sigma, _ = problem.args
    ref = {"mean": truncated_mean(problem), "cov": problem.cov}
    rows = compare(constrained_model, (A, y, sigma), methods=["SEMTRUX@strict", "GMMGradient"], budgets=[2, 5],
                   reference=ref, num_eval_samples=200, elbo_particles=0,
                   method_options={"SEMTRUX@strict": {"nonfinite": "raise"}, "GMMGradient": {"lr": 0.02}})
    failed = [r for r in rows if r["method"] == "SEMTRUX@strict"]
    assert len(failed) == 1 and "NonFiniteTargetError" in failed[0]["error"] and math.isnan(failed[0]["moment_err"])
    ok = [r for r in rows if r["method"] == "GMMGradient"]
    assert len(ok) == 2 and all(not r["error"] and math.isfinite(r["moment_err"]) for r in ok)
    with pytest.raises(NonFiniteTargetError):
        compare(constrained_model, (A, y, sigma), methods=["SEMTRUX@strict"], budgets=[2], reference=ref,
                num_eval_samples=200, elbo_particles=0, record_failures=False,
                method_options={"SEMTRUX@strict": {"nonfinite": "raise"}})
