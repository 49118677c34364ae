"""Meta-training (docs/spec.md §7): run configs and presets, the θ step, checkpoints, the training loop; baseline runs
(``train_baseline_run``, ``ltsgns train --method mgn|mgn-m|mgn-mp``)."""

import inspect
import sys
import types
from typing import Any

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


class _CallablePackage(types.ModuleType):
    """``ltsgns_pyro.train`` is both this package and the public :func:`train` (``ltsgns_pyro.train(cfg, ...)``):
    the import system binds a subpackage to its parent's attribute, so the top-level name can only be the package;
    calling it calls :func:`ltsgns_pyro.train.loop.train`."""

    def __call__(self, *args: Any, **kwargs: Any) -> TrainResult:
        return train(*args, **kwargs)


sys.modules[__name__].__class__ = _CallablePackage
__signature__ = inspect.signature(train)
