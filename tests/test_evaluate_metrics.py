"""Evaluation metrics (docs/spec.md §7) on closed forms: t = 0 excluded, last step, calibration of a known Gaussian."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ltsgns_pyro.evaluate import interval_coverage, last_step_mse, mse_over_time, rollout_mse


def test_rollout_excludes_the_anchor_step_and_last_step_is_t_T():
    truth = torch.zeros(2, 6, 4, 2)
    pred = truth.clone()
    pred[:, 0] = 100.0  # the anchor step must not count
    pred[0, 1:] = 0.1
    pred[1, 1:] = torch.linspace(0.1, 0.5, 5).view(5, 1, 1)
    steps = torch.arange(6)
    torch.testing.assert_close(rollout_mse(pred, truth, steps), torch.tensor([0.01, 0.11], dtype=torch.float64))
    torch.testing.assert_close(last_step_mse(pred, truth, steps), torch.tensor([0.01, 0.25], dtype=torch.float64))
    assert mse_over_time(pred, truth).shape == (2, 6)
    with pytest.raises(ValueError, match="differ"):
        rollout_mse(pred[:, :3], truth, steps)


def test_coverage_of_a_gaussian_predictive_is_its_level():
    g = torch.Generator().manual_seed(0)
    draws = torch.randn(4000, 1, 3, 50, 2, generator=g, dtype=torch.float64)
    truth = torch.randn(1, 3, 50, 2, generator=g, dtype=torch.float64)
    steps = torch.arange(3)
    cov = float(interval_coverage(draws, truth, steps, level=0.9))
    n = 2 * 50 * 2  # steps 1..2
    assert abs(cov - 0.9) < 4 * math.sqrt(0.09 / n)
    assert float(interval_coverage(draws, truth * 0, steps)) == 1.0
    assert float(interval_coverage(draws, truth * 0 + 10, steps)) == 0.0


def test_interval_ranks_give_the_exact_nominal_coverage():
    from ltsgns_pyro.evaluate.metrics import interval_ranks

    assert interval_ranks(199) == (10, 190, 0.9)
    j, k, nominal = interval_ranks(32)
    assert (j, k) == (2, 31) and nominal == pytest.approx(29 / 33)
    with pytest.raises(ValueError, match="too few"):
        interval_ranks(8)


@pytest.mark.parametrize("num_draws", [32, 199])
def test_a_calibrated_predictor_scores_the_nominal_coverage_whatever_the_draw_count(num_draws):
    # truth and draws from one distribution: the expected coverage is (k - j)/(S + 1), not the interpolated 0.85
    from ltsgns_pyro.evaluate.metrics import interval_ranks

    g = torch.Generator().manual_seed(1)
    draws = torch.randn(num_draws, 2000, 2, 5, 1, generator=g, dtype=torch.float64)
    truth = torch.randn(2000, 2, 5, 1, generator=g, dtype=torch.float64)
    cov = float(interval_coverage(draws, truth, torch.arange(2)).mean())
    nominal = interval_ranks(num_draws)[2]
    assert abs(cov - nominal) < 4 * math.sqrt(nominal * (1 - nominal) / 2000)  # tasks independent, 5 nodes each


def test_the_full_predictive_is_compared_with_a_noisy_observation():
    # a perfect latent model (draws = truth) with observation noise σ: the full predictive covers a noisy
    # observation at the nominal rate; against the noise-free truth it would cover (almost) everything
    from fakes import fake_plate

    from ltsgns_pyro.evaluate import NothingMovesPredictor, evaluate
    from ltsgns_pyro.evaluate.predictor import Prediction
    from ltsgns_pyro.tasks import TaskSet

    trajs = [fake_plate(seed) for seed in range(4)]
    tasks = TaskSet(trajs)

    class Exact:
        name = "exact"

        def __call__(self, batch, num_samples):
            truth = torch.as_tensor(np.stack([trajs[int(i)].mesh_pos for i in batch.traj_index]), dtype=torch.float32)
            draws = truth[None].expand(199, *truth.shape).clone()
            return Prediction(truth, truth, draws, 0.0, 0.0, noise_sigma=0.05)

    row = evaluate([Exact(), NothingMovesPredictor()], tasks, [2]).row("exact", 2)
    assert row["coverage_nominal"] == pytest.approx(0.9)
    assert row["coverage90_latent"] == 1.0  # the draws equal the truth
    assert abs(row["coverage90"] - 0.9) < 0.02
