"""SEMTRUX on models with known posteriors, and the numerically hard cases (docs/spec.md §6)."""

from __future__ import annotations

import math

import torch
from torch.distributions import MultivariateNormal, kl_divergence

from inference.gmm import GMM, mixture_moments
from inference.guide import GMMGuide
from inference.mcmc import nuts_posterior
from inference.semtrux import SemtruxConfig, SemtruxState, semtrux_step, trust_region_update
from inference.target import PyroModelTarget
from inference.toy_models import make_bimodal, make_linear_gaussian


def fitted(problem, config: SemtruxConfig, iters: int, num_tasks: int, seed: int = 0) -> GMMGuide:
    guide = GMMGuide(problem.model, num_tasks, config=config, seed=seed)
    guide.update(*problem.args, num_iters=iters)
    return guide


def test_k1_reaches_the_exact_linear_gaussian_posterior():
    prob = make_linear_gaussian(64, 8, 8, 0.5, seed=0)
    guide = fitted(prob, SemtruxConfig(num_components=1), 60, 64)
    mean, cov = guide.moments()
    # the Gaussian target is a fixed point with zero estimator noise: convergence is to round-off
    assert (mean - prob.mean).abs().max() < 1e-6
    assert (cov - prob.cov).abs().max() < 1e-6


def test_k3_mixture_moments_match_the_linear_gaussian_posterior():
    prob = make_linear_gaussian(64, 8, 8, 0.5, seed=1)
    guide = fitted(prob, SemtruxConfig(num_components=3), 60, 64)
    mean, cov = guide.moments()
    sd = prob.cov.diagonal(dim1=-2, dim2=-1).sqrt()
    assert ((mean - prob.mean).abs() / sd).max() < 0.1
    assert ((cov - prob.cov).abs() / (sd[:, :, None] * sd[:, None, :])).max() < 0.1
    w = guide.log_weights.exp()
    torch.testing.assert_close(w.sum(-1), torch.ones(64, dtype=torch.float64), atol=1e-12, rtol=0)
    assert torch.all(w >= 1e-8 * (1 - 1e-9))


def test_float32_model_outputs():
    prob = make_linear_gaussian(16, 8, 8, 0.5, seed=2, dtype=torch.float32)
    guide = fitted(prob, SemtruxConfig(num_components=1), 40, 16)
    assert guide.means.dtype == torch.float64
    mean, cov = guide.moments()
    assert (mean - prob.mean).abs().max() < 2e-3
    assert (cov - prob.cov).abs().max() < 2e-3
    z = guide(*prob.args)
    assert z.dtype == torch.float32 and z.shape == (16, 8)


def test_task_without_context_stays_at_the_prior():
    mask = torch.ones(8, dtype=torch.bool)
    mask[[2, 5]] = False
    prob = make_linear_gaussian(8, 8, 8, 0.3, seed=3, mask=mask)
    guide = fitted(prob, SemtruxConfig(num_components=1), 40, 8)
    mean, cov = guide.moments()
    eye = torch.eye(8, dtype=torch.float64)
    assert mean[[2, 5]].abs().max() < 1e-6 and (cov[[2, 5]] - eye).abs().max() < 1e-6
    assert (cov[0] - eye).abs().max() > 0.3  # a task with context did move
    guide3 = fitted(prob, SemtruxConfig(num_components=3), 60, 8)
    m3, c3 = guide3.moments()
    assert m3[[2, 5]].abs().max() < 0.1 and (c3[[2, 5]] - eye).abs().max() < 0.1


