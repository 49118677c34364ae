"""Meta-training (SPEC §7): run configs and presets, the θ step, checkpoints, the training loop; baseline runs
(``train_baseline_run``, ``ltsgns train --method mgn|mgn-m|mgn-mp``)."""

from ltsgns_pyro.train.baseline_run import BaselineRunResult, is_baseline_run, train_baseline_run
from ltsgns_pyro.train.config import PRESETS, DataConfig, EvalConfig, RunConfig, TrainConfig, load_config, preset
from ltsgns_pyro.train.loop import TrainResult, load_run, train
from ltsgns_pyro.train.step import DivergenceError, theta_step

__all__ = [
    "BaselineRunResult",
    "PRESETS",
    "DataConfig",
    "DivergenceError",
    "EvalConfig",
    "RunConfig",
    "TrainConfig",
    "TrainResult",
    "is_baseline_run",
    "load_config",
    "load_run",
    "preset",
    "theta_step",
    "train",
    "train_baseline_run",
]
