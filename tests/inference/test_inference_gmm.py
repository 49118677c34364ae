"""Batched GMM algebra, the per-task random streams and the task table."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import MixtureSameFamily, MultivariateNormal, kl_divergence
from torch.distributions.categorical import Categorical

from inference.gmm import (
    GMM,
    GMMTable,
    component_log_prob,
    gaussian_kl,
    log_prob,
    log_prob_and_grad,
    mixture_moments,
    precision_to_chol,
    responsibilities,
    sample,
)
from inference.rng import task_normal


def random_gmm(B: int = 5, K: int = 3, d: int = 4, seed: int = 0) -> GMM:
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, K, d, d, dtype=torch.float64, generator=g)
    cov = A @ A.transpose(-1, -2) / d + 0.2 * torch.eye(d, dtype=torch.float64)
    logits = torch.randn(B, K, dtype=torch.float64, generator=g)
    means = 2 * torch.randn(B, K, d, dtype=torch.float64, generator=g)
    return GMM(torch.log_softmax(logits, -1), means, torch.linalg.cholesky(cov))


def torch_mixture(gmm: GMM) -> MixtureSameFamily:
    return MixtureSameFamily(Categorical(logits=gmm.log_weights), MultivariateNormal(gmm.means, scale_tril=gmm.chol))


def test_log_prob_matches_torch_mixture_and_components():
    gmm = random_gmm()
    z = torch.randn(7, 5, 4, dtype=torch.float64)
    torch.testing.assert_close(log_prob(gmm, z), torch_mixture(gmm).log_prob(z))
    comps = MultivariateNormal(gmm.means, scale_tril=gmm.chol).log_prob(z.unsqueeze(-2))
    torch.testing.assert_close(component_log_prob(gmm, z), comps)


def test_closed_form_gradient_matches_autograd_and_responsibilities_sum_to_one():
    gmm = random_gmm(seed=1)
    z = torch.randn(6, 5, 4, dtype=torch.float64, requires_grad=True)
    (auto,) = torch.autograd.grad(torch_mixture(gmm).log_prob(z).sum(), z)
    lq, grad = log_prob_and_grad(gmm, z.detach())
    torch.testing.assert_close(grad, auto)
    torch.testing.assert_close(responsibilities(gmm, z.detach()).sum(-1), torch.ones(6, 5, dtype=torch.float64))


def test_gaussian_kl_matches_torch():
    a, b = random_gmm(seed=2), random_gmm(seed=3)
    ours = gaussian_kl(a.means, a.chol, b.means, b.chol)
    ref = kl_divergence(MultivariateNormal(a.means, scale_tril=a.chol), MultivariateNormal(b.means, scale_tril=b.chol))
    torch.testing.assert_close(ours, ref)
    assert torch.all(gaussian_kl(a.means, a.chol, a.means, a.chol).abs() < 1e-12)


def test_precision_to_chol_inverts_and_flags_indefinite():
    gmm = random_gmm(seed=4)
    L, info = precision_to_chol(gmm.precisions())
    assert torch.all(info == 0)
    torch.testing.assert_close(L @ L.transpose(-1, -2), gmm.covariances())
    assert torch.all(torch.triu(L, 1) == 0)
    bad = -torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    _, info = precision_to_chol(bad)
    assert torch.all(info != 0)


def test_ancestral_sampling_labels_and_moments():
    gmm = random_gmm(B=2, K=2, d=3, seed=5)
    z, labels = sample(gmm, 40000, torch.Generator().manual_seed(0))
    assert z.shape == (40000, 2, 3) and labels.shape == (40000, 2)
    freq = torch.stack([(labels == k).double().mean(0) for k in range(2)], -1)
    torch.testing.assert_close(freq, gmm.log_weights.exp(), atol=0.01, rtol=0)
    mean, cov = mixture_moments(gmm)
    torch.testing.assert_close(z.mean(0), mean, atol=0.06, rtol=0)
    emp = torch.stack([torch.cov(z[:, b].T) for b in range(2)])
    torch.testing.assert_close(emp, cov, atol=0.15, rtol=0.03)
    # samples with label k come from component k
    k0 = labels[:, 0] == 0
    torch.testing.assert_close(z[k0, 0].mean(0), gmm.means[0, 0], atol=0.08, rtol=0)


def test_task_streams_do_not_depend_on_the_batch():
    ids = torch.tensor([4, 9, 2])
    steps = torch.tensor([0, 3, 1])
    batch = task_normal(7, ids, steps, 1, (10, 2))
    for i in range(3):
        single = task_normal(7, ids[i : i + 1], steps[i : i + 1], 1, (10, 2))
        assert torch.equal(batch[i], single[0])
    other_step = task_normal(7, ids, steps + 1, 1, (10, 2))
    assert not torch.allclose(batch, other_step)
    big = task_normal(0, torch.arange(200), torch.zeros(200, dtype=torch.long), 1, (50, 8))
    assert abs(float(big.mean())) < 0.01 and abs(float(big.std()) - 1) < 0.01


def test_table_gather_scatter_and_id_errors():
    table = GMMTable(10, 2, 3)
    ids = torch.tensor([7, 1])
    g = table.gather(ids)
    g.means += torch.arange(2, dtype=torch.float64)[:, None, None] + 1.0
    table.scatter(ids, g)
    assert torch.all(table.means[7] == 1) and torch.all(table.means[1] == 2) and torch.all(table.means[0] == 0)
    assert math.isclose(float(table.log_weights.exp().sum(-1)[0]), 1.0)
    with pytest.raises(IndexError, match=r"must lie in \[0, 10\)"):
        table.gather(torch.tensor([3, 10]))
    with pytest.raises(ValueError, match="distinct"):
        table.gather(torch.tensor([3, 3]))
    with pytest.raises(TypeError, match="integer tensor"):
        table.gather(torch.tensor([1.0]))
    with pytest.raises(ValueError, match="1-D"):
        table.gather(torch.tensor([[1]]))
