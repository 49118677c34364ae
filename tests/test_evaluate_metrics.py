"""Evaluation metrics (docs/spec.md §7) on closed forms: t = 0 excluded, last step, calibration of a known Gaussian."""

from __future__ import annotations

import math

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
