"""The one place where training builds tasks, the model and guides from a :class:`RunConfig`.

Every import of the task, model and guide layers for training goes through here, so that changes to
those layers (task plate with subsampling, task-family registry, frozen model config) are adapted in
one file.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from inference import GMMGuide, SemtruxConfig
from ltsgns_pyro.data.hdf5 import TrajectoryFile
from ltsgns_pyro.evaluate.predictor import fast_target
from ltsgns_pyro.graph import AnchorGraphBuilder
from ltsgns_pyro.model import LTSGNS
from ltsgns_pyro.tasks import TaskBatch, TaskSet
from ltsgns_pyro.train.config import RunConfig

__all__ = [
    "GMMGuide",
    "LTSGNS",
    "TaskBatch",
    "TaskSet",
    "build_model",
    "data_fingerprint",
    "fast_target",
    "load_tasks",
    "semtrux_config",
    "split_path",
]

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def split_path(data_dir: str | Path, task: str, split: str) -> Path:
    """``DIR/{task}_{split}.h5``; a missing file is an error naming it."""
    p = Path(data_dir) / f"{task}_{split}.h5"
    if not p.is_file():
        raise FileNotFoundError(f"data file {p} does not exist (generate it with `ltsgns generate {task} --out DIR`)")
    return p


def load_tasks(
    data_dir: str | Path, cfg: RunConfig, split: str, context: str | None = None, max_trajectories: int = 0
) -> TaskSet:
    """The :class:`TaskSet` of a split (normalised coordinates), optionally only its first trajectories."""
    f = TrajectoryFile(split_path(data_dir, cfg.data.task, split))
    trajs = list(f)
    if max_trajectories:
        trajs = trajs[:max_trajectories]
    builder = AnchorGraphBuilder.for_task(cfg.data.task, trajs[0].dim)
    return TaskSet(
        trajs, builder, context=context or cfg.data.context, num_anchors=cfg.data.num_anchors,
        dtype=DTYPES[cfg.data.dtype],
    )


def data_fingerprint(data_dir: str | Path, task: str, splits: tuple[str, ...] = ("train", "val")) -> dict[str, str]:
    """SHA-256 (16 hex digits) of the bytes of each split's file."""
    out = {}
    for s in splits:
        h = hashlib.sha256(split_path(data_dir, task, s).read_bytes()).hexdigest()[:16]
        out[s] = h
    return out


def build_model(tasks: TaskSet, cfg: RunConfig, device: str = "cpu") -> LTSGNS:
    """The LTS-GNS model for the tasks' graph spec, in the configured dtype, on ``device``."""
    return LTSGNS(tasks.graphs.spec, cfg.model).to(device=device, dtype=DTYPES[cfg.data.dtype])


def semtrux_config(
    variant: str, num_components: int, dim: int, samples: int, kl_bound: float | None = None
) -> SemtruxConfig:
    """A named SEMTRUX variant with K, d, samples per component and (if given) the (initial) KL bound ε."""
    extra = {} if kl_bound is None else {"initial_stepsize": kl_bound}
    return SemtruxConfig.variant(
        variant, num_components=num_components, dim=dim, samples_per_component=samples, **extra
    )
