"""Qualitative frames of an experiment (the paper's Figures 5–6 in spirit): the last step of one test
trajectory as predicted by every finished run of one seed (LTS-GNS with mesh and point-cloud context at one C,
MGN, MGN(M), MGN(MP)), each drawn over the ground truth.

The runs are re-evaluated on that single trajectory through the same predictors as the grid
(:data:`ltsgns_pyro.train.evaluation.METHODS`), with the grid's seed and the same C context frames (anchor 0).
The trajectory is inferred alone, not in the grid's batch, so LTS-GNS's z draw differs from the one behind
``results.csv``: the frames illustrate, the table measures. A run whose checkpoint is gone is skipped.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ltsgns_pyro.baselines import load_baseline
from ltsgns_pyro.evaluate import evaluate
from ltsgns_pyro.evaluate.evaluation import Example
from ltsgns_pyro.train.baseline_run import is_baseline_run
from ltsgns_pyro.train.components import load_tasks
from ltsgns_pyro.train.config import DataConfig, RunConfig
from ltsgns_pyro.train.evaluation import METHODS, model_from_checkpoint
from ltsgns_pyro.train.loop import load_run

NAMES = {"ltsgns_mesh": "LTS-GNS (mesh)", "ltsgns_pointcloud": "LTS-GNS (point cloud)", "mgn_none": "MGN",
         "mgn-m_none": "MGN(M)", "mgn-mp_none": "MGN(MP)"}


def predict_last_step(run_dir: Path, data_dir: Path, split: str, context: int, traj: int, seed: int,
                      context_type: str) -> Example:
    """The evaluation's :class:`~ltsgns_pyro.evaluate.evaluation.Example` (normalised coordinates) of trajectory
    ``traj`` of the split for the run at ``run_dir``."""
    if is_baseline_run(run_dir):
        model = load_baseline(run_dir)
        method, cfg = model.config.method, RunConfig(data=DataConfig(task=model.config.task))
    else:
        cfg, ck = load_run(run_dir)
        method, model = "ltsgns", None
    tasks = load_tasks(data_dir, cfg, split, context=context_type, max_trajectories=traj + 1)
    if model is None:
        model = model_from_checkpoint(tasks, cfg, ck)
    context = min(context, tasks.num_steps)
    result = evaluate([METHODS[method](model, tasks, cfg, seed)], tasks, [context], seed=seed, example_traj=traj)
    (ex,) = result.examples.values()
    return ex


def write_last_step_frames(out_dir: str | os.PathLike, split: str = "test", seed: int | None = None,
                           context: int = 10, traj: int = 0, data_dir: str | os.PathLike | None = None) -> Path | None:
    """``OUT/figures/last_step_frames.png`` from the finished runs (``done.json``) of ``seed`` (default: the
    smallest seed with a finished run) on ``data_dir`` (default ``OUT/data``); None when no run has finished."""
    from ltsgns_pyro.viz.plot import plot_frames, save_figure

    out = Path(out_dir)
    data = Path(data_dir) if data_dir is not None else out / "data"
    runs = sorted(p.parent for p in (out / "runs").glob("*/done.json"))
    if not runs:
        return None
    seeds = sorted({int(p.name.rsplit("_s", 1)[1]) for p in runs})
    seed = seeds[0] if seed is None else seed
    panels = []
    for prefix, name in NAMES.items():
        run = out / "runs" / f"{prefix}_s{seed}"
        if run in runs and (is_baseline_run(run) or any((run / f).exists() for f in ("best.pt", "last.pt"))):
            ctype = prefix.split("_")[1] if prefix.startswith("ltsgns") else "mesh"
            ex = predict_last_step(run, data, split, context, traj, seed, ctype)
            c = min(context, len(ex.truth) - 1)
            label = f"{name}, C = {c}" if prefix.startswith("ltsgns") else name
            panels.append((label, ex))
    if not panels:
        return None
    truth = np.stack([ex.truth[-1] for _, ex in panels])
    pred = np.stack([ex.pred[-1] for _, ex in panels])
    ex = panels[0][1]
    collider = np.repeat(np.asarray(ex.collider)[-1:], len(panels), axis=0)
    fig = plot_frames(truth, ex.faces, collider, ex.collider_faces, frames=range(len(panels)), pred_pos=pred,
                      title=f"last step of {split} trajectory {traj}, seed {seed}: truth (blue), prediction (orange)")
    for ax, (label, *_) in zip(fig.axes, panels, strict=True):
        ax.set_title(label, fontsize=9)
    return save_figure(fig, out / "figures" / "last_step_frames.png")


__all__ = ["predict_last_step", "write_last_step_frames"]
