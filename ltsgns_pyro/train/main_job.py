"""The main job (``ltsgns run``): simulate a small plate data set, train ``plate-tiny``, run test-time inference
for C ∈ {1, 5, 10}, evaluate against "nothing moves", and write ``DIR/report.md`` with the figures.

The first printed line says how long the job is expected to take; the last is
``rollout_mse_c10=X nothing_moves_mse=Y ratio=R minutes=M``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.train.config import RunConfig, preset
from ltsgns_pyro.train.evaluation import evaluate_run
from ltsgns_pyro.train.loop import train

MAIN_SIZES = (48, 4, 16)
MAIN_CONTEXTS = (1, 5, 10)
#: wall minutes of the default job on the reference machine (a 2-core 2.0 GHz Xeon, nothing else running);
#: the measurement behind it is in benchmarks/RESULTS.md
EXPECTED_MINUTES = 5.0


def write_report(path: Path, result, cfg: RunConfig, minutes: float, figures: Path, sizes: tuple[int, ...]) -> None:
    """``report.md``: the MSE table per C beside "nothing moves", and the figure paths."""
    lines = [
        "# ltsgns run: plate-tiny end to end",
        "",
        f"Data: simulated plate, {sizes[0]}/{sizes[1]}/{sizes[2]} train/val/test trajectories. Model: preset "
        f"plate-tiny ({cfg.train.epochs} epochs × {cfg.train.batches_per_epoch} batches). Test-time inference: "
        f"{cfg.eval.iters} SEMTRUX iterations, σ = {cfg.eval.sigma}, mesh context. Wall time {minutes:.1f} min.",
        "",
        "MSE on mesh nodes in normalised coordinates; rollout MSE over steps 1..T (t = 0 excluded); mean ± std over "
        "test trajectories; coverage90 = fraction of true coordinates inside the central 90 % predictive interval.",
        "",
        "| method | C | rollout MSE | last-step MSE | coverage90 | inference s/task |",
        "|---|---|---|---|---|---|",
    ]
    for r in result.rows:
        lines.append(
            f"| {r['method']} | {r['context_size']} | {r['rollout_mse']:.3e} ± {r['rollout_mse_std']:.1e} | "
            f"{r['last_step_mse']:.3e} | {r['coverage90']:.3f} | {r['inference_s_per_task']:.3f} |"
        )
    lines += ["", "Figures:", ""]
    for p in sorted(figures.glob("*.png")):
        lines.append(f"* [{p.name}]({os.path.relpath(p, path.parent)})")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def main_job(
    out_dir: str | os.PathLike,
    seed: int = 0,
    cfg: RunConfig | None = None,
    sizes: tuple[int, int, int] = MAIN_SIZES,
    contexts: tuple[int, ...] = MAIN_CONTEXTS,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> str:
    """Run the main job into ``out_dir``; returns the summary line. ``log`` gets the expected time first."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    if cfg is None and tuple(sizes) == MAIN_SIZES:
        log(f"ltsgns run: expected to take about {EXPECTED_MINUTES:.0f} min on a 2-core 2.0 GHz CPU with nothing "
            "else running (longer when other processes share the cores)")
    cfg = cfg or preset("plate-tiny")
    cfg = replace(cfg, eval=replace(cfg.eval, contexts=tuple(contexts)))
    data = out / "data"
    generate_dataset("plate", data, sizes=sizes, seed=seed, workers=2, progress=progress)
    run = out / "run"
    train(cfg, data, run, seed=seed, resume=True, progress=progress)
    eval_dir = out / "eval"
    res = evaluate_run(run, data, split="test", out_dir=eval_dir, progress=progress, seed=seed)
    minutes = (time.perf_counter() - t0) / 60
    write_report(out / "report.md", res, cfg, minutes, eval_dir, sizes)
    c = max(contexts)
    mse, ref = res.row("ltsgns", c)["rollout_mse"], res.row("nothing_moves", c)["rollout_mse"]
    return f"rollout_mse_c{c}={mse:.4g} nothing_moves_mse={ref:.4g} ratio={ref / mse:.3g} minutes={minutes:.2f}"
