"""Trajectory metrics on mesh nodes in normalised coordinates (docs/spec.md §7).

MSE is the mean over steps, nodes and coordinates, over **all mesh nodes** ("mesh nodes only", docs/spec.md §7:
collider/gripper nodes are not mesh nodes), prescribed nodes included: every method gets the boundary
condition (:func:`~ltsgns_pyro.tasks.apply_prescribed`), so they contribute an exact 0 for every method.
Rollout MSE averages the predicted steps 1..T: the anchor step t = 0 is **excluded** (it is the given initial
state; the reference code included it for ProDMP models only). Last-step MSE is the MSE at t = T.
Calibration: the fraction of ground-truth coordinates inside the central ``level`` interval of the predictive
draws (per node coordinate, steps 1..T; the interval between two order statistics, :func:`interval_ranks`, with
its exact nominal coverage), over the **free** nodes only: the draws of prescribed nodes are the
recorded path with zero spread, trivially "covered", so ``free`` excludes them.
"""

from __future__ import annotations

import math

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


def interval_ranks(num_draws: int, level: float = 0.9) -> tuple[int, int, float]:
    """The order statistics that bound the central ``level`` interval of ``num_draws`` predictive draws.

    Returns ``(j, k, nominal)``: the interval is ``[x_(j), x_(k)]`` (1-based order statistics) with
    ``j = round((1 − level)/2 · (S + 1))`` and ``k = S + 1 − j``. For exchangeable draws a new value from the same
    distribution falls inside with probability exactly ``(k − j)/(S + 1)``, the ``nominal`` coverage a perfectly
    calibrated predictor reaches; it equals ``level`` when ``(1 − level)/2 · (S + 1)`` is an integer
    (``S = 199`` for 90 %). Interpolated empirical quantiles of few draws cover less than ``level`` (32 draws and
    5/95 % quantiles: 0.85), which is why the interval is defined by ranks.
    """
    if not 0 < level < 1:
        raise ValueError(f"interval_ranks: level must lie in (0, 1), got {level}")
    j = round((1 - level) / 2 * (num_draws + 1))
    if j < 1:
        raise ValueError(f"interval_ranks: {num_draws} draws are too few for a central {level:.0%} interval "
                         f"(need >= {math.ceil(2 / (1 - level) - 1)})")
    k = num_draws + 1 - j
    return j, k, (k - j) / (num_draws + 1)


def interval_coverage(
    draws: torch.Tensor, truth: torch.Tensor, steps: torch.Tensor, level: float = 0.9,
    free: torch.Tensor | None = None,
) -> torch.Tensor:
    """Fraction ``[B]`` of true coordinates inside the central ``level`` interval of ``draws [S, B, Q, N, D]``
    (bounded by the order statistics of :func:`interval_ranks`, whose ``nominal`` is what a calibrated predictor
    scores), counted over the nodes ``free [B, N]`` (bool; default all; evaluation passes ``~batch.prescribed``)."""
    keep = _future(steps)
    j, k, _ = interval_ranks(draws.shape[0], level)
    d = draws[:, :, keep]
    t = truth[:, keep].to(d.dtype)
    lo = torch.kthvalue(d, j, dim=0).values
    hi = torch.kthvalue(d, k, dim=0).values
    inside = ((t >= lo) & (t <= hi)).double()
    if free is None:
        return inside.mean(dim=(-1, -2, -3))
    if tuple(free.shape) != tuple(t.shape[:1] + t.shape[2:3]) or free.dtype != torch.bool:
        raise ValueError(f"interval_coverage: free must be a bool mask [B, N] = {[t.shape[0], t.shape[2]]}, "
                         f"got {free.dtype} {tuple(free.shape)}")
    w = free.to(inside.dtype)[:, None, :, None]
    counted = w.sum(dim=(-1, -2, -3)) * t.shape[1] * t.shape[3]  # [B]: free nodes × steps × DOFs per task
    if bool((counted == 0).any()):
        raise ValueError("interval_coverage: a task has no free node to count")
    return (inside * w).sum(dim=(-1, -2, -3)) / counted
