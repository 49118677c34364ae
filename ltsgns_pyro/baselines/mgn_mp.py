"""MGN(MP): the LTS-GNS model with the task latent fixed at z ≡ 0 and no inference (docs/spec.md §7; paper §5:
"MGN(MP) ... directly predicts the full trajectory", hence no input noise).

Nothing is duplicated: the model is :class:`~ltsgns_pyro.model.LTSGNS` (MPN encoder, node decoder,
ProDMP head); MGN(MP) only feeds it ``z = 0``, so the decoder cannot adapt to the material. It is trained by
regression of the whole future of an anchor: the loss is the MSE of the predicted positions at all
frames after the anchor, which is ``−log N(y; ŷ(z=0), σ² I)`` up to the factor ``2σ²/n`` and a constant
(tested). Evaluation predicts the anchor-0 trajectory with ``z = 0`` and ignores the context.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ltsgns_pyro.model import LTSGNS
from ltsgns_pyro.tasks import TaskBatch, TaskSet


def zero_latent(model: LTSGNS, num_tasks: int) -> torch.Tensor:
    """``z ≡ 0`` of shape ``[B, z_dim]`` on the model's device and dtype."""
    p = next(model.parameters())
    return torch.zeros(num_tasks, model.config.z_dim, dtype=p.dtype, device=p.device)


def future_batch(tasks: TaskSet, traj_index: Sequence[int], anchor: int) -> TaskBatch:
    """Training tasks at one ``anchor`` whose context is the whole future ``anchor+1 .. T`` (MGN(MP) training)."""
    future = np.arange(anchor + 1, tasks.num_steps + 1)
    return tasks.make_batch(
        traj_index, [anchor] * len(traj_index), np.tile(future, (len(traj_index), 1)), id_space="train"
    )


def mgn_mp_loss(model: LTSGNS, batch: TaskBatch) -> torch.Tensor:
    """MSE of the z = 0 prediction at the context frames (mean over frames, nodes and coordinates)."""
    if batch.context_pos is None or batch.context_size == 0:
        raise ValueError("mgn_mp_loss: the batch needs mesh context frames (use future_batch)")
    pred = model.trajectory(model.encode(batch), zero_latent(model, batch.num_tasks), batch.anchor_pos,
                            batch.context_times)
    return ((pred - batch.context_pos) ** 2).mean()


def predict_mgn_mp(model: LTSGNS, batch: TaskBatch, steps: torch.Tensor | None = None) -> torch.Tensor:
    """Positions ``[B, Q, N, D]`` at absolute frames ``steps`` (default anchor..T) with ``z = 0``."""
    return model.predict(batch, zero_latent(model, batch.num_tasks), steps=steps)
