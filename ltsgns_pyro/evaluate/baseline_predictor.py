"""The baselines as evaluation :class:`~ltsgns_pyro.evaluate.predictor.Predictor` s (docs/spec.md §7): one code path.

:class:`BaselineTaskPredictor` wraps a trained baseline (:class:`~ltsgns_pyro.baselines.TrainResult`) for
:func:`~ltsgns_pyro.evaluate.evaluate`: for a test batch (anchor 0) it predicts the batch's trajectories with
:class:`~ltsgns_pyro.baselines.BaselinePredictor` — an MGN / MGN(M) rollout from frame 0 along the recorded
kinematic path (MGN(M) reads ν from the trajectory, i.e. from the data file), or the MGN(MP) decoder with
z = 0 — and returns it at ``batch.target_steps``. Prescribed nodes follow their recorded path in all three
(the rollout steps along it; MGN(MP) through :func:`~ltsgns_pyro.tasks.apply_prescribed` in
:class:`~ltsgns_pyro.baselines.BaselinePredictor`). The context is ignored; the methods are deterministic
(``mean == single``, no predictive draws, so ``coverage90`` is NaN) and have no inference time.
"""

from __future__ import annotations

import time

import torch

from ltsgns_pyro.baselines import BaselinePredictor, TrainResult
from ltsgns_pyro.evaluate.predictor import Prediction
from ltsgns_pyro.tasks import TaskBatch, TaskSet


class BaselineTaskPredictor:
    """``__call__(batch, num_samples) -> Prediction`` for MGN, MGN(M) or MGN(MP); ``name`` is the method."""

    def __init__(self, trained: TrainResult, tasks: TaskSet, device: torch.device | str = "cpu") -> None:
        self.name = trained.config.method
        self.tasks = tasks
        self.predictor = BaselinePredictor(trained, device=device)

    def __call__(self, batch: TaskBatch, num_samples: int) -> Prediction:
        if int(batch.anchor_steps.abs().max()) != 0:
            raise ValueError(f"{self.name}: baselines are evaluated from anchor 0, got anchors "
                             f"{batch.anchor_steps.tolist()}")
        trajs = [self.tasks.trajectories[int(i)] for i in batch.traj_index.cpu()]
        t0 = time.perf_counter()
        full = self.predictor.predict(trajs)  # [B, T+1, N, D]
        pred = full[:, batch.target_steps.to(full.device)].cpu()
        return Prediction(pred, pred, None, 0.0, time.perf_counter() - t0)
