"""Meta-training (SPEC §7): run configs and presets, the θ step, checkpoints, the training loop."""

from ltsgns_pyro.train.config import PRESETS, DataConfig, EvalConfig, RunConfig, TrainConfig, load_config, preset
from ltsgns_pyro.train.loop import TrainResult, load_run, train
from ltsgns_pyro.train.step import DivergenceError, theta_step

__all__ = [
    "PRESETS",
    "DataConfig",
    "DivergenceError",
    "EvalConfig",
    "RunConfig",
    "TrainConfig",
    "TrainResult",
    "load_config",
    "load_run",
    "preset",
    "theta_step",
    "train",
]
