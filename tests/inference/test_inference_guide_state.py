"""GMMGuide state (docs/spec.md §6): starting from given mixtures, and the per-row sample-reuse buffer."""

from __future__ import annotations

import io

import pytest
import torch

from inference.gmm import GMM, mixture_moments
from inference.guide import GMMGuide
from inference.semtrux import SemtruxConfig
from inference.toy_models import make_linear_gaussian


@pytest.fixture(scope="module")
def problem():
    return make_linear_gaussian(6, 4, 4, 0.5, seed=40)


def given_mixtures(B: int, K: int, d: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    means = 3.0 * torch.randn(B, K, d, dtype=torch.float64, generator=g)
    M = torch.randn(B, K, d, d, dtype=torch.float64, generator=g)
    cov = M @ M.transpose(-1, -2) + 0.1 * torch.eye(d, dtype=torch.float64)
    log_w = torch.log(torch.rand(B, K, dtype=torch.float64, generator=g))
    return log_w, means, cov


def test_set_mixtures_starts_rows_from_given_mixtures(problem):
    guide = GMMGuide(problem.model, 6, config=SemtruxConfig(num_components=2, dim=4), seed=0)
    guide.update(*problem.args, num_iters=3)
    log_w, means, cov = given_mixtures(2, 2, 4)
    ids = torch.tensor([4, 1])
    untouched = guide.gmm(torch.tensor([0, 2, 3, 5]))
    guide.set_mixtures(log_w, means, cov, task_ids=ids)
    g = guide.gmm(ids)
    torch.testing.assert_close(g.log_weights, torch.log_softmax(log_w, -1), rtol=0, atol=1e-12)
    torch.testing.assert_close(g.means, means, rtol=0, atol=0)
    torch.testing.assert_close(g.covariances(), cov, rtol=1e-12, atol=1e-12)
    expected = mixture_moments(GMM(torch.log_softmax(log_w, -1), means, torch.linalg.cholesky(cov)))
    for a, b in zip(guide.moments(ids), expected, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert torch.all(guide.step[ids] == 0) and torch.all(guide.stepsize[ids] == guide.config.initial_stepsize)
    other = guide.gmm(torch.tensor([0, 2, 3, 5]))
    assert torch.equal(other.means, untouched.means) and torch.equal(other.chol, untouched.chol)
    # a GMM object, broadcasting one mixture to all rows
    guide.set_mixtures(gmm=GMM(log_w[:1], means[:1], torch.linalg.cholesky(cov[:1])))
    torch.testing.assert_close(guide.means, means[:1].expand(6, 2, 4), rtol=0, atol=0)


def test_set_mixtures_rejects_bad_input(problem):
    guide = GMMGuide(problem.model, 6, config=SemtruxConfig(num_components=2, dim=4))
    log_w, means, cov = given_mixtures(6, 2, 4)
    with pytest.raises(ValueError, match="means must have shape"):
        guide.set_mixtures(log_w, means[:, :1], cov)
    with pytest.raises(ValueError, match="positive definite"):
        guide.set_mixtures(log_w, means, -cov)
    with pytest.raises(ValueError, match="exactly one of covariances or chol"):
        guide.set_mixtures(log_w, means)
    with pytest.raises(ValueError, match="log_weights must have shape"):
        guide.set_mixtures(log_w[:, :1], means, cov)


def test_sample_reuse_buffer_is_kept_per_row_across_update_calls(problem):
    cfg = SemtruxConfig.variant("SAMTRUX", num_components=2, dim=4, samples_per_component=10)
    one_call = GMMGuide(problem.model, 6, config=cfg, seed=3)
    one_call.update(*problem.args, num_iters=6)
    looped = GMMGuide(problem.model, 6, config=cfg, seed=3)
    for _ in range(6):
        looped.update(*problem.args, num_iters=1)
    for name in ("log_weights", "means", "chol", "stepsize", "last_reward", "history_z", "history_count"):
        torch.testing.assert_close(getattr(looped, name), getattr(one_call, name), rtol=1e-12, atol=1e-12)
    assert torch.all(looped.history_count == 2)
    # and the buffer matters: forgetting it between calls changes the result
    forgetful = GMMGuide(problem.model, 6, config=cfg, seed=3)
    for _ in range(6):
        forgetful.clear_sample_history()
        forgetful.update(*problem.args, num_iters=1)
    assert float((forgetful.means - one_call.means).abs().max()) > 1e-6
    # it is part of state_dict: a restored guide continues exactly like the original
    buf = io.BytesIO()
    torch.save(looped.state_dict(), buf)
    assert "history_z" in looped.state_dict()
    restored = GMMGuide(problem.model, 6, config=cfg, seed=0)
    restored.load_state_dict(torch.load(io.BytesIO(buf.getvalue())))
    looped.update(*problem.args, num_iters=2)
    restored.update(*problem.args, num_iters=2)
    torch.testing.assert_close(restored.means, looped.means, rtol=0, atol=0)
    # a subset update touches only its rows' buffers; reset_from_prior empties a row's buffer
    before = looped.history_z.clone()
    sub = [a[:2] if torch.is_tensor(a) else a for a in problem.args]
    looped.update(*sub, num_iters=1, task_ids=torch.tensor([0, 1]))
    assert torch.equal(looped.history_z[2:], before[2:]) and not torch.equal(looped.history_z[:2], before[:2])
    looped.reset_from_prior(torch.tensor([5]))
    assert int(looped.history_count[5]) == 0 and int(looped.history_count[4]) == 2


def test_default_config_has_no_buffer_in_state_dict(problem):
    assert not any(k.startswith("history_") for k in GMMGuide(problem.model, 6).state_dict())
