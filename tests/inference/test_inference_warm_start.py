"""Warm starts from a library of training posteriors: never behind the prior start after the same iterations
(the probe falls back when it would be), bit for bit the prior start where it falls back, deterministic."""

from __future__ import annotations

import pytest
import torch

from inference import GMMGuide
from inference.toy_models import make_linear_gaussian
from inference.warm_start import StartLibrary, choose_start, elbo_estimate, library_start


@pytest.fixture(scope="module")
def library():
    """Posteriors of 32 training tasks of the family (peaked, σ = 0.1), fitted from the prior."""
    train = make_linear_gaussian(32, 8, 8, 0.1, seed=1)
    guide = GMMGuide(train.model, 32, seed=0)
    guide.update(num_iters=150, target=train.target())
    return StartLibrary.from_gmm(guide.gmm(), max_size=64)


@pytest.fixture(scope="module")
def test_tasks():
    return make_linear_gaussian(8, 8, 8, 0.1, seed=2)


def _gap(problem, res) -> torch.Tensor:
    """Evidence minus the ELBO estimate averaged over the last 3 iterations ``[B]`` (≥ 0 up to noise)."""
    return problem.log_evidence - torch.stack([i.elbo for i in res.infos[-3:]]).mean(0)


def test_library_start_picks_the_points_of_highest_density(library, test_tasks):
    target = test_tasks.target()
    start = library_start(library, target, 8, 3)
    values, _ = target.log_density_and_grad(library.means[:, None].expand(64, 8, 8).contiguous())
    assert torch.equal(start.means, library.means[values.T.topk(3, dim=-1).indices])
    prior = GMMGuide(test_tasks.model, 8, seed=0).gmm()
    elbo = elbo_estimate([prior, start], target, 40, 0, torch.arange(8))
    assert bool((elbo[1] > elbo[0]).all())  # the library explains every test task better than the prior
    _, choice, _ = choose_start([prior, start], target, 40, 0, torch.arange(8))
    assert torch.equal(choice, torch.ones(8, dtype=torch.long))
    with pytest.raises(ValueError, match="fewer"):
        library_start(StartLibrary(library.means[:2], library.chol[:2]), target, 8, 3)


@pytest.mark.parametrize("num_iters", [5, 10, 15, 20, 30])
def test_warm_start_never_ends_below_the_prior_start(library, test_tasks, num_iters):
    target, ids = test_tasks.target(), torch.arange(8)
    prior = GMMGuide(test_tasks.model, 8, seed=0)
    res_prior = prior.update(num_iters=num_iters, target=target)
    warm = GMMGuide(test_tasks.model, 8, seed=0)
    start = library_start(library, target, 8, 3, scale_tril=warm.gmm().chol)  # library means, prior covariance
    res, choice = warm.update_from_starts([warm.gmm(), start], target, ids, num_iters, probe_iters=5)
    assert res.num_iters == num_iters
    gap_prior, gap_warm = _gap(test_tasks, res_prior), _gap(test_tasks, res)
    # ELBO estimates from 120 samples of a converged task scatter by ~0.01 nats: compare with that slack
    assert bool((gap_warm <= gap_prior + 0.05).all()), (gap_prior, gap_warm)
    assert float(gap_warm.sum()) < float(gap_prior.sum()) or float(gap_prior.max()) < 0.05  # ahead unless both done
    assert bool((choice == 1).any())
    fell_back = choice == 0  # these tasks continued from the prior start: exactly its run
    assert torch.equal(warm.gmm(ids[fell_back]).means, prior.gmm(ids[fell_back]).means)
    assert torch.equal(warm.step, prior.step)


def test_a_useless_library_falls_back_to_the_prior_start_bit_for_bit(test_tasks):
    target, ids = test_tasks.target(), torch.arange(8)
    far = StartLibrary(torch.full((6, 8), 40.0, dtype=torch.float64), torch.eye(8, dtype=torch.float64).expand(6, 8, 8))
    prior = GMMGuide(test_tasks.model, 8, seed=0)
    prior.update(num_iters=12, target=target)
    warm = GMMGuide(test_tasks.model, 8, seed=0)
    _, choice = warm.update_from_starts([warm.gmm(), library_start(far, target, 8, 3)], target, ids, 12, 5)
    assert torch.equal(choice, torch.zeros(8, dtype=torch.long))
    for name in ("log_weights", "means", "chol", "stepsize", "last_reward", "step"):
        assert torch.equal(getattr(warm, name), getattr(prior, name)), name


def test_warm_start_is_deterministic_and_stops_with_the_rule(library, test_tasks):
    from inference import SemtruxConfig

    target, ids = test_tasks.target(), torch.arange(8)
    out = []
    for _ in range(2):
        guide = GMMGuide(test_tasks.model, 8, config=SemtruxConfig(stop_rule="elbo"), seed=3)
        start = library_start(library, target, 8, 3, scale_tril=guide.gmm().chol)
        res, choice = guide.update_from_starts([guide.gmm(), start], target, ids, 300, probe_iters=5)
        out.append((res.num_iters, choice, guide.gmm()))
    (n0, c0, g0), (n1, c1, g1) = out
    assert n0 == n1 < 300 and torch.equal(c0, c1)
    assert torch.equal(g0.means, g1.means) and torch.equal(g0.chol, g1.chol)
