"""Trajectory metrics on mesh nodes in normalised coordinates (SPEC §7).

MSE is the mean over steps, nodes and coordinates. Rollout MSE averages the predicted steps 1..T: the anchor
step t = 0 is **excluded** (it is the given initial state; the reference code included it for ProDMP models
only). Last-step MSE is the MSE at t = T. Calibration: the fraction of ground-truth coordinates inside the
central ``level`` interval of the predictive draws (per node coordinate, steps 1..T).
"""

from __future__ import annotations

import torch


def _future(steps: torch.Tensor, anchor: int = 0) -> torch.Tensor:
    keep = steps > anchor
    if not keep.any():
        raise ValueError(f"metrics: no predicted step after the anchor {anchor} in target steps {steps.tolist()}")
    return keep


def mse_over_time(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """``[B, Q, N, D]`` x2 -> ``[B, Q]`` MSE per task and step (mean over nodes and coordinates)."""
    if pred.shape != truth.shape:
        raise ValueError(f"metrics: prediction {tuple(pred.shape)} and ground truth {tuple(truth.shape)} differ")
    return (pred.double() - truth.double()).square().mean(dim=(-1, -2))


def rollout_mse(pred: torch.Tensor, truth: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """Per-task rollout MSE ``[B]`` over steps 1..T (``steps [Q]``: the absolute frames of dim 1; t = 0 excluded)."""
    return mse_over_time(pred, truth)[:, _future(steps)].mean(-1)


def last_step_mse(pred: torch.Tensor, truth: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """Per-task MSE ``[B]`` at the last step T."""
    return mse_over_time(pred, truth)[:, int(torch.argmax(steps))]


def interval_coverage(
    draws: torch.Tensor, truth: torch.Tensor, steps: torch.Tensor, level: float = 0.9
) -> torch.Tensor:
    """Fraction ``[B]`` of true coordinates inside the central ``level`` interval of ``draws [S, B, Q, N, D]``."""
    if not 0 < level < 1:
        raise ValueError(f"interval_coverage: level must lie in (0, 1), got {level}")
    keep = _future(steps)
    d = draws[:, :, keep].double()
    t = truth[:, keep].double()
    q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64)
    lo, hi = torch.quantile(d, q, dim=0)
    inside = (t >= lo) & (t <= hi)
    return inside.double().mean(dim=(-1, -2, -3))
