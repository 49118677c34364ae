"""Full-trajectory predictions of a trained baseline, the interface evaluation uses (docs/spec.md §7).

:class:`BaselinePredictor` turns any of the three baselines into ``predict(trajectories) -> [B, T+1, N, D]``
(frame 0 is the anchor state, anchor 0): MGN and MGN(M) by an autoregressive :func:`rollout` (MGN(M) reads
ν from the trajectories, i.e. from the data file), MGN(MP) by one LTS-GNS decoder pass with ``z = 0``.
All three give prescribed nodes their recorded path (the boundary condition): the rollout at every step,
MGN(MP) through :func:`~ltsgns_pyro.tasks.apply_prescribed` (the batch carries no truth, only that path).
The context of a test task is ignored by all three. :func:`rollout_metrics` gives the paper's metrics.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ltsgns_pyro.baselines.mesh_model import MeshStepModel
from ltsgns_pyro.baselines.mgn_mp import predict_mgn_mp
from ltsgns_pyro.baselines.rollout import rollout
from ltsgns_pyro.baselines.states import TrajectoryTensors
from ltsgns_pyro.baselines.train import TrainResult
from ltsgns_pyro.graph import AnchorGraphBuilder
from ltsgns_pyro.model import LTSGNS
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.tasks import TaskSet, apply_prescribed


class BaselinePredictor:
    """``predict(trajectories) -> positions [B, T+1, N, D]`` for MGN, MGN(M) or MGN(MP).

    Args:
        trained: a :class:`~ltsgns_pyro.baselines.train.TrainResult` (from ``train_baseline`` or
            ``load_baseline``).
        device: where the prediction runs; trajectories are moved there.
    """

    def __init__(self, trained: TrainResult, device: torch.device | str = "cpu") -> None:
        self.method = trained.config.method
        self.model = trained.model.to(device).eval()
        self.device = device

    @torch.no_grad()
    def predict(self, trajectories: Sequence[Trajectory]) -> torch.Tensor:
        """Predicted mesh positions ``[B, T+1, N, D]`` of normalised trajectories from their frame 0."""
        trajs = list(trajectories)
        dtype = next(self.model.parameters()).dtype
        if isinstance(self.model, MeshStepModel):
            return rollout(self.model, TrajectoryTensors.from_trajectories(trajs, dtype=dtype, device=self.device))
        if not isinstance(self.model, LTSGNS):
            raise TypeError(f"BaselinePredictor: unsupported model {type(self.model).__name__}")
        tasks = TaskSet(trajs, AnchorGraphBuilder(self.model.spec), dtype=dtype)
        b, frames = len(trajs), range(tasks.num_steps + 1)
        batch = tasks.make_batch(range(b), [0] * b, np.zeros((b, 0), dtype=np.int64), target_steps=frames)
        batch = batch.without_truth().to(self.device)
        return apply_prescribed(predict_mgn_mp(self.model, batch, steps=batch.target_steps), batch)


def rollout_metrics(pred: torch.Tensor, truth: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per trajectory ``[B]``: ``rollout_mse`` over frames 1..T (frame 0, the given state, excluded) and
    ``last_mse`` at frame T; MSE = mean over nodes and coordinates of mesh nodes (docs/spec.md §7)."""
    if pred.shape != truth.shape or pred.dim() != 4:
        raise ValueError(
            f"rollout_metrics: pred {tuple(pred.shape)} and truth {tuple(truth.shape)} must both be [B, T+1, N, D]"
        )
    err = ((pred - truth.to(pred)) ** 2).mean((2, 3))  # [B, T+1]
    return {"rollout_mse": err[:, 1:].mean(1), "last_mse": err[:, -1]}
