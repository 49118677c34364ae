"""Trajectories as stacked tensors and the one-step states MGN reads (docs/spec.md §7 baselines).

:class:`TrajectoryTensors` stacks ``B`` trajectories of one task family (same mesh topology and length)
into tensors; :meth:`TrajectoryTensors.state` cuts the :class:`MeshState` at any (trajectory, frame)
pairs, the input of one MGN step. The kinematic object's next position comes from the recorded path
(the collider/gripper is scripted, never predicted).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ltsgns_pyro.scenes.trajectory import Trajectory


@dataclass
class MeshState:
    """The state of ``B`` meshes at one frame (mesh nodes ``N``, kinematic nodes ``M``, dimension ``D``).

    Attributes:
        rest: ``[B, N, D]`` frame-0 mesh positions (mesh-space edge features).
        pos: ``[B, N, D]`` current mesh positions.
        prev: ``[B, N, D]`` mesh positions one frame earlier (``pos`` itself at frame 0): velocity input.
        collider: ``[B, M, D]`` kinematic positions now.
        collider_next: ``[B, M, D]`` kinematic positions at the next frame (the recorded path).
        nu: ``[B]`` Poisson's ratio (read only by MGN(M)).
        prescribed: ``[B, N]`` bool, mesh nodes whose path the simulator prescribes (fixed base, gripped
            patch; ``Trajectory.prescribed``), or None (every node free).
    """

    rest: torch.Tensor
    pos: torch.Tensor
    prev: torch.Tensor
    collider: torch.Tensor
    collider_next: torch.Tensor
    nu: torch.Tensor
    prescribed: torch.Tensor | None = None

    def free(self) -> torch.Tensor:
        """``[B, N]`` bool, the nodes MGN predicts (not prescribed)."""
        if self.prescribed is None:
            return torch.ones(self.pos.shape[:2], dtype=torch.bool, device=self.pos.device)
        return ~self.prescribed

    @property
    def num_graphs(self) -> int:
        return int(self.pos.shape[0])


@dataclass
class TrajectoryTensors:
    """``B`` trajectories of one task family as tensors (normalised coordinates).

    Attributes:
        task: task family name (``"plate"``, ``"tissue"``).
        mesh_pos: ``[B, T+1, N, D]``; collider_pos: ``[B, T+1, M, D]``; nu: ``[B]``.
        edges: ``[E, 2]`` mesh edges and collider_faces ``[Fc, 3]``, shared by all trajectories.
        prescribed: ``[B, N]`` bool prescribed-node masks (``Trajectory.prescribed_mask``).
    """

    task: str
    mesh_pos: torch.Tensor
    collider_pos: torch.Tensor
    nu: torch.Tensor
    edges: np.ndarray
    collider_faces: np.ndarray
    prescribed: torch.Tensor | None = None

    @classmethod
    def from_trajectories(
        cls, trajectories: Sequence[Trajectory], dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
    ) -> TrajectoryTensors:
        """Stack trajectories; they must share task, mesh size, length and edges (a clear error otherwise)."""
        trajs = list(trajectories)
        if not trajs:
            raise ValueError("TrajectoryTensors: no trajectories given")
        first = trajs[0]
        for i, tr in enumerate(trajs):
            if tr.task != first.task or tr.mesh_pos.shape != first.mesh_pos.shape:
                raise ValueError(
                    f"TrajectoryTensors: trajectory {i} ({tr.task}, mesh {tr.mesh_pos.shape}) differs from "
                    f"trajectory 0 ({first.task}, mesh {first.mesh_pos.shape})"
                )
            if tr.collider_pos.shape != first.collider_pos.shape or not np.array_equal(tr.edges, first.edges):
                raise ValueError(f"TrajectoryTensors: trajectory {i} has another collider size or mesh edges")
        f = dict(dtype=dtype, device=device)
        return cls(
            task=first.task,
            mesh_pos=torch.as_tensor(np.stack([t.mesh_pos for t in trajs]), **f),
            collider_pos=torch.as_tensor(np.stack([t.collider_pos for t in trajs]), **f),
            nu=torch.as_tensor([float(t.poisson_ratio) for t in trajs], **f),
            edges=np.asarray(first.edges),
            collider_faces=np.asarray(first.collider_faces),
            prescribed=torch.as_tensor(np.stack([t.prescribed_mask for t in trajs]), device=device),
        )

    @property
    def num_trajectories(self) -> int:
        return int(self.mesh_pos.shape[0])

    @property
    def num_steps(self) -> int:
        """T, recorded steps after the initial state."""
        return int(self.mesh_pos.shape[1]) - 1

    @property
    def dim(self) -> int:
        return int(self.mesh_pos.shape[-1])

    def state(self, traj: torch.Tensor, step: torch.Tensor) -> MeshState:
        """The :class:`MeshState` of trajectories ``traj [P]`` at frames ``step [P]`` (``0 <= step < T``)."""
        traj, step = torch.as_tensor(traj, dtype=torch.long), torch.as_tensor(step, dtype=torch.long)
        if step.numel() and (int(step.min()) < 0 or int(step.max()) >= self.num_steps):
            raise ValueError(f"TrajectoryTensors.state: frames must lie in [0, {self.num_steps}), got {step.tolist()}")
        prev = (step - 1).clamp_min(0)
        return MeshState(
            rest=self.mesh_pos[traj, 0],
            pos=self.mesh_pos[traj, step],
            prev=self.mesh_pos[traj, prev],
            collider=self.collider_pos[traj, step],
            collider_next=self.collider_pos[traj, step + 1],
            nu=self.nu[traj],
            prescribed=None if self.prescribed is None else self.prescribed[traj],
        )
