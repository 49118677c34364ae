"""A batch of test tasks as the inference problem of :func:`inference.compare` (docs/spec.md §6–7).

The comparison of inference schemes on the trained model (SEMTRUX, Pyro SVI guides, NUTS) needs three
things from the LTS-GNS side, all here so the benchmark and the notebook share them:

* :func:`task_posterior_model` — the Pyro model of the batch's task posteriors
  ``p(z_b | context_b) ∝ p(context_b | z_b) p(z_b)`` with the encoder output computed once and passed back in
  (``model(batch, encoding=...)``; the batch's targets are dropped so no ``"trajectory"`` site is computed at
  every call). Build the batch with all tasks of its id space (``num_tasks_total == B``, e.g.
  ``load_tasks(..., max_trajectories=B)`` and one test batch) so the task plate scales nothing and the
  posterior is exactly that of each task.
* :func:`sample_rollout_mse` — the rollout MSE (t = 0 excluded, :func:`~ltsgns_pyro.evaluate.rollout_mse`)
  of the trajectories predicted from posterior samples, averaged over the samples: the expected error of the
  reference protocol's one-sample prediction, with less noise than a single draw.
* :func:`posterior_rollout_metrics` — that as an ``extra_metrics`` callable for :func:`inference.compare`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from typing import Any

import torch

from inference import SemtruxConfig
from ltsgns_pyro.evaluate.metrics import rollout_mse
from ltsgns_pyro.model import LTSGNS, Encoding
from ltsgns_pyro.tasks import TaskBatch, apply_prescribed

__all__ = ["posterior_rollout_metrics", "sample_rollout_mse", "semtrux_options", "task_posterior_model"]


def task_posterior_model(model: LTSGNS, batch: TaskBatch) -> tuple[Callable[..., Any], tuple, Encoding]:
    """``(fn, args, encoding)``: ``fn(*args)`` runs the Pyro model on ``batch``'s context with a cached encoding.

    Raises ``ValueError`` if the batch is a subsample of a larger id space (the plate would scale the
    likelihood by ``num_tasks_total / B`` and every method would sample a tempered posterior).
    """
    if batch.num_tasks_total != batch.num_tasks:
        raise ValueError(
            f"task_posterior_model: the batch holds {batch.num_tasks} of num_tasks_total={batch.num_tasks_total} "
            "tasks; build it from a task set of exactly its trajectories (load_tasks(..., max_trajectories=B))"
        )
    inference_batch = replace(batch, target_steps=None, target_pos=None, prescribed_pos=None)
    with torch.no_grad():
        encoding = model.encode(inference_batch)

    def fn(b: TaskBatch, encoding: Encoding) -> torch.Tensor:
        return model(b, encoding=encoding)

    return fn, (inference_batch, encoding), encoding


def sample_rollout_mse(
    model: LTSGNS, batch: TaskBatch, z: torch.Tensor, encoding: Encoding | None = None
) -> torch.Tensor:
    """Per-task rollout MSE ``[B]`` of the trajectories from ``z [S, B, d]``, averaged over the S samples
    (prescribed nodes on their recorded path, as in ``ltsgns evaluate``)."""
    if batch.target_pos is None:
        raise ValueError("sample_rollout_mse: the batch has no targets (build it with test_batches)")
    S, B = z.shape[0], z.shape[1]
    with torch.no_grad():
        pred = apply_prescribed(model.predict(batch, z.to(model.dtype), encoding=encoding), batch)  # [S, B, Q, N, D]
        truth = batch.target_pos.expand(S, *batch.target_pos.shape)
        per = rollout_mse(pred.flatten(0, 1).cpu(), truth.flatten(0, 1).cpu(), batch.target_steps.cpu())
    return per.view(S, B).mean(0)


def posterior_rollout_metrics(
    model: LTSGNS,
    batch: TaskBatch,
    encoding: Encoding | None = None,
    num_samples: int = 16,
    subset: Sequence[int] | None = None,
) -> Callable[[torch.Tensor], dict[str, float]]:
    """``samples [n, B, d] -> {"rollout_mse": ..., "rollout_mse_subset": ...}`` from the first ``num_samples``
    samples (``rollout_mse_subset``: the mean over the tasks ``subset`` only, when given)."""

    def metrics(samples: torch.Tensor) -> dict[str, float]:
        if not torch.isfinite(samples).all():
            out = {"rollout_mse": float("inf")}
            return out | ({"rollout_mse_subset": float("inf")} if subset is not None else {})
        per = sample_rollout_mse(model, batch, samples[:num_samples], encoding)
        out = {"rollout_mse": float(per.mean())}
        if subset is not None:
            out["rollout_mse_subset"] = float(per[list(subset)].mean())
        return out

    return metrics


def semtrux_options(config: SemtruxConfig) -> dict[str, Any]:
    """A :class:`SemtruxConfig` as ``method_options`` of a SEMTRUX method in :func:`inference.compare`."""
    return {k: v for k, v in asdict(config).items() if k != "dim"}