def test_batched_update_equals_a_per_task_loop():
    prob = make_linear_gaussian(4, 8, 8, 0.5, seed=4)
    A, y, sigma, mask = prob.args
    cfg = SemtruxConfig(num_components=3, samples_per_component=20)
    batched = GMMGuide(prob.model, 4, config=cfg, seed=11)
    batched.update(*prob.args, num_iters=5)
    looped = GMMGuide(prob.model, 4, config=cfg, seed=11)
    for b in range(4):
        sl = slice(b, b + 1)
        looped.update(A[sl], y[sl], sigma, mask[sl], num_iters=5, task_ids=torch.tensor([b]))
    for name in ("log_weights", "means", "chol", "stepsize", "last_reward"):
        torch.testing.assert_close(getattr(batched, name), getattr(looped, name), atol=1e-10, rtol=1e-10)
    assert torch.equal(batched.step, looped.step)


def check_hard_case(prob, config: SemtruxConfig, iters: int) -> int:
    """Run SEMTRUX step by step and check every iteration; returns the number of accepted updates."""
    B = prob.mean.shape[0]
    guide = GMMGuide(prob.model, B, config=config, seed=5)
    ids = torch.arange(B)
    gmm = guide.gmm()
    state = SemtruxState(guide.stepsize.clone(), guide.last_reward.clone(), guide.step.clone())
    target = PyroModelTarget(prob.model, prob.args)
    accepted_total = 0
    for _ in range(iters):
        old = gmm.clone()
        gmm, state, info = semtrux_step(gmm, state, target, config, 5, ids)
        for t in (gmm.log_weights, gmm.means, gmm.chol, state.stepsize):
            assert torch.isfinite(t).all()
        assert torch.all(torch.linalg.cholesky_ex(gmm.covariances())[1] == 0)
        assert torch.all(gmm.chol.diagonal(dim1=-2, dim2=-1) > 0)
        acc = info.accepted
        if acc.any():
            kl = kl_divergence(
                MultivariateNormal(gmm.means[acc], scale_tril=gmm.chol[acc]),
                MultivariateNormal(old.means[acc], scale_tril=old.chol[acc]),
            )
            assert torch.all(kl <= info.stepsize[acc] * (1 + 1e-6) + 1e-10), float((kl - info.stepsize[acc]).max())
        assert torch.equal(gmm.means[~acc], old.means[~acc]) and torch.equal(gmm.chol[~acc], old.chol[~acc])
        accepted_total += int(acc.sum())
    return accepted_total


def test_very_peaked_posterior_is_stable():
    prob = make_linear_gaussian(8, 8, sigma=1e-3, seed=6, spectrum=torch.full((8,), 1e6 + 1.0))
    accepted = check_hard_case(prob, SemtruxConfig(num_components=3), 40)
    assert accepted > 0


def test_ill_conditioned_posterior_is_stable():
    prob = make_linear_gaussian(8, 8, sigma=1.0, seed=7, spectrum=torch.logspace(0, 8, 8, dtype=torch.float64))
    accepted = check_hard_case(prob, SemtruxConfig(num_components=3), 40)
    assert accepted > 0


def test_tiny_and_huge_stepsizes():
    prob = make_linear_gaussian(8, 8, 8, 0.5, seed=8)
    tiny = SemtruxConfig(num_components=3, stepsize_mode="fixed", initial_stepsize=1e-6)
    assert check_hard_case(prob, tiny, 5) == 5 * 8 * 3  # tiny steps are always feasible
    huge = SemtruxConfig(num_components=3, stepsize_mode="fixed", initial_stepsize=1e6)
    assert check_hard_case(prob, huge, 10) > 0
    # unbounded steps are full natural-gradient steps from noisy Stein estimates: a K = 1 guide may then
    # wander far (a near-singular precision is within an unbounded trust region), but never breaks
    big = SemtruxConfig(num_components=1, stepsize_mode="fixed", initial_stepsize=1e6)
    assert check_hard_case(prob, big, 15) > 0
    small = fitted(prob, SemtruxConfig(num_components=1, stepsize_mode="fixed", initial_stepsize=1e-6), 5, 8)
    assert (small.moments()[1] - torch.eye(8, dtype=torch.float64)).abs().max() < 0.05  # barely moved


