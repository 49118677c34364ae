"""SEMTRUX on the numerically hard cases, checked against the exact posterior (docs/spec.md §6).

Moments are compared in the exact posterior's whitened coordinates (errors in posterior standard
deviations), from the mixture's closed-form moments (no sampling noise)."""

from __future__ import annotations

import math

import pytest
import torch

from inference.guide import GMMGuide
from inference.semtrux import SemtruxConfig
from inference.toy_models import make_bimodal, make_linear_gaussian


def whitened_errors(mean, cov, ref_mean, ref_cov) -> tuple[float, float]:
    """Max over tasks of ||W(m - m*)|| and ||W C Wᵀ - I||_F / sqrt(d), W = chol(C*)^-1."""
    d = ref_mean.shape[-1]
    L = torch.linalg.cholesky(ref_cov)
    eye = torch.eye(d, dtype=torch.float64).expand_as(L)
    W = torch.linalg.solve_triangular(L, eye, upper=False)
    dm = (W @ (mean - ref_mean).unsqueeze(-1)).squeeze(-1).norm(dim=-1)
    dc = torch.linalg.matrix_norm(W @ cov @ W.transpose(-1, -2) - eye) / math.sqrt(d)
    return float(dm.max()), float(dc.max())


CASES = {
    # name: (problem, config, iterations, tolerance in posterior standard deviations)
    "peaked_sigma_1e-3_float32": (lambda: make_linear_gaussian(
        8, 8, sigma=1e-3, seed=6, spectrum=torch.full((8,), 1e6 + 1.0), dtype=torch.float32),
        SemtruxConfig(num_components=3), 60, 0.05),
    "condition_1e8_float32": (lambda: make_linear_gaussian(
        8, 8, 8, 1.0, seed=7, spectrum=torch.logspace(0, 8, 8, dtype=torch.float64), dtype=torch.float32),
        SemtruxConfig(num_components=3), 60, 0.05),
    "condition_1e8_float64": (lambda: make_linear_gaussian(
        8, 8, 8, 1.0, seed=7, spectrum=torch.logspace(0, 8, 8, dtype=torch.float64)),
        SemtruxConfig(num_components=3), 60, 0.05),
    "d1_K3": (lambda: make_linear_gaussian(8, 1, 3, 0.5, seed=1), SemtruxConfig(num_components=3, dim=1), 60, 0.05),
    "d32_K1_float32": (lambda: make_linear_gaussian(4, 32, 32, 0.5, seed=2, dtype=torch.float32),
                       SemtruxConfig(num_components=1, dim=32), 60, 0.01),
    "K10_peaked_float32": (lambda: make_linear_gaussian(
        8, 8, sigma=1e-2, seed=8, spectrum=torch.full((8,), 1e4 + 1.0), dtype=torch.float32),
        SemtruxConfig(num_components=10), 80, 0.1),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_hard_case_lands_on_the_exact_posterior(name):
    make, cfg, iters, tol = CASES[name]
    prob = make()
    B = prob.mean.shape[0]
    guide = GMMGuide(prob.model, B, config=cfg, seed=0)
    res = guide.update(*prob.args, num_iters=iters)
    assert res.accept_rate > 0.3
    mean, cov = guide.moments()
    dm, dc = whitened_errors(mean, cov, prob.mean, prob.cov)
    assert dm < tol and dc < tol, (name, dm, dc)
    assert torch.isfinite(guide.means).all() and torch.isfinite(guide.chol).all()


def test_well_separated_modes_get_their_exact_masses():
    # z_1 modes at ±2 with standard deviation 0.05 each: essentially no mass between them
    prob = make_bimodal(num_tasks=8, dim=3, sigma_sq=0.2, y_sq=4.0, seed=0)
    guide = GMMGuide(prob.model, 8, config=SemtruxConfig(num_components=5, dim=3), seed=0)
    guide.update(*prob.args, num_iters=100)
    z = guide.sample_latent(20000, generator=torch.Generator().manual_seed(0))
    exact = prob.exact_samples(20000)
    pos = (z[..., 0] > 0).double().mean(0)
    assert torch.all((pos - 0.5).abs() < 0.05), pos  # exact: 0.5 by symmetry
    for stat in (lambda x: x[..., 0].abs().mean(0), lambda x: x[..., 0].abs().std(0)):
        torch.testing.assert_close(stat(z), stat(exact), atol=0.01, rtol=0)
    mean, cov = guide.moments()
    torch.testing.assert_close(cov[:, 0, 0], prob.cov[:, 0, 0], atol=0.05, rtol=0)
    torch.testing.assert_close(mean[:, 1:], prob.mean[:, 1:], atol=0.05, rtol=0)
