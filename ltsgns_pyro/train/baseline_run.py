"""``ltsgns train --method mgn|mgn-m|mgn-mp`` (docs/spec.md §7): a baseline run folder with the rules of the LTS-GNS
runs.

A run folder ``RUN`` holds ``checkpoint.pt`` (atomic, :func:`ltsgns_pyro.baselines.train_baseline`),
``config.toml`` (the resolved config, readable by :func:`ltsgns_pyro.baselines.load_baseline_config`) and
``history.csv`` (loss per ``log_every`` steps). As for LTS-GNS, an existing run is continued only with
``resume=True``; a resume with another config field (other than ``num_steps`` / ``max_wall_s``) or another
training file is refused, naming it. The data are ``DIR/{task}_train.h5`` (normalised coordinates).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

from ltsgns_pyro.baselines import BaselineConfig, TrainResult, train_baseline
from ltsgns_pyro.baselines.train import CHECKPOINT_NAME
from ltsgns_pyro.data.hdf5 import TrajectoryFile
from ltsgns_pyro.train.components import split_path

BASELINE_METHODS = ("mgn", "mgn-m", "mgn-mp")


@dataclass
class BaselineRunResult:
    out_dir: Path
    steps: int
    wall_s: float
    last_loss: float


def _write_config(out: Path, cfg: BaselineConfig) -> None:
    tmp = out / "config.toml.tmp"
    tmp.write_text(cfg.to_toml())
    os.replace(tmp, out / "config.toml")


def is_baseline_run(run_dir: str | os.PathLike) -> bool:
    """True when ``run_dir`` holds a baseline checkpoint (``checkpoint.pt``) rather than LTS-GNS's ``last.pt``."""
    return (Path(run_dir) / CHECKPOINT_NAME).is_file()


def train_baseline_run(
    cfg: BaselineConfig,
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    seed: int | None = None,
    method: str | None = None,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
) -> BaselineRunResult:
    """Train the baseline ``cfg`` on ``DIR/{task}_train.h5`` into ``out_dir`` (``seed`` overrides ``cfg.seed``;
    ``method``, if given, must be ``cfg.method``)."""
    if method is not None and method != cfg.method:
        raise ValueError(f"--method {method} but the config is for method {cfg.method!r}")
    if seed is not None:
        cfg = replace(cfg, seed=seed)
    out = Path(out_dir)
    if (out / CHECKPOINT_NAME).exists() and not resume:
        raise ValueError(f"{out} already holds a run ({CHECKPOINT_NAME}); pass --resume to continue it or choose "
                         "another --out")
    if (out / "last.pt").exists():
        raise ValueError(f"{out} holds an LTS-GNS run (last.pt); choose another --out")
    trajs = list(TrajectoryFile(split_path(data_dir, cfg.task, "train")))
    out.mkdir(parents=True, exist_ok=True)
    if not (out / CHECKPOINT_NAME).exists():
        _write_config(out, cfg)  # a resume rewrites it only once train_baseline has accepted the config
    res: TrainResult = train_baseline(cfg, trajs, out_dir=out, resume=resume, device=device, progress=progress)
    _write_config(out, cfg)
    lines = ["step,loss,wall_s", *(f"{h['step']},{h['loss']:.6g},{h['wall_s']:.6g}" for h in res.history)]
    tmp = out / "history.csv.tmp"
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out / "history.csv")
    last = res.history[-1]["loss"] if res.history else float("nan")
    return BaselineRunResult(out, res.step, res.wall_s, last)