def test_infeasible_updates_keep_the_component_bit_identical():
    g = torch.Generator().manual_seed(0)
    B, K, d = 3, 2, 4
    gmm = GMM(torch.full((B, K), -math.log(K), dtype=torch.float64),
              torch.randn(B, K, d, dtype=torch.float64, generator=g),
              torch.eye(d, dtype=torch.float64).expand(B, K, d, d).clone())
    R = 0.5 * torch.eye(d, dtype=torch.float64).expand(B, K, d, d).clone()
    r = torch.randn(B, K, d, dtype=torch.float64, generator=g)
    R[0, 1] = float("nan")  # broken estimate
    R[1, 0] = -1e30 * torch.eye(d, dtype=torch.float64)  # not PD for any eta in the bracket
    eps = torch.full((B, K), 0.1, dtype=torch.float64)
    res = trust_region_update(gmm, R, r, eps)
    expected = torch.ones(B, K, dtype=torch.bool)
    expected[0, 1] = expected[1, 0] = False
    assert torch.equal(res.accepted, expected)
    assert torch.equal(res.means[~expected], gmm.means[~expected])
    assert torch.equal(res.chol[~expected], gmm.chol[~expected])
    assert torch.isfinite(res.means).all() and torch.isfinite(res.chol).all()
    assert torch.all(res.kl[expected] <= 0.1 + 1e-12) and torch.all(res.kl[expected] > 0.05)


def test_adaptive_and_fixed_stepsizes_behave():
    prob = make_linear_gaussian(8, 8, 8, 0.5, seed=9)
    fixed = fitted(prob, SemtruxConfig.variant("SEMTRUX_FIXED"), 5, 8)
    assert torch.all(fixed.stepsize == 0.01)
    adaptive = fitted(prob, SemtruxConfig.variant("SEMTRUX"), 30, 8)
    assert torch.all((adaptive.stepsize >= 1e-3) & (adaptive.stepsize <= 1.0))
    assert adaptive.stepsize.std() > 0  # it did adapt, per component


def test_sample_reuse_variant_converges():
    prob = make_linear_gaussian(16, 8, 8, 0.5, seed=10)
    guide = fitted(prob, SemtruxConfig.variant("SAMTRUX", num_components=1), 60, 16)
    mean, cov = guide.moments()
    assert (mean - prob.mean).abs().max() < 1e-4 and (cov - prob.cov).abs().max() < 1e-4


def test_bimodal_posterior_gets_both_modes_in_the_exact_proportions():
    # Compared with the exact posterior's samples, not with NUTS: one short NUTS chain rarely crosses between the
    # two modes, so its mode weights depend on the floating-point path of the machine (seen: 0.49-0.73 on an AMD
    # EPYC for an exact 0.5); within a mode (|z_0|) NUTS and SEMTRUX are both checked against the exact samples.
    prob = make_bimodal(num_tasks=4, dim=3, sigma_sq=0.5, y_sq=1.0, seed=0)
    guide = fitted(prob, SemtruxConfig(num_components=3, dim=3), 80, 4)
    z = guide.sample_latent(20000, generator=torch.Generator().manual_seed(0))
    pos = (z[..., 0] > 0).double().mean(0)
    exact = prob.exact_samples(20000)
    exact_pos = (exact[..., 0] > 0).double().mean(0)
    assert torch.all((exact_pos - pos).abs() < 0.1), (pos, exact_pos)
    exact_abs = exact[..., 0].abs().mean(0)
    torch.testing.assert_close(z[..., 0].abs().mean(0), exact_abs, atol=0.05, rtol=0)
    nuts = nuts_posterior(prob.model, prob.args, num_samples=300, warmup_steps=200, seed=0).samples
    torch.testing.assert_close(nuts[..., 0].abs().mean(0), exact_abs, atol=0.1, rtol=0)  # within a mode it agrees
    _, cov = mixture_moments(guide.gmm())
    torch.testing.assert_close(cov[:, 0, 0], prob.cov[:, 0, 0], atol=0.08, rtol=0)
