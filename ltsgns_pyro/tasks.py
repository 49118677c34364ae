"""Meta-learning tasks and batches, typed with the graphs they carry (docs/spec.md §0, §2).

A *task* is a trajectory seen from an anchor frame ``t0``: the anchor graph (mesh at ``t0``, rest mesh for
mesh-space edge features, kinematic object and its velocity) plus ``C`` context frames from the anchor's
future, given as mesh states or as point clouds. Time is measured in trajectory time
``t = (step - t0) / T`` (``T`` = recorded steps), so a whole trajectory spans ``t ∈ [0, 1]``.

**Task ids.** Each task has an id in one of two separate id spaces, and a batch says which
(``TaskBatch.id_space``) and how large it is (``TaskBatch.num_tasks_total``, the size of the model's
``pyro.plate("tasks", size=num_tasks_total, subsample=task_ids)``):

* ``"train"``: auxiliary training tasks, id ``traj * num_anchors + t0`` in ``[0, TaskSet.num_train_tasks)``.
* ``"test"``: anchor-0 evaluation tasks, id ``traj`` in ``[0, TaskSet.num_test_tasks) = [0, len(TaskSet))``.

A guide table for all training tasks has ``num_train_tasks`` rows; test tasks get their own table of
``num_test_tasks`` rows. A guide whose table does not match the batch's plate size raises.

* Training: for every training trajectory, auxiliary tasks with anchors ``t0 = 0..29``. Each batch draws
  one ``C ~ U{1..29}``; the batch size is ``floor(batch_cost / (0.8 + 0.2·C))`` (paper appendix). Context sets
  are resampled every epoch by default; ``resample=False`` draws one fixed permutation of each task's future
  once (as the reference code did) and uses its first ``C`` steps.
* Test: anchor 0, ``C ∈ {1, 5, 10, 20, 30}``, context drawn with a seed per (trajectory, C).

If a drawn ``C`` exceeds the future of some task in the batch (late anchors in short trajectories), the
batch uses the smallest future length of its tasks instead; the batch size still follows the drawn ``C``.

**Prescribed nodes** (the boundary condition). ``TaskBatch.prescribed`` ``[B, N]`` marks the mesh nodes whose
path the simulator prescribes (``Trajectory.prescribed_mask``: the plate's fixed bottom row, the tissue's
clamped base row and gripped patch); for a batch with ``target_steps``, ``TaskBatch.prescribed_pos``
``[B, Q, N, D]`` holds their recorded positions at those steps and **0 at every other node**, so it carries
the known input of the simulation, never the unknown being predicted (that is ``target_pos``, the evaluation
truth). :func:`apply_prescribed` is the one place where a prediction takes the recorded path at prescribed
nodes; every evaluated method goes through it (MGN rollouts follow the same path step by step).

Seeds: every draw derives its seed with :func:`ltsgns_pyro.seeding.stream_seed` from the user's ``seed``, a
named :class:`~ltsgns_pyro.seeding.Stream` and the draw's keys (epoch, trajectory, anchor, frame, C).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields, replace
from typing import Literal

import numpy as np
import torch

from ltsgns_pyro.data.hdf5 import TrajectoryFile
from ltsgns_pyro.data.pointcloud import boundary_edges, sample_point_cloud
from ltsgns_pyro.families import TaskFamily, family
from ltsgns_pyro.graph import AnchorGraphBuilder, Graph, batch_graphs, split_graphs
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.seeding import Stream, stream_seed

TEST_CONTEXT_SIZES = (1, 5, 10, 20, 30)
ID_SPACES = ("train", "test")



TOPOLOGY_FIELDS = ("faces", "edges", "collider_faces", "prescribed")


def share_topology(tr: Trajectory, ref: Trajectory) -> Trajectory:
    """``tr`` with its topology arrays (faces, edges, collider faces, prescribed mask) replaced by ``ref``'s
    where they are equal: one copy per task set, and the batched graph builder recognises a shared mesh by
    identity (:meth:`AnchorGraphBuilder.batch_at`)."""
    same = {}
    for name in TOPOLOGY_FIELDS:
        a, b = getattr(tr, name), getattr(ref, name)
        if a is not b and a is not None and b is not None and a.dtype == b.dtype and np.array_equal(a, b):
            same[name] = b
    return replace(tr, **same) if same else tr


def apply_prescribed(pred: torch.Tensor, batch: TaskBatch) -> torch.Tensor:
    """``pred [..., B, Q, N, D]`` at ``batch.target_steps`` with the prescribed nodes on their recorded path.

    The one place where a prediction gets the boundary condition (module docstring): every node with
    ``batch.prescribed`` takes ``batch.prescribed_pos`` (bit for bit), every other node keeps ``pred``'s value.
    Leading dimensions (samples) broadcast. A batch without prescribed nodes returns ``pred`` itself; one with
    prescribed nodes but no ``prescribed_pos`` (no ``target_steps``) raises.
    """
    m, p = batch.prescribed, batch.prescribed_pos
    if m is None or (p is None and not bool(m.any())):
        return pred
    if p is None:
        raise ValueError("apply_prescribed: the batch has prescribed nodes but no prescribed_pos; build it with "
                         "target_steps (the frames of the prediction)")
    if pred.dim() < 4 or tuple(pred.shape[-4:]) != tuple(p.shape):
        raise ValueError(f"apply_prescribed: prediction {tuple(pred.shape)} is not [..., B, Q, N, D] = "
                         f"[..., {', '.join(map(str, p.shape))}] at the batch's target_steps")
    return torch.where(m.to(pred.device)[:, None, :, None], p.to(device=pred.device, dtype=pred.dtype), pred)


def batch_size_for(context_size: int, batch_cost: float) -> int:
    """``floor(batch_cost / (0.8 + 0.2·C))``, at least 1 (paper appendix, docs/spec.md §2)."""
    return max(1, int(np.floor(batch_cost / (0.8 + 0.2 * context_size) + 1e-9)))


@dataclass(frozen=True)
class TaskBatch:
    """A batch of B tasks with one context size C (mesh nodes N, dimension D); validates itself on creation.

    Attributes:
        graph: batched anchor graphs.
        anchor_pos: ``[B, N, D]`` mesh positions at the anchor (ProDMP initial state).
        anchor_steps: ``[B]`` anchor frames ``t0``.
        context_steps: ``[B, C]`` absolute frame indices of the context.
        context_times: ``[B, C]`` trajectory times ``(step - t0) / T``.
        context_pos: ``[B, C, N, D]`` context mesh states, or None for point-cloud context.
        point_clouds: ``[B, C, P, D]`` padded point clouds, or None; ``point_mask`` ``[B, C, P]`` marks real points.
        task_ids: ``[B]`` distinct ids in ``[0, num_tasks_total)`` of the id space ``id_space`` (module docstring):
            the subsample of the model's task plate and the rows of a guide's table.
        num_tasks_total: size of the id space (the task plate's ``size``).
        id_space: ``"train"`` or ``"test"``.
        traj_index: ``[B]`` trajectory index in the task set.
        target_pos: ``[B, Q, N, D]`` ground truth at ``target_steps`` (evaluation), or None.
        target_steps: ``[Q]`` absolute frames of ``target_pos`` (shared across the batch).
        num_steps: T, the recorded steps of the trajectories.
        faces: ``[F, 3]`` mesh triangles (shared by all tasks: same mesh topology per task family).
        surface_nodes: ``[Ns]`` mesh nodes compared with point clouds (the family's ``surface``), computed once.
        family: the task family's name (``ltsgns_pyro.families``).
        prescribed: ``[B, N]`` bool, the prescribed (boundary-condition) mesh nodes of each task, or None.
        prescribed_pos: ``[B, Q, N, D]`` recorded positions of the prescribed nodes at ``target_steps`` and 0 at
            the other nodes (no ground truth of the predicted nodes), or None without ``target_steps``.
    """

    graph: Graph
    anchor_pos: torch.Tensor
    anchor_steps: torch.Tensor
    context_steps: torch.Tensor
    context_times: torch.Tensor
    context_pos: torch.Tensor | None
    point_clouds: torch.Tensor | None
    point_mask: torch.Tensor | None
    task_ids: torch.Tensor
    num_tasks_total: int
    id_space: Literal["train", "test"]
    traj_index: torch.Tensor
    target_pos: torch.Tensor | None
    target_steps: torch.Tensor | None
    num_steps: int
    faces: np.ndarray
    surface_nodes: torch.Tensor
    family: str
    prescribed: torch.Tensor | None = None
    prescribed_pos: torch.Tensor | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def num_tasks(self) -> int:
        return int(self.anchor_pos.shape[0])

    @property
    def context_size(self) -> int:
        return int(self.context_times.shape[1])

    @property
    def dim(self) -> int:
        return int(self.anchor_pos.shape[-1])

    @property
    def dtype(self) -> torch.dtype:
        return self.anchor_pos.dtype

    def validate(self) -> None:
        """Clear errors, naming the field, for inconsistent batches (shapes, NaN, times, task ids)."""
        B = self.anchor_pos.shape[0]
        if self.anchor_pos.ndim != 3:
            raise ValueError(f"TaskBatch.anchor_pos: expected [B, N, D], got {tuple(self.anchor_pos.shape)}")
        n = self.graph.num_mesh_nodes
        if self.graph.num_graphs != B or (n != self.anchor_pos.shape[1]).any():
            raise ValueError(
                f"TaskBatch.anchor_pos: {tuple(self.anchor_pos.shape)} does not match the graphs' mesh node "
                f"counts {n.tolist()}"
            )
        if not torch.isfinite(self.anchor_pos).all():
            raise ValueError("TaskBatch.anchor_pos: contains NaN or Inf")
        for name in ("anchor_steps", "task_ids", "traj_index"):
            if tuple(getattr(self, name).shape) != (B,):
                raise ValueError(f"TaskBatch.{name}: expected shape [{B}], got {tuple(getattr(self, name).shape)}")
        C = self.context_times.shape[-1]
        if self.context_times.shape != (B, C) or self.context_steps.shape != (B, C):
            raise ValueError(
                f"TaskBatch.context_times/context_steps: expected [{B}, C], got {tuple(self.context_times.shape)} "
                f"and {tuple(self.context_steps.shape)}"
            )
        t = self.context_times
        if t.numel() and (t.min() <= 0 or t.max() > 1 + 1e-6):
            raise ValueError(
                f"TaskBatch.context_times: must lie in (0, 1] (the anchor's future), got [{t.min():.3g}, {t.max():.3g}]"
            )
        if self.context_pos is not None:
            if tuple(self.context_pos.shape) != (B, C, *self.anchor_pos.shape[1:]):
                raise ValueError(f"TaskBatch.context_pos: expected [B, C, N, D], got {tuple(self.context_pos.shape)}")
            if not torch.isfinite(self.context_pos).all():
                raise ValueError("TaskBatch.context_pos: contains NaN or Inf")
        if (self.point_clouds is None) != (self.point_mask is None):
            raise ValueError("TaskBatch.point_clouds and point_mask: give both or neither")
        if self.point_clouds is not None and not torch.isfinite(self.point_clouds).all():
            raise ValueError("TaskBatch.point_clouds: contains NaN or Inf")
        self._validate_prescribed()
        if self.id_space not in ID_SPACES:
            raise ValueError(f"TaskBatch.id_space: expected one of {ID_SPACES}, got {self.id_space!r}")
        ids = self.task_ids
        if ids.dtype != torch.long or (B and (ids.min() < 0 or ids.max() >= self.num_tasks_total)):
            raise ValueError(
                f"TaskBatch.task_ids: must be int64 ids in [0, num_tasks_total={self.num_tasks_total}) of the "
                f"{self.id_space!r} id space"
            )
        if ids.unique().numel() != B:
            raise ValueError("TaskBatch.task_ids: ids repeat within the batch (a task plate subsample is distinct)")

    def _validate_prescribed(self) -> None:
        B, N = self.anchor_pos.shape[:2]
        m, p = self.prescribed, self.prescribed_pos
        if m is not None and (m.dtype != torch.bool or tuple(m.shape) != (B, N)):
            raise ValueError(f"TaskBatch.prescribed: expected a bool mask [{B}, {N}], got {m.dtype} {tuple(m.shape)}")
        if p is None:
            return
        if self.target_steps is None:
            raise ValueError("TaskBatch.prescribed_pos: given without target_steps (its frames); drop both together")
        q = len(self.target_steps)
        if m is None or tuple(p.shape) != (B, q, N, self.dim):
            raise ValueError(
                f"TaskBatch.prescribed_pos: expected [B, Q, N, D] = [{B}, {q}, {N}, {self.dim}] at target_steps "
                f"with the mask prescribed, got {tuple(p.shape)} (prescribed {'given' if m is not None else 'None'})"
            )
        if not torch.isfinite(p).all():
            raise ValueError("TaskBatch.prescribed_pos: contains NaN or Inf")
        if (p[~m.unsqueeze(1).expand(p.shape[:3])] != 0).any():
            raise ValueError("TaskBatch.prescribed_pos: must be 0 at nodes that are not prescribed")

    def without_truth(self) -> TaskBatch:
        """This batch without the evaluation truth ``target_pos`` (what a predictor is given, docs/spec.md §7); the
        boundary condition ``prescribed`` / ``prescribed_pos`` and ``target_steps`` stay."""
        return replace(self, target_pos=None)

    def check_compatible(self, dim: int, dtype: torch.dtype) -> None:
        """Raise ``ValueError`` if this batch does not fit a model of dimension ``dim`` and parameter ``dtype``."""
        if self.dim != dim:
            raise ValueError(f"TaskBatch: positions have D={self.dim}, the model D={dim}")
        if self.dtype != dtype:
            raise ValueError(
                f"TaskBatch: the batch is {self.dtype} but the model's parameters are {dtype}; build the TaskSet "
                f"with dtype={dtype} or convert the batch with batch.to(dtype={dtype})"
            )

    def times_of(self, steps: torch.Tensor) -> torch.Tensor:
        """Trajectory times ``[B, Q]`` of absolute frames ``steps`` (``[Q]`` or ``[B, Q]``) for every task."""
        steps = steps.to(self.anchor_pos.dtype)
        return (steps - self.anchor_steps.unsqueeze(-1).to(steps.dtype)) / self.num_steps

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> TaskBatch:
        """Move tensors to ``device``; float tensors (positions, times, graph features) optionally to ``dtype``."""
        changes = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                changes[f.name] = v.to(device=device, dtype=dtype if v.is_floating_point() else None)
        changes["graph"] = self.graph.to(device, dtype)
        return replace(self, **changes)


class TaskSet:
    """The trajectories of one split, turned into tasks and batches (graphs built lazily and cached).

    Args:
        source: a :class:`TrajectoryFile` (normalised) or a list of normalised trajectories (one family).
        graphs: the anchor-graph builder (default: the family's, ``AnchorGraphBuilder.for_task(family)``).
        context: ``"mesh"`` or ``"pointcloud"``.
        num_anchors: anchors per trajectory for training tasks (30 in the paper).
        point_noise: noise std of point-cloud context; ``num_points`` points per cloud (default: the
            family's ``points_per_cloud``, 600 plate / 850 tissue).
        dtype: float dtype of the tensors.
    """

    def __init__(
        self,
        source: TrajectoryFile | Sequence[Trajectory],
        graphs: AnchorGraphBuilder | None = None,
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
        self.context = context
        first = self.trajectories[0]
        for i, tr in enumerate(self.trajectories):
            if tr.mesh_pos.shape != first.mesh_pos.shape or tr.collider_pos.shape != first.collider_pos.shape:
                raise ValueError(
                    f"TaskSet: trajectory {i} has mesh {tr.mesh_pos.shape}/collider {tr.collider_pos.shape}, "
                    f"trajectory 0 has {first.mesh_pos.shape}/{first.collider_pos.shape}: one task family needs one "
                    "mesh size and length"
                )
            if tr.task != first.task:
                raise ValueError(f"TaskSet: trajectory {i} is a {tr.task!r} trajectory, trajectory 0 {first.task!r}")
            if not np.isfinite(tr.mesh_pos).all():
                raise ValueError(f"TaskSet: trajectory {i} has NaN or Inf positions")
        self.trajectories = [share_topology(tr, first) for tr in self.trajectories]
        self._configure(first, graphs, num_anchors, point_noise, num_points, dtype)
        self._graphs: dict[tuple[int, int], Graph] = {}

    def _configure(
        self,
        first: Trajectory,
        graphs: AnchorGraphBuilder | None,
        num_anchors: int,
        point_noise: float,
        num_points: int | None,
        dtype: torch.dtype,
    ) -> None:
        """The settings shared by all trajectories, taken from the first (also used by ``LazyTaskSet``)."""
        self.task = first.task
        self.family: TaskFamily = family(first.task)
        self.graphs = graphs if graphs is not None else AnchorGraphBuilder.for_task(self.task)
        if self.graphs.spec.dim != first.dim:
            raise ValueError(f"TaskSet.graphs: the builder's spec is {self.graphs.spec.dim}D, the data {first.dim}D")
        self.num_steps = first.num_steps
        self.num_anchors = min(num_anchors, self.num_steps)
        self.point_noise = point_noise
        self.num_points = self.family.points_per_cloud if num_points is None else int(num_points)
        self.dtype = dtype
        self.faces = first.faces
        if self.family.surface == "outline":
            self.surface_nodes = torch.as_tensor(boundary_edges(self.faces).ravel()).unique()
        else:
            self.surface_nodes = torch.arange(first.mesh_pos.shape[1])

    def _trajectory(self, traj: int) -> Trajectory:
        """Trajectory ``traj`` (normalised); ``LazyTaskSet`` reads it on demand."""
        return self.trajectories[traj]

    def _positions(self, traj: int) -> torch.Tensor:
        """``[T+1, N, D]`` mesh positions of trajectory ``traj`` as a tensor of ``dtype`` (made on each call)."""
        return torch.as_tensor(self._trajectory(traj).mesh_pos, dtype=self.dtype)

    def __len__(self) -> int:
        return len(self.trajectories)

    @property
    def num_train_tasks(self) -> int:
        """Size of the ``"train"`` id space: ``len(self) * num_anchors``."""
        return len(self) * self.num_anchors

    @property
    def num_test_tasks(self) -> int:
        """Size of the ``"test"`` id space: one anchor-0 task per trajectory."""
        return len(self)

    def num_tasks_in(self, id_space: str) -> int:
        """Size of the id space ``"train"`` or ``"test"`` (rows a guide table for it needs)."""
        if id_space not in ID_SPACES:
            raise ValueError(f"id_space: expected one of {ID_SPACES}, got {id_space!r}")
        return self.num_train_tasks if id_space == "train" else self.num_test_tasks

    def task_ids(self, traj_index: Sequence[int], anchors: Sequence[int], id_space: str) -> torch.Tensor:
        """Ids of tasks ``(traj, anchor)``: ``traj * num_anchors + anchor`` (train) or ``traj`` (test, anchor 0)."""
        t, a = torch.as_tensor(list(traj_index), dtype=torch.long), torch.as_tensor(list(anchors), dtype=torch.long)
        if id_space == "train":
            if len(a) and (a.min() < 0 or a.max() >= self.num_anchors):
                raise ValueError(f"task_ids: training anchors must lie in [0, {self.num_anchors}), got {a.tolist()}")
            return t * self.num_anchors + a
        if id_space == "test":
            if (a != 0).any():
                raise ValueError(f"task_ids: test tasks are anchored at frame 0, got anchors {a.tolist()}")
            return t
        raise ValueError(f"id_space: expected one of {ID_SPACES}, got {id_space!r}")

    def graph(self, traj: int, anchor: int) -> Graph:
        """The anchor graph of trajectory ``traj`` at frame ``anchor`` (cached)."""
        key = (traj, anchor)
        if key not in self._graphs:
            self._graphs[key] = self.graphs(self._trajectory(traj), anchor, self.dtype)
        return self._graphs[key]

    def _gather_frames(
        self, traj_index: Sequence[int], sels: Sequence[Sequence]
    ) -> tuple[list[np.ndarray], list[Trajectory] | None, np.ndarray]:
        """For each selection (one frame index or index array per task), the tasks' normalised float64 mesh
        frames stacked ``[B, ...]``; the trajectories read for it (None where none were read); and the
        tasks' prescribed-node masks ``[B, N]`` bool."""
        trajs = [self._trajectory(i) for i in traj_index]
        frames = [np.stack([tr.mesh_pos[k] for tr, k in zip(trajs, sel, strict=True)]) for sel in sels]
        return frames, trajs, np.stack([tr.prescribed_mask for tr in trajs])

    def _batch_graph(
        self, traj_index: Sequence[int], anchors: Sequence[int], trajs: Sequence[Trajectory] | None = None
    ) -> Graph:
        """The batch's anchor graphs, equal bit for bit to ``batch_graphs([self.graph(i, a) ...])``.

        Cached graphs are concatenated; the missing ones are built together in one vectorised pass
        (:meth:`AnchorGraphBuilder.batch_at`, about 4x cheaper than building them one by one) and, where this
        task set keeps graphs (:meth:`_store_graphs`), split and cached. A batch never shares memory with the
        cache.
        """
        if not isinstance(self.graphs, AnchorGraphBuilder):
            return batch_graphs([self.graph(i, a) for i, a in zip(traj_index, anchors, strict=True)])
        keys = list(zip(traj_index, anchors, strict=True))
        got = [self._cached_graph(k) for k in keys]
        miss = [b for b, g in enumerate(got) if g is None]
        if not miss:
            return batch_graphs(got)
        tr = [trajs[b] if trajs is not None else self._trajectory(traj_index[b]) for b in miss]
        built = self.graphs.batch_at(tr, [anchors[b] for b in miss], self.dtype)
        pieces = self._store_graphs([keys[b] for b in miss], built)
        if len(miss) == len(keys):
            return built
        if pieces is None:
            pieces = split_graphs(built, copy=False)
        for b, g in zip(miss, pieces, strict=True):
            got[b] = g
        return batch_graphs(got)

    def _cached_graph(self, key: tuple[int, int]) -> Graph | None:
        """The cached anchor graph of ``key = (traj, anchor)``, or None."""
        return self._graphs.get(key)

    def _store_graphs(self, keys: Sequence[tuple[int, int]], built: Graph) -> list[Graph] | None:
        """Cache the graphs of ``built`` (one per key; the eager set keeps every graph): the cached pieces."""
        pieces = split_graphs(built, copy=False)  # views into one copy: the returned batch stays separate
        self._graphs.update(zip(keys, pieces, strict=True))
        return pieces

    def _check_tasks(self, traj_index: np.ndarray, anchors: np.ndarray, ctx: np.ndarray) -> None:
        """``make_batch``'s argument checks, vectorised; the error names the first offending task."""
        if len(anchors) != len(traj_index):
            raise ValueError(f"make_batch: {len(traj_index)} trajectory indices but {len(anchors)} anchors")
        bad = np.flatnonzero((traj_index < 0) | (traj_index >= len(self)))
        if bad.size:
            raise ValueError(f"make_batch: trajectory index {traj_index[bad[0]]} outside [0, {len(self)})")
        bad = np.flatnonzero((anchors < 0) | (anchors > self.num_steps))
        if bad.size:
            raise ValueError(f"make_batch: anchor {anchors[bad[0]]} outside the trajectory [0, {self.num_steps}]")
        if not ctx.shape[1]:
            return
        bad = np.flatnonzero((ctx.min(1) <= anchors) | (ctx.max(1) > self.num_steps))
        if bad.size:
            b = bad[0]
            raise ValueError(
                f"make_batch: context frames {ctx[b].tolist()} of task {b} must lie in the anchor's future "
                f"({anchors[b]}, {self.num_steps}]"
            )
        bad = np.flatnonzero((np.diff(np.sort(ctx, axis=1), axis=1) == 0).any(1))
        if bad.size:
            raise ValueError(f"make_batch: context frames of task {bad[0]} repeat: {ctx[bad[0]].tolist()}")

    def _clouds(self, traj: int, steps: np.ndarray, seed: int, epoch: int) -> torch.Tensor:
        tr = self._trajectory(traj)
        out = []
        for s in steps:
            kw = {}
            if self.family.collider_occludes:
                c = tr.collider_pos[s]
                kw = dict(collider_center=c[0], collider_radius=float(np.linalg.norm(c - c[0], axis=1).max()))
            out.append(
                sample_point_cloud(
                    tr.mesh_pos[s],
                    tr.faces,
                    num_points=self.num_points,
                    noise_std=self.point_noise,
                    seed=stream_seed(seed, Stream.CLOUD, epoch, traj, int(s)),
                    **kw,
                )
            )
        return torch.as_tensor(np.stack(out), dtype=self.dtype)

    def make_batch(
        self,
        traj_index: Sequence[int],
        anchors: Sequence[int],
        context_steps: np.ndarray,
        id_space: str = "test",
        target_steps: Sequence[int] | None = None,
        seed: int = 0,
        epoch: int = -1,
    ) -> TaskBatch:
        """Assemble a batch from explicit trajectory indices, anchors and ``[B, C]`` context frames.

        Task ids follow ``id_space`` (:meth:`task_ids`); point clouds are seeded by ``(seed, epoch, traj, frame)``
        (``epoch=-1`` for test tasks).
        """
        traj_index = [int(i) for i in traj_index]
        anchors = [int(a) for a in anchors]
        ctx = np.asarray(context_steps, dtype=np.int64).reshape(len(traj_index), -1)
        self._check_tasks(np.asarray(traj_index, dtype=np.int64), np.asarray(anchors, dtype=np.int64), ctx)
        ids = self.task_ids(traj_index, anchors, id_space)
        ti = torch.as_tensor(traj_index, dtype=torch.long)
        a_t = torch.as_tensor(anchors, dtype=torch.long)
        c_t = torch.as_tensor(ctx)
        tgt = None if target_steps is None else torch.as_tensor(list(target_steps), dtype=torch.long)
        if tgt is not None and tgt.numel() and (int(tgt.min()) < 0 or int(tgt.max()) > self.num_steps):
            # checked here, not left to indexing: the lazy row reads would fetch bytes outside the trajectory
            raise ValueError(f"make_batch: target_steps must lie in [0, {self.num_steps}], got {tgt.tolist()}")
        sels = [anchors] + ([ctx] if self.context == "mesh" else [])
        sels += [] if tgt is None else [[tgt.numpy()] * len(traj_index)]
        # only the frames the batch needs, gathered in float64 and cast like torch.as_tensor(mesh_pos, dtype)
        arrays, trajs, masks = self._gather_frames(traj_index, sels)
        gathered = [torch.from_numpy(x).to(self.dtype) for x in arrays]
        anchor_pos = gathered[0]
        context_pos = gathered[1] if self.context == "mesh" else None
        target_pos = None if tgt is None else gathered[-1]
        prescribed = torch.from_numpy(masks)
        prescribed_pos = None  # the boundary condition: recorded positions of prescribed nodes only
        if target_pos is not None:
            prescribed_pos = torch.where(prescribed[:, None, :, None], target_pos, torch.zeros((), dtype=self.dtype))
        clouds = mask = None
        if self.context == "pointcloud":
            clouds = torch.stack([self._clouds(i, ctx[b], seed, epoch) for b, i in enumerate(traj_index)])
            mask = torch.ones(clouds.shape[:3], dtype=torch.bool)
        return TaskBatch(
            graph=self._batch_graph(traj_index, anchors, trajs),
            anchor_pos=anchor_pos,
            anchor_steps=a_t,
            context_steps=c_t,
            context_times=(c_t - a_t.unsqueeze(1)).to(self.dtype) / self.num_steps,
            context_pos=context_pos,
            point_clouds=clouds,
            point_mask=mask,
            task_ids=ids,
            num_tasks_total=self.num_tasks_in(id_space),
            id_space=id_space,  # type: ignore[arg-type]
            traj_index=ti,
            target_pos=target_pos,
            target_steps=tgt,
            num_steps=self.num_steps,
            faces=self.faces,
            surface_nodes=self.surface_nodes,
            family=self.task,
            prescribed=prescribed,
            prescribed_pos=prescribed_pos,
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
        """One epoch over all auxiliary tasks in shuffled order (docs/spec.md §2); deterministic in (seed, epoch).

        Batches are in the ``"train"`` id space: ``task_ids`` index a table of ``num_train_tasks`` rows.
        :meth:`train_plan` gives the same batches as :class:`BatchSpec` s (for assembly elsewhere, e.g. in
        the worker processes of ``ltsgns_pyro.loader``).
        """
        return (spec.build(self) for spec in self.train_plan(epoch, batch_cost, context_range, resample, seed))

    def train_plan(
        self,
        epoch: int,
        batch_cost: float = 60.0,
        context_range: tuple[int, int] = (1, 29),
        resample: bool = True,
        seed: int = 0,
    ) -> list[BatchSpec]:
        """The batches of :meth:`train_batches` as specs: every random draw of the epoch, no data touched."""
        lo, hi = context_range
        if not 1 <= lo <= hi:
            raise ValueError(f"context_range: expected 1 <= lo <= hi, got {context_range}")
        rng = np.random.default_rng(stream_seed(seed, Stream.TRAIN_EPOCH, epoch))
        order = rng.permutation(self.num_train_tasks)
        pos = 0
        plan = []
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
            plan.append(BatchSpec(tuple(map(int, trajs)), tuple(map(int, anchors)), ctx, "train", None, seed, epoch))
        return plan

    def _context_for(self, traj: int, anchor: int, c: int, rng: np.random.Generator | None, seed: int) -> np.ndarray:
        future = np.arange(anchor + 1, self.num_steps + 1)
        if rng is None:  # fixed once per task: one permutation of the future, first C entries
            rng_fixed = np.random.default_rng(stream_seed(seed, Stream.FIXED_CONTEXT, traj, anchor))
            return np.sort(rng_fixed.permutation(future)[:c])
        return np.sort(rng.choice(future, size=c, replace=False))

    # ---- test tasks -----------------------------------------------------------------------------------
    def test_batches(self, context_size: int, batch_size: int = 16, seed: int = 0) -> Iterator[TaskBatch]:
        """Anchor-0 tasks with ``context_size`` context frames and the full ground truth as targets.

        Batches are in the ``"test"`` id space: ``task_ids`` are trajectory indices (``num_test_tasks`` rows).
        """
        return (spec.build(self) for spec in self.test_plan(context_size, batch_size, seed))

    def test_plan(self, context_size: int, batch_size: int = 16, seed: int = 0) -> list[BatchSpec]:
        """The batches of :meth:`test_batches` as specs."""
        if not 0 <= context_size <= self.num_steps:
            raise ValueError(f"context_size: must lie in [0, {self.num_steps}], got {context_size}")
        steps = tuple(range(self.num_steps + 1))
        plan = []
        for start in range(0, len(self), batch_size):
            idx = tuple(range(start, min(start + batch_size, len(self))))
            ctx = np.stack(
                [
                    np.sort(
                        np.random.default_rng(stream_seed(seed, Stream.TEST_CONTEXT, i, context_size)).choice(
                            np.arange(1, self.num_steps + 1), size=context_size, replace=False
                        )
                    )
                    for i in idx
                ]
            )
            plan.append(BatchSpec(idx, (0,) * len(idx), ctx, "test", steps, seed, -1))
        return plan


@dataclass(frozen=True)
class BatchSpec:
    """Everything that decides one batch, without its data: the arguments of :meth:`TaskSet.make_batch`.

    A plan (list of specs) is drawn in one process; ``spec.build(taskset)`` assembles the batch anywhere
    (an eager or a lazy task set of the same data, a ``DataLoader`` worker) with identical contents.
    """

    traj_index: tuple[int, ...]
    anchors: tuple[int, ...]
    context_steps: np.ndarray
    id_space: str
    target_steps: tuple[int, ...] | None
    seed: int
    epoch: int

    def build(self, taskset: TaskSet) -> TaskBatch:
        """``taskset.make_batch`` with this spec's arguments."""
        return taskset.make_batch(
            self.traj_index,
            self.anchors,
            self.context_steps,
            id_space=self.id_space,
            target_steps=self.target_steps,
            seed=self.seed,
            epoch=self.epoch,
        )
