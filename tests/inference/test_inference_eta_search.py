"""The Newton η search equals the original bisection (docs/spec.md §6): closed-form KL, derivative, same steps."""

from __future__ import annotations

import math

import pytest
import torch

from inference.gmm import GMM, gaussian_kl
from inference.guide import GMMGuide
from inference.semtrux import SemtruxConfig, SemtruxState, closed_form_kl, semtrux_step, trust_region_update
from inference.semtrux.component_update import _candidate
from inference.semtrux.eta_search import eta_problem
from inference.target import PyroModelTarget
from inference.toy_models import make_linear_gaussian


def random_case(seed: int, B: int = 6, K: int = 3, d: int = 5, shift: float = -0.3):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, K, d, d, dtype=torch.float64, generator=g)
    chol = torch.linalg.cholesky(A @ A.transpose(-1, -2) / d + 0.3 * torch.eye(d, dtype=torch.float64))
    means = torch.randn(B, K, d, dtype=torch.float64, generator=g)
    Q = torch.randn(B, K, d, d, dtype=torch.float64, generator=g)
    R = Q @ Q.transpose(-1, -2) / d + shift * torch.eye(d, dtype=torch.float64)  # often indefinite
    r = torch.randn(B, K, d, dtype=torch.float64, generator=g)
    return GMM(torch.full((B, K), -math.log(K), dtype=torch.float64), means, chol), R, r


def test_closed_form_kl_and_its_derivative_match_the_candidate():
    gmm, R, r = random_case(0, shift=0.2)  # R positive definite: every η >= 1 is a PD candidate
    prec = gmm.precisions()
    h = (prec @ gmm.means.unsqueeze(-1)).squeeze(-1)
    p = eta_problem(gmm.chol, R, r, gmm.means)
    for log_eta in (0.0, 0.7, 2.5, 9.0):
        u = torch.full(R.shape[:2], log_eta, dtype=torch.float64)
        mean, L, kl_num, _ = _candidate(prec, h, R, r, gmm, torch.full_like(u, 1e30), u)
        kl, dkl = closed_form_kl(p, u)
        torch.testing.assert_close(kl, kl_num, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(kl, gaussian_kl(mean, L, gmm.means, gmm.chol), rtol=1e-9, atol=1e-12)
        step = 1e-6
        fd = (closed_form_kl(p, u + step)[0] - closed_form_kl(p, u - step)[0]) / (2 * step)
        torch.testing.assert_close(dkl, fd, rtol=1e-5, atol=1e-9)
        assert torch.all(dkl <= 0)


@pytest.mark.parametrize("seed, eps, shift", [(1, 0.05, -0.3), (2, 0.5, -0.3), (3, 1e-4, 0.1), (4, 1e3, -0.6),
                                              (5, 0.1, -3.0)])
def test_newton_and_bisection_give_the_same_step(seed, eps, shift):
    gmm, R, r = random_case(seed, shift=shift)
    R[0, 1] = float("nan")  # a broken estimate: kept by both
    e = torch.full(R.shape[:2], eps, dtype=torch.float64)
    new = trust_region_update(gmm, R, r, e, search="newton")
    old = trust_region_update(gmm, R, r, e, search="bisection")
    assert torch.equal(new.accepted, old.accepted) and not bool(new.accepted[0, 1])
    # the same Gaussian to within the bisection's own resolution (near the PD boundary of a huge step the
    # parameters are very sensitive to η, so compare distributions, not numbers)
    assert float(gaussian_kl(new.means, new.chol, old.means, old.chol).max()) < 1e-6
    acc = new.accepted
    if eps < 1:
        torch.testing.assert_close(new.means, old.means, rtol=0, atol=1e-6)
        torch.testing.assert_close(new.chol, old.chol, rtol=0, atol=1e-6)
    kl = gaussian_kl(new.means, new.chol, gmm.means, gmm.chol)
    assert torch.all(kl[acc] <= e[acc] * (1 + 1e-9))
    # the bisection stops within 35/2^30 of the root in log η; Newton lands on it (to 1e-9), so it uses
    # the KL bound at least as fully
    finite = acc & (old.log_eta > 0)
    assert torch.all((new.log_eta[finite] - old.log_eta[finite]).abs() < 1e-7)
    assert torch.all(new.kl[finite] >= old.kl[finite] * (1 - 1e-7))
    assert torch.all(new.kl[finite] >= e[finite] * (1 - 1e-5))


@pytest.mark.parametrize("spectrum, sigma", [(torch.full((8,), 1e6 + 1.0), 1e-3),
                                             (torch.logspace(0, 8, 8, dtype=torch.float64), 1.0), (None, 0.5)])
def test_same_iterations_on_hard_cases(spectrum, sigma):
    prob = make_linear_gaussian(8, 8, 8, sigma, seed=6, spectrum=spectrum)
    guide = GMMGuide(prob.model, 8, seed=5)
    gmm = guide.gmm()
    state = SemtruxState(guide.stepsize.clone(), guide.last_reward.clone(), guide.step.clone())
    target = PyroModelTarget(prob.model, prob.args)
    ids = torch.arange(8)
    for _ in range(15):  # from the same state each iteration: identical acceptance, steps equal to round-off
        g_new, s_new, i_new = semtrux_step(gmm, state, target, SemtruxConfig(), 5, ids)
        g_old, _, i_old = semtrux_step(gmm, state, target, SemtruxConfig(eta_search="bisection"), 5, ids)
        assert torch.equal(i_new.accepted, i_old.accepted)
        scale = gmm.chol.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True)  # relative to the component's size
        assert float(((g_new.means - g_old.means).abs() / scale).max()) < 1e-6
        assert float(((g_new.chol - g_old.chol).abs() / scale.unsqueeze(-1)).max()) < 1e-6
        gmm, state = g_new, s_new
