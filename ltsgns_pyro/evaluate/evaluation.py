"""Evaluation of predictors on test tasks (docs/spec.md §7): per trajectory (anchor 0) and context size C.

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

from ltsgns_pyro.evaluate.metrics import interval_coverage, interval_ranks, last_step_mse, mse_over_time, rollout_mse
from ltsgns_pyro.evaluate.predictor import Predictor
from ltsgns_pyro.seeding import Stream, stream_seed
from ltsgns_pyro.tasks import TaskSet

#: the posterior-predictive mean is reported only when it averages at least this many draws (fewer: NaN), so
#: that a "mean" column never holds what is in effect another single draw
PP_MEAN_MIN_SAMPLES = 16
#: the fewest draws that bound a central 90 % interval (:func:`interval_ranks`); with fewer, coverage is NaN
MIN_CALIBRATION_DRAWS = 19
#: per-trajectory values kept in :attr:`EvalResult.per_trajectory` (paired statistics over trajectories)
PER_TRAJECTORY = ("rollout_mse", "last_step_mse", "rollout_mse_pp_mean", "coverage90", "coverage90_latent")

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
    "coverage90_latent",
    "coverage_nominal",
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
    #: ``(method, C) -> {"traj": [...], metric: [...]}``, one value per test trajectory (:data:`PER_TRAJECTORY`)
    per_trajectory: dict[tuple[str, int], dict[str, list[float]]] = field(default_factory=dict)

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
    """Evaluate every predictor at every C on all trajectories of ``tasks`` (anchor 0, full ground truth).

    Calibration of a method with predictive draws (``Prediction.draws``, the latent spread ŷ(z), z ~ q): the
    central-90 % coverage of the latent draws alone against the noise-free truth (``coverage90_latent``) and of
    the full predictive ŷ(z) + σ·ε against a noisy observation of the truth, y + σ·ε' (``coverage90``,
    σ = ``Prediction.noise_sigma``, ε and ε' seeded per (seed, C, batch); a calibrated predictive scores the
    nominal on both), beside the exact nominal of the draw count (``coverage_nominal``, :func:`interval_ranks`;
    NaN below :data:`MIN_CALIBRATION_DRAWS` draws).
    ``rollout_mse_pp_mean`` is NaN unless ``samples >= PP_MEAN_MIN_SAMPLES``."""
    result = EvalResult(steps=list(range(tasks.num_steps + 1)))
    for c in contexts:
        if not 1 <= c <= tasks.num_steps:
            raise ValueError(f"context size {c} outside [1, {tasks.num_steps}] (the trajectories' steps)")
        batches = list(tasks.test_batches(int(c), batch_size=batch_size, seed=seed))
        for pred_fn in predictors:
            roll, last, roll_pp, last_pp, cov, cov_latent, curves, trajs = [], [], [], [], [], [], [], []
            nominal = float("nan")
            inf_s = pred_s = 0.0
            for bi, batch in enumerate(batches):
                out = pred_fn(batch.without_truth(), samples)  # the boundary condition stays, the truth not
                truth, steps = batch.target_pos, batch.target_steps
                single, mean = out.single.cpu(), out.mean.cpu()
                trajs.append(batch.traj_index.cpu())
                roll.append(rollout_mse(single, truth, steps))
                last.append(last_step_mse(single, truth, steps))
                roll_pp.append(rollout_mse(mean, truth, steps))
                last_pp.append(last_step_mse(mean, truth, steps))
                curves.append(mse_over_time(single, truth))
                std = None
                if out.draws is not None:
                    draws = out.draws.cpu()
                    sigma = float(out.noise_sigma)
                    # prescribed nodes follow their recorded path: no spread, no observation noise there
                    free = None if batch.prescribed is None else ~batch.prescribed.cpu()
                    noisy = torch.ones(()) if free is None else free[:, None, :, None].to(draws.dtype)
                    var = (draws.var(0) if draws.shape[0] > 1 else torch.zeros_like(draws[0])) + sigma**2 * noisy
                    std = var.sqrt()
                    if draws.shape[0] >= MIN_CALIBRATION_DRAWS:
                        nominal = interval_ranks(draws.shape[0])[2]
                        cov_latent.append(interval_coverage(draws, truth, steps, free=free))
                        observed = truth
                        if sigma > 0:  # the full predictive is that of a noisy observation: compare with one
                            g = torch.Generator().manual_seed(stream_seed(seed, Stream.PREDICT, 3, int(c), bi))
                            draws = draws + sigma * noisy * torch.randn(draws.shape, generator=g, dtype=draws.dtype)
                            eps = torch.randn(truth.shape, generator=g, dtype=draws.dtype)
                            observed = truth.to(draws.dtype) + sigma * noisy * eps
                        cov.append(interval_coverage(draws, observed, steps, free=free))
                inf_s += out.inference_s
                pred_s += out.prediction_s
                idx = (batch.traj_index == example_traj).nonzero()
                if len(idx):
                    b = int(idx[0, 0])
                    tr = tasks.trajectories[example_traj]
                    result.examples[(pred_fn.name, int(c))] = Example(
                        example_traj, truth[b].numpy(), single[b].numpy(), None if std is None else std[b].numpy(),
                        tr.collider_pos, tr.collider_faces, tasks.faces,
                    )
                if progress is not None:
                    progress.update(1)
            n = sum(len(r) for r in roll)
            r_m, r_s = _mean_std(roll)
            l_m, l_s = _mean_std(last)
            pp_ok = samples >= PP_MEAN_MIN_SAMPLES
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
                    "rollout_mse_pp_mean": _mean_std(roll_pp)[0] if pp_ok else float("nan"),
                    "last_step_mse_pp_mean": _mean_std(last_pp)[0] if pp_ok else float("nan"),
                    "coverage90": _mean_std(cov)[0] if cov else float("nan"),
                    "coverage90_latent": _mean_std(cov_latent)[0] if cov_latent else float("nan"),
                    "coverage_nominal": nominal,
                    "inference_s_per_task": inf_s / n,
                    "prediction_s_per_task": pred_s / n,
                }
            )
            per = {"traj": torch.cat(trajs).tolist(), "rollout_mse": torch.cat(roll).tolist(),
                   "last_step_mse": torch.cat(last).tolist()}
            if pp_ok:
                per["rollout_mse_pp_mean"] = torch.cat(roll_pp).tolist()
            if cov:
                per["coverage90"], per["coverage90_latent"] = torch.cat(cov).tolist(), torch.cat(cov_latent).tolist()
            result.per_trajectory[(pred_fn.name, int(c))] = per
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
        "condition), so they add 0 to every MSE; coverage90 = fraction of observed coordinates of the free "
        "(not prescribed) nodes inside the central 90 % interval of the full predictive draws (posterior samples "
        "+ observation noise σ) compared with a noisy observation of the truth (+ independent noise σ), "
        "coverage90_latent the posterior samples alone against the noise-free truth, coverage_nominal the "
        "exact coverage of a calibrated predictor for that draw count (interval between order statistics); "
        "*_pp_mean: the posterior-predictive mean, NaN unless it averages >= 16 draws",
        "rows": result.rows,
        "steps": result.steps,
        "error_over_time": {f"{m}@C={c}": v for (m, c), v in result.error_over_time.items()},
        "per_trajectory": {f"{m}@C={c}": v for (m, c), v in result.per_trajectory.items()},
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
