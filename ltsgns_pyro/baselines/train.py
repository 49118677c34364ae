"""Training loop of the baselines (docs/spec.md §7): MGN / MGN(M) on one-step pairs, MGN(MP) on whole futures.

* MGN, MGN(M): each optimiser step draws ``batch_size`` (trajectory, frame) pairs uniformly, adds the
  training noise with the target correction of :func:`~ltsgns_pyro.baselines.mesh_model.noisy_training_pair`
  and takes one Adam step on :meth:`MeshStepModel.loss`; the normalisers accumulate until frozen.
* MGN(MP): each step draws ``batch_size`` trajectories and one anchor in ``0 .. num_anchors−1`` and
  regresses the z = 0 prediction of the whole future (:func:`~ltsgns_pyro.baselines.mgn_mp.mgn_mp_loss`).

Determinism: the initial parameters come from ``config.seed``; step ``k``'s draws (pairs, anchor, noise)
from ``numpy.random.default_rng(stream_seed(seed, Stream.BASELINE, k))`` only (the project's named
seed streams, ``ltsgns_pyro.seeding``), so nothing but parameters, optimiser state and step counter needs saving.
Checkpoints (``OUT/checkpoint.pt``, written to a temporary file and renamed) hold
config, data fingerprint, mesh topology, parameters with normaliser buffers, Adam state, step, training
wall time and the loss history; a run resumed from one continues bit-identically (same thread count).
A resume may extend the run (``num_steps``, ``max_wall_s``); one with any other config field or data set
changed is refused, naming the field; a non-finite loss stops the run
naming the step (the last checkpoint stays).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ltsgns_pyro.baselines.config import BaselineConfig
from ltsgns_pyro.baselines.mesh_model import MeshStepModel
from ltsgns_pyro.baselines.mgn_mp import future_batch, mgn_mp_loss
from ltsgns_pyro.baselines.states import TrajectoryTensors
from ltsgns_pyro.graph import AnchorGraphBuilder, GraphSpec
from ltsgns_pyro.model import LTSGNS
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.seeding import Stream, stream_seed
from ltsgns_pyro.tasks import TaskSet

CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_FORMAT = "ltsgns-baseline-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass
class Topology:
    """What a baseline model needs to know about the task's mesh besides its config."""

    dim: int
    edges: np.ndarray
    collider_faces: np.ndarray

    @classmethod
    def of(cls, trajectory: Trajectory) -> Topology:
        return cls(trajectory.dim, np.asarray(trajectory.edges), np.asarray(trajectory.collider_faces))


@dataclass
class TrainResult:
    """A trained (or loaded) baseline: its config, model (``MeshStepModel`` or ``LTSGNS``) and progress."""

    config: BaselineConfig
    model: nn.Module
    topology: Topology
    step: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    history: list[dict[str, float]] = field(default_factory=list)


