"""One function per method that trains (resuming from its checkpoint) and evaluates one grid cell.

:func:`run_method` is the single entry point the grid calls; a method is an entry of :data:`RUNNERS`
``name -> (cell, data_dir, run_dir, progress) -> rows``. LTS-GNS goes through :func:`ltsgns_pyro.train.train`
and :func:`~ltsgns_pyro.train.evaluation.evaluate_run`; the baselines through the Python API of
:mod:`ltsgns_pyro.baselines` (``train_baseline`` + ``BaselinePredictor``; the same metrics, docs/spec.md §7).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ltsgns_pyro.experiment.config import BASELINES, LTSGNS, ExperimentConfig


@dataclass(frozen=True)
class Cell:
    """One run of the grid: method, seed, context type (``"none"`` for the baselines)."""

    method: str
    seed: int
    context_type: str

    @property
    def key(self) -> str:
        return f"{self.method}_{self.context_type}_s{self.seed}"


def _row(cell: Cell, method: str, c: int, metric: str, value: float) -> dict:
    return {"run": cell.key, "method": method, "seed": cell.seed, "context_type": cell.context_type, "C": c,
            "metric": metric, "value": repr(float(value))}


def run_ltsgns(cfg: ExperimentConfig, cell: Cell, data_dir: Path, run_dir: Path, progress: bool) -> list[dict]:
    """Meta-train LTS-GNS with ``cell.context_type`` context (resuming) and evaluate it at every C."""
    from ltsgns_pyro.train import train
    from ltsgns_pyro.train.evaluation import evaluate_run

    rc = cfg.ltsgns
    rc = replace(rc, data=replace(rc.data, context=cell.context_type),
                 eval=replace(rc.eval, contexts=tuple(cfg.contexts)))
    if cfg.train_wall_s:
        rc = replace(rc, train=replace(rc.train, max_wall_s=cfg.train_wall_s, budget_clock=cfg.budget_clock))
    tr = train(rc, data_dir, run_dir, seed=cell.seed, resume=True, progress=progress, log=lambda s: None)
    if tr.diverged:
        raise RuntimeError(f"{cell.key}: {tr.diverged}")
    res = evaluate_run(run_dir, data_dir, split=cfg.split, context_type=cell.context_type,
                       out_dir=run_dir / f"eval_{cfg.split}", progress=progress, seed=cell.seed)
    rows = [_row(cell, LTSGNS, 0, "train_s", tr.train_s), _row(cell, LTSGNS, 0, "train_cpu_s", tr.cpu_s),
            _row(cell, LTSGNS, 0, "train_steps", tr.steps)]
    for r in res.rows:
        m = r["method"]
        for metric in ("rollout_mse", "last_step_mse", "coverage90", "inference_s_per_task"):
            if metric in r and not (metric == "coverage90" and math.isnan(r[metric])):  # no spread: undefined
                rows.append(_row(cell, m, int(r["context_size"]), metric, r[metric]))
    return rows


def run_baseline(cfg: ExperimentConfig, cell: Cell, data_dir: Path, run_dir: Path, progress: bool) -> list[dict]:
    """Train baseline ``cell.method`` (preset ``{method}-{task}-{size}``, resuming) and roll it out on the split."""
    from ltsgns_pyro.baselines import BaselinePredictor, preset, rollout_metrics, train_baseline
    from ltsgns_pyro.data.hdf5 import TrajectoryFile

    b = cfg.baselines
    bc = replace(preset(f"{cell.method}-{cfg.task}-{b.size}"), seed=cell.seed)
    if b.num_steps:
        bc = replace(bc, num_steps=b.num_steps)
    if b.max_wall_s:
        bc = replace(bc, max_wall_s=b.max_wall_s)
    if cfg.train_wall_s:
        bc = replace(bc, max_wall_s=cfg.train_wall_s, budget_clock=cfg.budget_clock)
    train_file = TrajectoryFile(data_dir / f"{cfg.task}_train.h5")
    n_train = cfg.ltsgns.data.max_train_trajectories or len(train_file)
    trained = train_baseline(bc, [train_file[i] for i in range(min(n_train, len(train_file)))], run_dir,
                             resume=True, progress=progress)
    predictor = BaselinePredictor(trained)
    test = TrajectoryFile(data_dir / f"{cfg.task}_{cfg.split}.h5")
    roll, last = [], []
    for s in range(0, len(test), b.batch_size):
        trajs = [test[i] for i in range(s, min(s + b.batch_size, len(test)))]
        pred = predictor.predict(trajs)
        truth = torch.as_tensor(np.stack([t.mesh_pos for t in trajs]), dtype=pred.dtype)
        m = rollout_metrics(pred, truth)
        roll.append(m["rollout_mse"])
        last.append(m["last_mse"])
    return [
        _row(cell, cell.method, 0, "train_s", trained.wall_s),
        _row(cell, cell.method, 0, "train_cpu_s", trained.cpu_s),
        _row(cell, cell.method, 0, "train_steps", trained.step),
        _row(cell, cell.method, 0, "rollout_mse", torch.cat(roll).mean()),
        _row(cell, cell.method, 0, "last_step_mse", torch.cat(last).mean()),
    ]


Runner = Callable[[ExperimentConfig, Cell, Path, Path, bool], list[dict]]
RUNNERS: dict[str, Runner] = {LTSGNS: run_ltsgns, **{m: run_baseline for m in BASELINES}}


def run_method(cfg: ExperimentConfig, cell: Cell, data_dir: str | os.PathLike, run_dir: str | os.PathLike,
               progress: bool = False) -> list[dict]:
    """Train (or resume) and evaluate one cell; returns its ``results.csv`` rows."""
    if cell.method not in RUNNERS:
        raise ValueError(f"method {cell.method!r} is not available; known: {sorted(RUNNERS)}")
    return RUNNERS[cell.method](cfg, cell, Path(data_dir), Path(run_dir), progress)
