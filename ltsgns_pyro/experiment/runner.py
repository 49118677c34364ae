"""Run an experiment grid into ``OUT`` (``ltsgns experiment FILE.toml --out OUT``), resumably.

Layout: ``OUT/experiment.json`` (the grid's config, written on the first run; a later run with another
config is refused, naming the first differing field), ``OUT/data/`` (simulated once unless ``[data] dir``),
``OUT/runs/{method}_{context}_s{seed}/`` (checkpoints, evaluation, ``done.json``), ``OUT/results.csv``,
``OUT/summary.md`` and ``OUT/figures/``. Killed and restarted, finished runs (with ``done.json``) are skipped,
unfinished ones resume from their checkpoints, and rows of unfinished runs are dropped before they are re-run.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ltsgns_pyro.experiment.config import LTSGNS, ExperimentConfig
from ltsgns_pyro.experiment.methods import Cell, run_method
from ltsgns_pyro.experiment.results import append_results, keep_runs, write_text_atomic

DONE = "done.json"
FROZEN = "experiment.json"


def _first_difference(a: Any, b: Any, path: str = "") -> str | None:
    """Dotted path of the first field where two JSON-like values differ (None if equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d is not None:
                return d
        return None
    return None if a == b else (path or "<root>")


def check_frozen_config(cfg: ExperimentConfig, out: Path) -> None:
    """Write ``OUT/experiment.json`` on the first run; refuse a later run of another config into ``OUT``
    (finished cells would be skipped and their rows mixed with the new config's)."""
    now = json.loads(json.dumps(asdict(cfg), default=str))
    path = out / FROZEN
    if not path.exists():
        write_text_atomic(path, json.dumps(now, indent=1, sort_keys=True) + "\n")
        return
    field = _first_difference(json.loads(path.read_text()), now)
    if field is not None:
        raise ValueError(
            f"{out} holds an experiment run with another config (field {field!r} differs from {path}); "
            "use another --out or restore the config"
        )


def grid(cfg: ExperimentConfig) -> list[Cell]:
    """The runs in order: per seed, LTS-GNS per context type, then each baseline."""
    cells = []
    for seed in cfg.seeds:
        for m in cfg.methods:
            types = cfg.context_types if m == LTSGNS else ("none",)
            cells += [Cell(m, seed, t) for t in types]
    return cells


def ensure_data(cfg: ExperimentConfig, out: Path, progress: bool) -> Path:
    """The data folder: ``[data] dir`` if given, else ``OUT/data`` simulated once (files written atomically)."""
    if cfg.data.dir:
        return Path(cfg.data.dir)
    from ltsgns_pyro.data.generate import generate_dataset

    d = out / "data"
    if not all((d / f"{cfg.task}_{s}.h5").exists() for s in ("train", "val", "test")):
        generate_dataset(cfg.task, d, sizes=cfg.data.sizes, seed=cfg.data.seed, workers=cfg.data.workers,
                         progress=progress)
    return d


def run_experiment(
    cfg: ExperimentConfig,
    out_dir: str | os.PathLike,
    progress: bool = False,
    log: Callable[[str], None] = print,
    summarize: bool = True,
) -> Path:
    """Run every cell of the grid not yet done, then write the summary and figures; returns ``results.csv``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    check_frozen_config(cfg, out)
    results = out / "results.csv"
    runs = out / "runs"
    cells = grid(cfg)
    done = {c.key for c in cells if (runs / c.key / DONE).exists()}
    dropped = keep_runs(results, done)
    if dropped:
        log(f"dropped {dropped} rows of unfinished runs from {results}")
    data = ensure_data(cfg, out, progress)
    for i, cell in enumerate(cells):
        run_dir = runs / cell.key
        if cell.key in done:
            log(f"[{i + 1}/{len(cells)}] {cell.key}: done, skipped")
            continue
        t0 = time.perf_counter()
        log(f"[{i + 1}/{len(cells)}] {cell.key}: {'resuming' if run_dir.exists() else 'starting'}")
        rows = run_method(cfg, cell, data, run_dir, progress=progress)
        append_results(results, rows)
        write_text_atomic(run_dir / DONE, json.dumps({"rows": len(rows), "wall_s": time.perf_counter() - t0}) + "\n")
        done.add(cell.key)
    if summarize:
        from ltsgns_pyro.experiment.summary import write_summary

        write_summary(results, out, cfg.task, split=cfg.split, data_dir=data)
    return results
