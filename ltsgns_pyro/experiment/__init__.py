"""Experiment grids (docs/spec.md §0 top layer): (method, seed, context type) runs from one TOML file, resumable,
with ``results.csv``, ``summary.md`` (the paper's claims, docs/spec.md §8) and the figures of the paper's
Figures 3–4; grids with a ``[protocol]`` table run the claims protocol (:mod:`.protocol`, docs/claims_protocol.md)."""

from ltsgns_pyro.experiment.config import (
    BaselineSpec,
    DataSpec,
    ExperimentConfig,
    experiment_from_dict,
    load_experiment,
)
from ltsgns_pyro.experiment.methods import RUNNERS, Cell, run_method
from ltsgns_pyro.experiment.results import COLUMNS, read_results
from ltsgns_pyro.experiment.runner import grid, run_experiment

__all__ = [
    "COLUMNS",
    "RUNNERS",
    "BaselineSpec",
    "Cell",
    "DataSpec",
    "ExperimentConfig",
    "experiment_from_dict",
    "grid",
    "load_experiment",
    "read_results",
    "run_experiment",
    "run_method",
]
