"""Meta-learning tasks and batches (SPEC §2).

A *task* is a trajectory seen from an anchor frame ``t0``: the anchor graph (mesh at ``t0``, rest mesh for
mesh-space edge features, kinematic object and its velocity) plus ``C`` context frames from the anchor's
future, given as mesh states or as point clouds. Time is measured in trajectory time
``t = (step - t0) / T`` (``T`` = recorded steps), so a whole trajectory spans ``t ∈ [0, 1]``.

* Training: for every training trajectory, auxiliary tasks with anchors ``t0 = 0..29`` (task id
  ``traj * num_anchors + t0``). Each batch draws one ``C ~ U{1..29}``; the batch size is
  ``floor(batch_cost / (0.8 + 0.2·C))`` (paper appendix). Context sets are resampled every epoch by default;
  ``resample=False`` draws one fixed permutation of each task's future once (as the reference code did) and
  uses its first ``C`` steps.
* Test: anchor 0, ``C ∈ {1, 5, 10, 20, 30}``, context drawn with a seed per (trajectory, C).

If a drawn ``C`` exceeds the future of some task in the batch (late anchors in short trajectories), the
batch uses the smallest future length of its tasks instead; the batch size still follows the drawn ``C``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from ltsgns_pyro.data.hdf5 import TrajectoryFile
from ltsgns_pyro.data.pointcloud import sample_point_cloud
from ltsgns_pyro.scenes.trajectory import Trajectory

TEST_CONTEXT_SIZES = (1, 5, 10, 20, 30)


class GraphFactory(Protocol):
    """Builds anchor graphs; supplied by the graph layer (``ltsgns_pyro.graph.AnchorGraphBuilder``), so this
    data layer never imports the layer above it (SPEC §0)."""

    def __call__(self, traj: Trajectory, anchor: int, dtype: torch.dtype) -> Any: ...

    def batch(self, graphs: Sequence[Any]) -> Any: ...


def batch_size_for(context_size: int, batch_cost: float) -> int:
    """``floor(batch_cost / (0.8 + 0.2·C))``, at least 1 (paper appendix, SPEC §2)."""
    return max(1, int(np.floor(batch_cost / (0.8 + 0.2 * context_size) + 1e-9)))


@dataclass
class TaskBatch:
    """A batch of B tasks with one context size C (mesh nodes N, dimension D).

    Attributes:
        graph: batched anchor graphs (``ltsgns_pyro.graph.Graph``).
        anchor_pos: ``[B, N, D]`` mesh positions at the anchor (ProDMP initial state).
        anchor_steps: ``[B]`` anchor frames ``t0``.
        context_steps: ``[B, C]`` absolute frame indices of the context.
        context_times: ``[B, C]`` trajectory times ``(step - t0) / T``.
        context_pos: ``[B, C, N, D]`` context mesh states, or None for point-cloud context.
        point_clouds: ``[B, C, P, D]`` padded point clouds, or None; ``point_mask`` ``[B, C, P]`` marks real points.
        task_ids: ``[B]`` ids into the table of per-task posteriors.
        traj_index: ``[B]`` trajectory index in the file.
        target_pos: ``[B, Q, N, D]`` ground truth at ``target_steps`` (evaluation), or None.
        target_steps: ``[Q]`` absolute frames of ``target_pos`` (shared across the batch).
        num_steps: T, the recorded steps of the trajectories.
        faces: ``[F, 3]`` mesh triangles (shared by all tasks: same mesh topology per task family).
    """

    graph: Any
    anchor_pos: torch.Tensor
    anchor_steps: torch.Tensor
    context_steps: torch.Tensor
    context_times: torch.Tensor
    context_pos: torch.Tensor | None
    point_clouds: torch.Tensor | None
    point_mask: torch.Tensor | None
    task_ids: torch.Tensor
    traj_index: torch.Tensor
    target_pos: torch.Tensor | None
    target_steps: torch.Tensor | None
    num_steps: int
    faces: np.ndarray

    @property
    def num_tasks(self) -> int:
        return int(self.anchor_pos.shape[0])

    @property
    def context_size(self) -> int:
        return int(self.context_times.shape[1])

    def times_of(self, steps: torch.Tensor) -> torch.Tensor:
        """Trajectory times ``[B, Q]`` of absolute frames ``steps`` (``[Q]`` or ``[B, Q]``) for every task."""
        steps = steps.to(self.anchor_pos.dtype)
        return (steps - self.anchor_steps.unsqueeze(-1).to(steps.dtype)) / self.num_steps

    def to(self, device: torch.device | str) -> TaskBatch:
        mv = lambda x: None if x is None else x.to(device)  # noqa: E731
        return TaskBatch(
            self.graph.to(device),
            mv(self.anchor_pos),
            mv(self.anchor_steps),
            mv(self.context_steps),
            mv(self.context_times),
            mv(self.context_pos),
            mv(self.point_clouds),
            mv(self.point_mask),
            mv(self.task_ids),
            mv(self.traj_index),
            mv(self.target_pos),
            mv(self.target_steps),
            self.num_steps,
            self.faces,
        )


class TaskSet:
    """The trajectories of one split, turned into tasks and batches (graphs built lazily and cached).

    Args:
        source: a :class:`TrajectoryFile` (normalised) or a list of normalised trajectories.
        graphs: the anchor-graph factory (``AnchorGraphBuilder.for_task(...)``).
        context: ``"mesh"`` or ``"pointcloud"``.
        num_anchors: anchors per trajectory for training tasks (30 in the paper).
        point_noise: noise std of point-cloud context; ``num_points`` points per cloud (default 600 / 850).
        dtype: float dtype of the tensors.
    """

    def __init__(
        self,
        source: TrajectoryFile | Sequence[Trajectory],
        graphs: GraphFactory,
        context: str = "mesh",
        num_anchors: int = 30,
        point_noise: float = 0.0,
        num_points: int | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        self.trajectories = list(source)
        if not self.trajectories:
            raise ValueError("TaskSet: the source holds no trajectories")
        if context not in ("mesh", "pointcloud"):
            raise ValueError(f"TaskSet.context: expected 'mesh' or 'pointcloud', got {context!r}")
        first = self.trajectories[0]
        for i, tr in enumerate(self.trajectories):
            if tr.mesh_pos.shape != first.mesh_pos.shape or tr.collider_pos.shape != first.collider_pos.shape:
                raise ValueError(
                    f"TaskSet: trajectory {i} has mesh {tr.mesh_pos.shape}/collider {tr.collider_pos.shape}, "
                    f"trajectory 0 has {first.mesh_pos.shape}/{first.collider_pos.shape}: one task family needs one "
                    "mesh size and length"
                )
            if not np.isfinite(tr.mesh_pos).all():
                raise ValueError(f"TaskSet: trajectory {i} has NaN or Inf positions")
        self.task = first.task
        self.graphs = graphs
        self.context = context
        self.num_steps = first.num_steps
        self.num_anchors = min(num_anchors, self.num_steps)
        self.point_noise = point_noise
        self.num_points = num_points
        self.dtype = dtype
        self.faces = first.faces
        self._graphs: dict[tuple[int, int], Any] = {}
        self._pos = [torch.as_tensor(tr.mesh_pos, dtype=dtype) for tr in self.trajectories]

    def __len__(self) -> int:
        return len(self.trajectories)

    @property
    def num_train_tasks(self) -> int:
        return len(self) * self.num_anchors

    def graph(self, traj: int, anchor: int) -> Any:
        """The anchor graph of trajectory ``traj`` at frame ``anchor`` (cached)."""
        key = (traj, anchor)
        if key not in self._graphs:
            self._graphs[key] = self.graphs(self.trajectories[traj], anchor, self.dtype)
        return self._graphs[key]

    def _clouds(self, traj: int, steps: np.ndarray, seed: int) -> torch.Tensor:
        tr = self.trajectories[traj]
        out = []
        for j, s in enumerate(steps):
            kw = {}
            if tr.dim == 2 and tr.collider_pos.shape[1] > 1:
                c = tr.collider_pos[s]
                kw = dict(collider_center=c[0], collider_radius=float(np.linalg.norm(c - c[0], axis=1).max()))
            out.append(
                sample_point_cloud(
                    tr.mesh_pos[s],
                    tr.faces,
                    num_points=self.num_points,
                    noise_std=self.point_noise,
                    seed=int(seed) * 1000 + j,
                    **kw,
                )
            )
        return torch.as_tensor(np.stack(out), dtype=self.dtype)

    def make_batch(
        self,
        traj_index: Sequence[int],
        anchors: Sequence[int],
        context_steps: np.ndarray,
        task_ids: Sequence[int] | None = None,
        target_steps: Sequence[int] | None = None,
        cloud_seed: int = 0,
    ) -> TaskBatch:
        """Assemble a batch from explicit trajectory indices, anchors and ``[B, C]`` context frames."""
        traj_index = [int(i) for i in traj_index]
        anchors = [int(a) for a in anchors]
        ctx = np.asarray(context_steps, dtype=np.int64).reshape(len(traj_index), -1)
        for b, (i, a) in enumerate(zip(traj_index, anchors, strict=True)):
            if not 0 <= i < len(self):
                raise ValueError(f"make_batch: trajectory index {i} outside [0, {len(self)})")
            if not 0 <= a <= self.num_steps:
                raise ValueError(f"make_batch: anchor {a} outside the trajectory [0, {self.num_steps}]")
            if ctx.shape[1] and (ctx[b].min() <= a or ctx[b].max() > self.num_steps):
                raise ValueError(
                    f"make_batch: context frames {ctx[b].tolist()} of task {b} must lie in the anchor's future "
                    f"({a}, {self.num_steps}]"
                )
            if len(np.unique(ctx[b])) != ctx.shape[1]:
                raise ValueError(f"make_batch: context frames of task {b} repeat: {ctx[b].tolist()}")
        ti = torch.as_tensor(traj_index)
        a_t = torch.as_tensor(anchors)
        c_t = torch.as_tensor(ctx)
        pos = torch.stack([self._pos[i] for i in traj_index])  # [B, T+1, N, D]
        anchor_pos = pos[torch.arange(len(ti)), a_t]
        context_pos = pos[torch.arange(len(ti)).unsqueeze(1), c_t] if self.context == "mesh" else None
        clouds = mask = None
        if self.context == "pointcloud":
            clouds = torch.stack([self._clouds(i, ctx[b], cloud_seed * 100003 + i) for b, i in enumerate(traj_index)])
            mask = torch.ones(clouds.shape[:3], dtype=torch.bool)
        target_pos = tgt = None
        if target_steps is not None:
            tgt = torch.as_tensor(list(target_steps), dtype=torch.long)
            target_pos = pos[:, tgt]
        return TaskBatch(
            graph=self.graphs.batch([self.graph(i, a) for i, a in zip(traj_index, anchors, strict=True)]),
            anchor_pos=anchor_pos,
            anchor_steps=a_t,
            context_steps=c_t,
            context_times=(c_t - a_t.unsqueeze(1)).to(self.dtype) / self.num_steps,
            context_pos=context_pos,
            point_clouds=clouds,
            point_mask=mask,
            task_ids=torch.as_tensor(list(task_ids) if task_ids is not None else traj_index, dtype=torch.long),
            traj_index=ti,
            target_pos=target_pos,
            target_steps=tgt,
            num_steps=self.num_steps,
            faces=self.faces,
        )

    # ---- training tasks -------------------------------------------------------------------------------
    def train_batches(
        self,
        epoch: int,
        batch_cost: float = 60.0,
        context_range: tuple[int, int] = (1, 29),
        resample: bool = True,
        seed: int = 0,
    ) -> Iterator[TaskBatch]:
        """One epoch over all auxiliary tasks in shuffled order (SPEC §2); deterministic in (seed, epoch)."""
        lo, hi = context_range
        if not 1 <= lo <= hi:
            raise ValueError(f"context_range: expected 1 <= lo <= hi, got {context_range}")
        rng = np.random.default_rng([seed, epoch])
        order = rng.permutation(self.num_train_tasks)
        pos = 0
        while pos < len(order):
            c = int(rng.integers(lo, hi + 1))
            bs = batch_size_for(c, batch_cost)
            ids = order[pos : pos + bs]
            pos += bs
            trajs, anchors = ids // self.num_anchors, ids % self.num_anchors
            c_eff = int(min(c, (self.num_steps - anchors).min()))
            ctx = np.stack(
                [
                    self._context_for(int(t), int(a), c_eff, rng if resample else None, seed)
                    for t, a in zip(trajs, anchors, strict=True)
                ]
            )
            yield self.make_batch(trajs, anchors, ctx, task_ids=ids, cloud_seed=seed * 7919 + epoch)

    def _context_for(self, traj: int, anchor: int, c: int, rng: np.random.Generator | None, seed: int) -> np.ndarray:
        future = np.arange(anchor + 1, self.num_steps + 1)
        if rng is None:  # fixed once per task: one permutation of the future, first C entries
            rng_fixed = np.random.default_rng([seed, traj, anchor, 1])
            return np.sort(rng_fixed.permutation(future)[:c])
        return np.sort(rng.choice(future, size=c, replace=False))

    # ---- test tasks -----------------------------------------------------------------------------------
    def test_batches(self, context_size: int, batch_size: int = 16, seed: int = 0) -> Iterator[TaskBatch]:
        """Anchor-0 tasks with ``context_size`` context frames and the full ground truth as targets."""
        if not 0 <= context_size <= self.num_steps:
            raise ValueError(f"context_size: must lie in [0, {self.num_steps}], got {context_size}")
        steps = list(range(self.num_steps + 1))
        for start in range(0, len(self), batch_size):
            idx = list(range(start, min(start + batch_size, len(self))))
            ctx = np.stack(
                [
                    np.sort(
                        np.random.default_rng([seed, i, context_size]).choice(
                            np.arange(1, self.num_steps + 1), size=context_size, replace=False
                        )
                    )
                    for i in idx
                ]
            )
            yield self.make_batch(idx, [0] * len(idx), ctx, target_steps=steps, cloud_seed=seed)
