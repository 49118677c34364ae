"""Trajectory metrics on mesh nodes in normalised coordinates (SPEC §7).

MSE is the mean over steps, nodes and coordinates, over **all mesh nodes** ("mesh nodes only", SPEC §7:
collider/gripper nodes are not mesh nodes), prescribed nodes included: every method gets the boundary
condition (:func:`~ltsgns_pyro.tasks.apply_prescribed`), so they contribute an exact 0 for every method.
Rollout MSE averages the predicted steps 1..T: the anchor step t = 0 is **excluded** (it is the given initial
state; the reference code included it for ProDMP models only). Last-step MSE is the MSE at t = T.
Calibration: the fraction of ground-truth coordinates inside the central ``level`` interval of the predictive
draws (per node coordinate, steps 1..T), over the **free** nodes only: the draws of prescribed nodes are the
recorded path with zero spread, trivially "covered", so ``free`` excludes them.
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
    draws: torch.Tensor, truth: torch.Tensor, steps: torch.Tensor, level: float = 0.9,
    free: torch.Tensor | None = None,
) -> torch.Tensor:
    """Fraction ``[B]`` of true coordinates inside the central ``level`` interval of ``draws [S, B, Q, N, D]``,
    counted over the nodes ``free [B, N]`` (bool; default all; evaluation passes ``~batch.prescribed``)."""
    if not 0 < level < 1:
        raise ValueError(f"interval_coverage: level must lie in (0, 1), got {level}")
    keep = _future(steps)
    d = draws[:, :, keep].double()
    t = truth[:, keep].double()
    q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64)
    lo, hi = torch.quantile(d, q, dim=0)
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
