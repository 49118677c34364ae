"""Autoregressive MGN rollouts (docs/spec.md §7): ``T`` steps from the anchor state, batched over trajectories.

Every step rebuilds the graph from the *predicted* mesh positions with torch ops only (no NumPy round
trip) and moves the kinematic object along its recorded path; prescribed mesh nodes
(``TrajectoryTensors.prescribed``) follow their recorded path too (they equal the data); the mesh velocity
input of the next step is the predicted increment. Runs under ``torch.no_grad`` and leaves the normalisers
untouched. Non-finite predicted positions (a diverged model) raise :class:`RolloutDivergedError` naming the
frame and the trajectories.
"""

from __future__ import annotations

import torch

from ltsgns_pyro.baselines.mesh_model import MeshStepModel
from ltsgns_pyro.baselines.states import MeshState, TrajectoryTensors


class RolloutDivergedError(FloatingPointError):
    """A rollout predicted NaN or Inf positions."""


@torch.no_grad()
def rollout(
    model: MeshStepModel, data: TrajectoryTensors, anchor: int = 0, num_steps: int | None = None
) -> torch.Tensor:
    """Predicted mesh positions ``[B, K+1, N, D]`` at frames ``anchor .. anchor+K`` (index 0: the anchor state).

    Args:
        model: a (trained) :class:`MeshStepModel`.
        data: the trajectories; only their anchor state (and the frame before it, for the velocity
            input), their kinematic path and ν (MGN(M)) are read.
        anchor: first frame; num_steps: K, default ``T − anchor``.
    """
    t = data.num_steps
    k = t - anchor if num_steps is None else num_steps
    if not 0 <= anchor <= t or not 0 <= k <= t - anchor:
        raise ValueError(f"rollout: need 0 <= anchor <= T and anchor + num_steps <= T = {t}; got {anchor}, {k}")
    pos = data.mesh_pos[:, anchor]
    prev = data.mesh_pos[:, max(anchor - 1, 0)]
    rest = data.mesh_pos[:, 0]
    fixed = data.prescribed
    frames = [pos]
    for f in range(anchor, anchor + k):
        state = MeshState(rest, pos, prev, data.collider_pos[:, f], data.collider_pos[:, f + 1], data.nu, fixed)
        nxt = model.step(state)
        bad = ~torch.isfinite(nxt).flatten(1).all(1)
        if bool(bad.any()):
            raise RolloutDivergedError(
                f"rollout: non-finite predicted positions at frame {f + 1} (step {f + 1 - anchor} of {k}) in "
                f"trajectories {bad.nonzero().flatten().tolist()} of the batch; the model diverged"
            )
        if fixed is not None:
            nxt = torch.where(fixed.unsqueeze(-1), data.mesh_pos[:, f + 1], nxt)
        prev, pos = pos, nxt
        frames.append(pos)
    return torch.stack(frames, 1)
