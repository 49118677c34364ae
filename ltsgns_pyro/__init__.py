"""LTS-GNS on Pyro: Latent Task-Specific Graph Network Simulators (docs/spec.md, docs/architecture.md).

The public API, one name per step of a user's work (README "Python in five steps"):

* data: :func:`generate_dataset` (simulate the train/val/test splits), :class:`TrajectoryFile` (read one),
  :class:`TaskSet` (meta-learning tasks and batches of a split);
* training: :func:`preset` (a named :class:`~ltsgns_pyro.train.RunConfig`), :func:`train`;
* a trained run: :func:`pretrained` (the small plate model shipped with the package), :func:`load_run`
  (model, config and tasks in one call), :func:`infer_latent` (the fitted GMM
  posterior over z of tasks from their context frames, the guide exposed), :func:`predict` (posterior-predictive
  trajectories with their spread), :func:`evaluate_run` (``ltsgns evaluate``: metrics, ``eval.csv``, figures).

Names are imported on first use, so ``import ltsgns_pyro`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: public name -> module (or (module, name there)) it is imported from on first use
_EXPORTS: dict[str, str | tuple[str, str]] = {
    "generate_dataset": "ltsgns_pyro.data.generate",
    "TrajectoryFile": "ltsgns_pyro.data.hdf5",
    "TaskSet": "ltsgns_pyro.tasks",
    "TaskBatch": "ltsgns_pyro.tasks",
    "preset": "ltsgns_pyro.train.config",
    "RunConfig": "ltsgns_pyro.train.config",
    "train": ("ltsgns_pyro.train", ""),  # the package, callable as train.loop.train (see its __init__)
    "evaluate_run": "ltsgns_pyro.train.evaluation",
    "load_run": "ltsgns_pyro.api",
    "infer_latent": "ltsgns_pyro.api",
    "predict": "ltsgns_pyro.api",
    "LoadedRun": "ltsgns_pyro.api",
    "LatentPosterior": "ltsgns_pyro.api",
    "PredictiveTrajectories": "ltsgns_pyro.api",
    "pretrained": "ltsgns_pyro.api",
    "Pretrained": "ltsgns_pyro.api",
    # configs
    "ModelConfig": "ltsgns_pyro.model",
    "DataConfig": "ltsgns_pyro.train.config",
    "TrainConfig": "ltsgns_pyro.train.config",
    "EvalConfig": "ltsgns_pyro.train.config",
    "load_config": "ltsgns_pyro.train.config",
    "semtrux_config": "ltsgns_pyro.train.components",
    # pictures
    "plot_frames": "ltsgns_pyro.viz.plot",
    "save_figure": "ltsgns_pyro.viz.plot",
    "plot_prediction": "ltsgns_pyro.evaluate.figures",
    # the trained model's task posteriors as an `inference.compare` problem (docs/inference.md)
    "task_posterior_model": "ltsgns_pyro.evaluate.posterior_problem",
    "posterior_rollout_metrics": "ltsgns_pyro.evaluate.posterior_problem",
    "semtrux_options": "ltsgns_pyro.evaluate.posterior_problem",
    # experiment grids (docs/experiments.md)
    "run_experiment": "ltsgns_pyro.experiment",
    "load_experiment": "ltsgns_pyro.experiment",
    "read_results": "ltsgns_pyro.experiment",
    "aggregate_results": ("ltsgns_pyro.experiment.summary", "aggregate"),
    "claims": "ltsgns_pyro.experiment.summary",
    "experiment_figures": ("ltsgns_pyro.experiment.summary", "write_figures"),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    where = _EXPORTS.get(name)
    if where is None:
        raise AttributeError(f"module 'ltsgns_pyro' has no attribute {name!r}")
    module, attr = (where, name) if isinstance(where, str) else where
    value = importlib.import_module(module)
    value = getattr(value, attr) if attr else value
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
