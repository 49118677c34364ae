"""Stopping rules of SEMTRUX: they stop on a converged posterior, not on one still moving, and a stopped run
is deterministic under its seed."""

from __future__ import annotations

import math

import pytest
import torch

from inference import GMMGuide, SemtruxConfig
from inference.semtrux import ElboPlateau, FixedCount, IterationInfo, MixtureSteps, stopping_rule
from inference.toy_models import make_linear_gaussian


def _info(elbo: torch.Tensor, kl: torch.Tensor | None = None) -> IterationInfo:
    B = elbo.shape[0]
    z = torch.zeros(B, 1, dtype=torch.float64)
    return IterationInfo(z, z.bool(), z, z if kl is None else kl, z, z, elbo=elbo, weights=torch.ones_like(z))


def test_elbo_plateau_on_synthetic_series():
    rule = ElboPlateau(window=20, tol=0.05)
    g = torch.Generator().manual_seed(0)
    flat = [_info(torch.tensor([-3.0]) + 0.01 * torch.randn(1, generator=g, dtype=torch.float64)) for _ in range(20)]
    assert not rule(flat[:19]) and rule(flat)  # a full window first
    rising = [_info(torch.tensor([0.02 * t], dtype=torch.float64)) for t in range(40)]  # 0.2 nats per half window
    assert not any(rule(rising[: t + 1]) for t in range(40))
    both = [_info(torch.cat([a.elbo, b.elbo])) for a, b in zip(flat, rising[:20], strict=True)]
    assert not rule(both)  # a batch stops only when every task has converged
    assert ElboPlateau(window=20, tol=0.0, rel_tol=0.5)(rising[20:])  # a gain of 0.2 within 50 % of |ELBO| ≈ 0.69
    assert not ElboPlateau(window=20, tol=0.0, rel_tol=0.25)(rising[20:])
    nan = [_info(torch.tensor([math.nan], dtype=torch.float64)) for _ in range(20)]
    assert not rule(nan)
    assert not ElboPlateau(window=20, tol=0.05, min_iters=30)(flat)
    with pytest.raises(ValueError):
        ElboPlateau(window=1)


def test_mixture_steps_and_the_config_names():
    steps = [_info(torch.zeros(2, dtype=torch.float64), torch.tensor([[1e-4], [5e-3]], dtype=torch.float64))] * 10
    assert not MixtureSteps(window=10, tol=1e-3)(steps) and MixtureSteps(window=10, tol=1e-2)(steps)
    assert isinstance(stopping_rule(SemtruxConfig()), FixedCount)
    assert stopping_rule(SemtruxConfig(stop_rule="elbo", stop_window=8)) == ElboPlateau(8, 0.05)
    assert stopping_rule(SemtruxConfig(stop_rule="mixture", stop_tol=0.01)) == MixtureSteps(20, 0.01)
    with pytest.raises(ValueError, match="stop_rule"):
        SemtruxConfig(stop_rule="patience")


@pytest.fixture(scope="module")
def gaussian():
    return make_linear_gaussian(8, 8, 8, 0.5, seed=3)


@pytest.mark.parametrize("rule", ["elbo", "mixture"])
def test_stops_on_a_converged_gaussian_posterior(gaussian, rule):
    guide = GMMGuide(gaussian.model, 8, config=SemtruxConfig(stop_rule=rule), seed=0)
    res = guide.update(num_iters=300, target=gaussian.target())
    assert 20 <= res.num_iters < 100, res.num_iters  # converges in about 30 iterations (ELBO gap < 0.1 nats at 20)
    elbo = torch.stack([i.elbo for i in res.infos[-10:]]).mean(0)
    assert float((gaussian.log_evidence - elbo).abs().max()) < 0.05  # at the stop the ELBO is the evidence
    mean, cov = guide.moments()
    assert float((mean - gaussian.mean).abs().max()) < 0.02 and float((cov - gaussian.cov).abs().max()) < 0.02


@pytest.mark.parametrize("rule", ["elbo", "mixture"])
def test_does_not_stop_while_the_posterior_moves(rule):
    # task 0: the prior itself (converges at once); task 1: a unit Gaussian 30 away, approached by fixed steps of
    # KL 0.01 (about 0.14 sd each), so its mean is still far off after 100 iterations
    loc = torch.tensor([[0.0] * 8, [30.0] * 8], dtype=torch.float64)

    def logp(z: torch.Tensor) -> torch.Tensor:
        return -0.5 * ((z - loc) ** 2).sum(-1)

    cfg = SemtruxConfig(stop_rule=rule, stepsize_mode="fixed", initial_stepsize=0.01)
    guide = GMMGuide(lambda: None, 2, config=cfg, seed=0)
    res = guide.update(num_iters=100, target=logp)
    assert res.num_iters == 100
    assert float(guide.moments()[0][1].mean()) < 25  # indeed still moving
    alone = GMMGuide(lambda: None, 2, config=cfg, seed=0).update(num_iters=100, target=lambda z: -0.5 * (z**2).sum(-1))
    assert alone.num_iters < 100  # the converged task alone does stop


def test_a_stopped_run_is_deterministic(gaussian):
    cfg = SemtruxConfig(stop_rule="elbo")
    runs = []
    for _ in range(2):
        guide = GMMGuide(gaussian.model, 8, config=cfg, seed=5)
        res = guide.update(num_iters=300, target=gaussian.target())
        runs.append((res.num_iters, guide.gmm()))
    (n0, g0), (n1, g1) = runs
    assert n0 == n1 < 300
    assert torch.equal(g0.means, g1.means) and torch.equal(g0.chol, g1.chol)
    assert torch.equal(g0.log_weights, g1.log_weights)
