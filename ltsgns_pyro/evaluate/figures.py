"""Evaluation figures: prediction vs truth with the predictive spread, MSE vs C, error over time."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ltsgns_pyro.evaluate.evaluation import EvalResult, Example  # noqa: E402
from ltsgns_pyro.viz.plot import default_frames, plot_frames, save_figure  # noqa: E402


def plot_prediction(ex: Example, title: str = "") -> plt.Figure:
    """Truth (blue) and prediction (orange) at a few frames; in 2D circles of radius 2·std show the spread."""
    fig = plot_frames(ex.truth, ex.faces, ex.collider, ex.collider_faces, pred_pos=ex.pred, title=title)
    if ex.std is not None and ex.truth.shape[-1] == 2:
        frames = default_frames(ex.truth.shape[0])
        for ax, t in zip(fig.axes, frames, strict=False):
            r = 2 * np.linalg.norm(ex.std[t], axis=-1)
            for p, rr in zip(ex.pred[t], r, strict=True):
                ax.add_patch(plt.Circle(p, rr, color="tab:red", fill=False, lw=0.5, alpha=0.7))
        fig.text(0.01, 0.01, "red circles: 2 × predictive std per node", fontsize=8)
    return fig


def plot_mse_vs_context(result: EvalResult) -> plt.Figure:
    """Rollout MSE (mean ± std over trajectories) against C, one line per method, log scale."""
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for m in dict.fromkeys(r["method"] for r in result.rows):
        rows = sorted((r for r in result.rows if r["method"] == m), key=lambda r: r["context_size"])
        c = [r["context_size"] for r in rows]
        y = np.array([r["rollout_mse"] for r in rows])
        s = np.array([r["rollout_mse_std"] for r in rows])
        ax.errorbar(c, y, yerr=np.minimum(s, 0.99 * y), marker="o", capsize=3, label=m)
    ax.set_xlabel("context size C")
    ax.set_ylabel("rollout MSE (steps 1..T)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    return fig


def plot_error_over_time(result: EvalResult) -> plt.Figure:
    """Mean MSE per step for every (method, C)."""
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for (m, c), v in result.error_over_time.items():
        ax.plot(result.steps[1:], v[1:], label=f"{m} C={c}", ls="--" if m == "nothing_moves" else "-")
    ax.set_xlabel("step")
    ax.set_ylabel("MSE")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_figures(result: EvalResult, out_dir: str | os.PathLike, method: str = "ltsgns") -> dict[str, Path]:
    """``mse_vs_context.png``, ``error_over_time.png`` and ``prediction_C{c}.png`` for ``method``'s examples."""
    out = Path(out_dir)
    paths = {
        "mse_vs_context": save_figure(plot_mse_vs_context(result), out / "mse_vs_context.png"),
        "error_over_time": save_figure(plot_error_over_time(result), out / "error_over_time.png"),
    }
    for (m, c), ex in result.examples.items():
        if m == method:
            title = f"{m}, C = {c}, test trajectory {ex.traj}: truth blue, prediction orange"
            paths[f"prediction_C{c}"] = save_figure(plot_prediction(ex, title), out / f"prediction_C{c}.png")
    return paths