def build_model(config: BaselineConfig, topology: Topology) -> nn.Module:
    """A freshly initialised model for ``config`` (parameters from ``config.seed``; global RNG untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        if config.method == "mgn-mp":
            return LTSGNS(GraphSpec.for_task(config.task, topology.dim), config.mp)
        return MeshStepModel.for_task(config.task, topology.dim, topology.edges, topology.collider_faces, config.mgn)


def data_fingerprint(trajectories: Sequence[Trajectory]) -> str:
    """SHA-1 over task, shapes, seeds and positions of the training trajectories."""
    h = hashlib.sha1()
    for tr in trajectories:
        h.update(f"{tr.task}|{tr.mesh_pos.shape}|{tr.seed}|".encode())
        h.update(np.ascontiguousarray(tr.mesh_pos, dtype=np.float64).tobytes())
    return h.hexdigest()


def _first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
            if d:
                return d
        return None
    return None if a == b else f"{prefix[:-1]} (checkpoint {b!r}, now {a!r})"


def _declared_defaults() -> dict[str, Any]:
    """The top-level :class:`BaselineConfig` fields with a plain default (what a run had before they existed)."""
    return {f.name: f.default for f in dataclasses.fields(BaselineConfig) if f.default is not dataclasses.MISSING}


def _resumable(d: dict[str, Any]) -> dict[str, Any]:
    """The config fields a resume must not change (the run length, ``num_steps`` and ``max_wall_s``, may)."""
    return {k: v for k, v in d.items() if k not in ("num_steps", "max_wall_s")}


def save_checkpoint(path: Path, result: TrainResult, optimizer: torch.optim.Optimizer, fingerprint: str) -> Path:
    """Write the checkpoint atomically (temporary file in the same folder, then ``os.replace``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": result.config.to_dict(),
        "data_fingerprint": fingerprint,
        "topology": {
            "dim": result.topology.dim,
            "edges": torch.as_tensor(result.topology.edges),
            "collider_faces": torch.as_tensor(result.topology.collider_faces),
        },
        "model": result.model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": result.step,
        "wall_s": result.wall_s,
        "cpu_s": result.cpu_s,
        "history": result.history,
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(blob, tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def _read_checkpoint(path: Path) -> dict[str, Any]:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise ValueError(f"{path}: not a readable baseline checkpoint ({e})") from e
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a baseline checkpoint (format marker missing)")
    if blob.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {blob.get('version')} is not {CHECKPOINT_VERSION}")
    return blob


def load_baseline(path: str | os.PathLike, device: torch.device | str = "cpu") -> TrainResult:
    """Load a checkpoint (a file, or a run folder holding ``checkpoint.pt``) for evaluation or inspection."""
    path = Path(path)
    path = path / CHECKPOINT_NAME if path.is_dir() else path
    blob = _read_checkpoint(path)
    config = BaselineConfig.from_dict(blob["config"], source=str(path))
    t = blob["topology"]
    topology = Topology(int(t["dim"]), t["edges"].numpy(), t["collider_faces"].numpy())
    model = build_model(config, topology)
    model.load_state_dict(blob["model"])
    return TrainResult(config, model.to(device), topology, step=int(blob["step"]), wall_s=float(blob["wall_s"]),
                       cpu_s=float(blob.get("cpu_s", blob["wall_s"])), history=list(blob["history"]))


class _StepLoss:
    """The loss of optimiser step ``k`` (draws seeded by ``(seed, k)``)."""

    def __init__(self, config: BaselineConfig, trajectories: Sequence[Trajectory], device: torch.device | str) -> None:
        self.config, self.device = config, device
        if config.method == "mgn-mp":
            spec = GraphSpec.for_task(config.task, trajectories[0].dim)
            self.tasks = TaskSet(trajectories, AnchorGraphBuilder(spec))
            self.num_steps = self.tasks.num_steps
        else:
            self.data = TrajectoryTensors.from_trajectories(trajectories, device=device)
            self.num_steps = self.data.num_steps
        self.num_trajectories = len(trajectories)

    def __call__(self, model: nn.Module, step: int) -> torch.Tensor:
        cfg = self.config
        rng = np.random.default_rng(stream_seed(cfg.seed, Stream.BASELINE, step))
        if cfg.method == "mgn-mp":
            size = min(cfg.batch_size, self.num_trajectories)
            traj = np.sort(rng.choice(self.num_trajectories, size=size, replace=False))
            anchor = int(rng.integers(min(cfg.num_anchors, self.num_steps)))
            return mgn_mp_loss(model, future_batch(self.tasks, traj.tolist(), anchor).to(self.device))
        traj = torch.as_tensor(rng.integers(self.num_trajectories, size=cfg.batch_size))
        frame = torch.as_tensor(rng.integers(self.num_steps, size=cfg.batch_size))
        noise = torch.Generator().manual_seed(int(rng.integers(2**62)))
        state = self.data.state(traj, frame)
        return model.loss(state, self.data.mesh_pos[traj, frame + 1], generator=noise)


def train_baseline(
    config: BaselineConfig,
    trajectories: Sequence[Trajectory],
    out_dir: str | os.PathLike | None = None,
    resume: bool = True,
    device: torch.device | str = "cpu",
    progress: bool = False,
) -> TrainResult:
    """Train a baseline on normalised training trajectories; checkpoints in ``out_dir`` if given.

    With ``resume`` and an existing ``out_dir/checkpoint.pt`` the run continues from it (same config and
    data required). Returns the :class:`TrainResult` after ``config.num_steps`` steps (or ``max_wall_s``).
    """
    trajectories = list(trajectories)
    if not trajectories:
        raise ValueError("train_baseline: no training trajectories")
    if trajectories[0].task != config.task:
        raise ValueError(f"train_baseline: config.task is {config.task!r}, the data is {trajectories[0].task!r}")
    topology = Topology.of(trajectories[0])
    fingerprint = data_fingerprint(trajectories)
    result = TrainResult(config, build_model(config, topology).to(device), topology)
    optimizer = torch.optim.Adam(result.model.parameters(), lr=config.lr)
    ckpt = Path(out_dir) / CHECKPOINT_NAME if out_dir is not None else None
    if ckpt is not None and resume and ckpt.exists():
        blob = _read_checkpoint(ckpt)
        old = {**_declared_defaults(), **blob["config"]}  # a field added after the checkpoint: its default
        diff = _first_difference(_resumable(config.to_dict()), _resumable(old))
        if diff:
            raise ValueError(f"{ckpt}: checkpoint from another config: field {diff}")
        if blob["data_fingerprint"] != fingerprint:
            raise ValueError(f"{ckpt}: checkpoint from another training data set (data fingerprint differs)")
        result.model.load_state_dict(blob["model"])
        optimizer.load_state_dict(blob["optimizer"])
        result.step, result.wall_s, result.history = int(blob["step"]), float(blob["wall_s"]), list(blob["history"])
        result.cpu_s = float(blob.get("cpu_s", blob["wall_s"]))  # older checkpoints: their wall time is spent
    step_loss = _StepLoss(config, trajectories, device)
    result.model.train()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.num_steps, initial=result.step, desc=f"{config.method} {config.task}")
    window: list[float] = []
    def spent() -> float:
        return result.cpu_s if config.budget_clock == "cpu" else result.wall_s

    while result.step < config.num_steps and (config.max_wall_s is None or spent() < config.max_wall_s):
        t0, c0 = time.perf_counter(), time.process_time()
        loss = step_loss(result.model, result.step)
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"train_baseline: non-finite loss {loss.item()} at step {result.step}; the last checkpoint is kept"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        result.step += 1
        result.wall_s += time.perf_counter() - t0
        result.cpu_s += time.process_time() - c0
        window.append(float(loss.detach()))
        if result.step % config.log_every == 0 or result.step == config.num_steps:
            result.history.append({"step": result.step, "loss": float(np.mean(window)), "wall_s": result.wall_s})
            window = []
        if ckpt is not None and result.step % config.checkpoint_every == 0:
            save_checkpoint(ckpt, result, optimizer, fingerprint)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{window[-1] if window else result.history[-1]['loss']:.3g}")
    if bar is not None:
        bar.close()
    if ckpt is not None:
        save_checkpoint(ckpt, result, optimizer, fingerprint)
    result.model.eval()
    return result
