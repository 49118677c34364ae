"""Evaluation of predictors on test tasks (SPEC §7): per trajectory (anchor 0) and context size C.

For every predictor and C, every test trajectory is one task with C context frames (mesh states or point
clouds, drawn with a seed per trajectory and C); the predictor is given the batch without the truth
(``TaskBatch.without_truth``: context, anchor state and the boundary condition ``prescribed_pos``) and
returns the full trajectory, prescribed nodes on their recorded path (:mod:`.predictor`); the metrics
(:mod:`.metrics`) are computed per trajectory and reported as mean and std over trajectories, with wall time
per task split into inference and prediction. Results: :class:`EvalResult` with one row per (method, C),
the mean error over time per (method, C), and one example trajectory per (method, C) for the figures.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ltsgns_pyro.evaluate.metrics import interval_coverage, last_step_mse, mse_over_time, rollout_mse
from ltsgns_pyro.evaluate.predictor import Predictor
from ltsgns_pyro.tasks import TaskSet

COLUMNS = (
    "method",
    "context_type",
    "context_size",
    "num_trajectories",
    "rollout_mse",
    "rollout_mse_std",
    "last_step_mse",
    "last_step_mse_std",
    "rollout_mse_pp_mean",
    "last_step_mse_pp_mean",
    "coverage90",
    "inference_s_per_task",
    "prediction_s_per_task",
)


@dataclass
class Example:
    """One trajectory for the figures: truth, single-sample prediction, predictive std ``[Q, N, D]``."""

    traj: int
    truth: np.ndarray
    pred: np.ndarray
    std: np.ndarray | None
    collider: np.ndarray
    collider_faces: np.ndarray
    faces: np.ndarray


@dataclass
class EvalResult:
    rows: list[dict[str, Any]] = field(default_factory=list)
    error_over_time: dict[tuple[str, int], list[float]] = field(default_factory=dict)
    examples: dict[tuple[str, int], Example] = field(default_factory=dict)
    steps: list[int] = field(default_factory=list)

    def row(self, method: str, context_size: int) -> dict[str, Any]:
        for r in self.rows:
            if r["method"] == method and r["context_size"] == context_size:
                return r
        raise KeyError(f"no evaluation row for method {method!r} at C = {context_size}")


def _mean_std(x: list[torch.Tensor]) -> tuple[float, float]:
    v = torch.cat(x).double()
    return float(v.mean()), float(v.std(unbiased=False))


def evaluate(
    predictors: Sequence[Predictor],
    tasks: TaskSet,
    contexts: Sequence[int],
    samples: int = 1,
    batch_size: int = 16,
    seed: int = 0,
    example_traj: int = 0,
    progress: Any = None,
) -> EvalResult:
    """Evaluate every predictor at every C on all trajectories of ``tasks`` (anchor 0, full ground truth)."""
    result = EvalResult(steps=list(range(tasks.num_steps + 1)))
    for c in contexts:
        if not 1 <= c <= tasks.num_steps:
            raise ValueError(f"context size {c} outside [1, {tasks.num_steps}] (the trajectories' steps)")
        batches = list(tasks.test_batches(int(c), batch_size=batch_size, seed=seed))
        for pred_fn in predictors:
            roll, last, roll_pp, last_pp, cov, curves = [], [], [], [], [], []
            inf_s = pred_s = 0.0
            for batch in batches:
                out = pred_fn(batch.without_truth(), samples)  # the boundary condition stays, the truth not
                truth, steps = batch.target_pos, batch.target_steps
                single, mean = out.single.cpu(), out.mean.cpu()
                roll.append(rollout_mse(single, truth, steps))
                last.append(last_step_mse(single, truth, steps))
                roll_pp.append(rollout_mse(mean, truth, steps))
                last_pp.append(last_step_mse(mean, truth, steps))
                curves.append(mse_over_time(single, truth))
                if out.draws is not None:
                    free = None if batch.prescribed is None else ~batch.prescribed
                    cov.append(interval_coverage(out.draws.cpu(), truth, steps, free=free))
                inf_s += out.inference_s
                pred_s += out.prediction_s
                idx = (batch.traj_index == example_traj).nonzero()
                if len(idx):
                    b = int(idx[0, 0])
                    tr = tasks.trajectories[example_traj]
                    std = None if out.draws is None else out.draws[:, b].cpu().std(0).numpy()
                    result.examples[(pred_fn.name, int(c))] = Example(
                        example_traj, truth[b].numpy(), single[b].numpy(), std, tr.collider_pos,
                        tr.collider_faces, tasks.faces,
                    )
                if progress is not None:
                    progress.update(1)
            n = sum(len(r) for r in roll)
            r_m, r_s = _mean_std(roll)
            l_m, l_s = _mean_std(last)
            result.rows.append(
                {
                    "method": pred_fn.name,
                    "context_type": tasks.context,
                    "context_size": int(c),
                    "num_trajectories": n,
                    "rollout_mse": r_m,
                    "rollout_mse_std": r_s,
                    "last_step_mse": l_m,
                    "last_step_mse_std": l_s,
                    "rollout_mse_pp_mean": _mean_std(roll_pp)[0],
                    "last_step_mse_pp_mean": _mean_std(last_pp)[0],
                    "coverage90": _mean_std(cov)[0] if cov else float("nan"),
                    "inference_s_per_task": inf_s / n,
                    "prediction_s_per_task": pred_s / n,
                }
            )
            result.error_over_time[(pred_fn.name, int(c))] = torch.cat(curves).mean(0).tolist()
    return result


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_results(
    result: EvalResult, out_dir: str | os.PathLike, meta: dict[str, Any] | None = None
) -> dict[str, Path]:
    """Write ``eval.csv`` and ``eval.json`` (rows, error over time, metadata) atomically."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = [",".join(COLUMNS)]
    for r in result.rows:
        lines.append(",".join(f"{r[k]:.6g}" if isinstance(r[k], float) else str(r[k]) for k in COLUMNS))
    csv_path, json_path = out / "eval.csv", out / "eval.json"
    _atomic_text(csv_path, "\n".join(lines) + "\n")
    doc = {
        "meta": meta or {},
        "notes": "MSE on all mesh nodes in normalised coordinates; rollout MSE over steps 1..T (t = 0 excluded); "
        "mean/std over trajectories; prescribed nodes follow their recorded path for every method (boundary "
        "condition), so they add 0 to every MSE; coverage90 = fraction of true coordinates of the free (not "
        "prescribed) nodes inside the central 90 % predictive interval (posterior samples + observation noise σ)",
        "rows": result.rows,
        "steps": result.steps,
        "error_over_time": {f"{m}@C={c}": v for (m, c), v in result.error_over_time.items()},
    }
    _atomic_text(json_path, json.dumps(doc, indent=1))
    return {"csv": csv_path, "json": json_path}


def read_rows(csv_path: str | os.PathLike) -> list[dict[str, Any]]:
    """Rows of an ``eval.csv`` with numbers parsed."""
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k, v in r.items():
            if k not in ("method", "context_type"):
                r[k] = float(v) if k != "context_size" and k != "num_trajectories" else int(v)
    return rows
