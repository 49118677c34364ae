"""Experiment grids (docs/spec.md §0 top layer, §7, §8): one frozen typed config read from one TOML file.

A file looks like::

    task = "plate"
    methods = ["ltsgns", "mgn", "mgn-m", "mgn-mp"]
    context_types = ["mesh", "pointcloud"]   # LTS-GNS context types (baselines use no context)
    seeds = [0, 1, 2]
    contexts = [1, 5, 10, 20, 30]
    split = "test"

    [data]          # simulated once into OUT/data (or an existing folder: dir = "...")
    sizes = [60, 10, 20]
    seed = 0

    [ltsgns]        # a run config (ltsgns_pyro.train.config): preset and per-table overrides
    preset = "plate-cpu"
    [ltsgns.train]
    epochs = 20

    [baselines]     # baseline presets {method}-{task}-{size}; 0 keeps the preset's value
    size = "cpu"
    num_steps = 0

Unknown keys are an error naming the key and the file; bad values an error naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ltsgns_pyro.baselines.config import read_toml
from ltsgns_pyro.train.config import RunConfig, config_from_dict

LTSGNS = "ltsgns"
BASELINES = ("mgn", "mgn-m", "mgn-mp")
ALL_METHODS = (LTSGNS, *BASELINES)
CONTEXT_TYPES = ("mesh", "pointcloud")


def _bad(where: str, need: str, got: Any) -> ValueError:
    return ValueError(f"{where}: expected {need}, got {got!r}")


@dataclass(frozen=True)
class DataSpec:
    """Where the grid's data comes from.

    Attributes:
        sizes: train, val, test trajectories simulated into ``OUT/data`` (when ``dir`` is empty).
        seed: base seed of the simulation.
        dir: an existing data folder to use instead (relative paths are relative to the TOML file).
        workers: simulation worker processes.
    """

    sizes: tuple[int, int, int] = (60, 10, 20)
    seed: int = 0
    dir: str = ""
    workers: int = 2

    def __post_init__(self) -> None:
        if len(self.sizes) != 3 or min(self.sizes) < 1:
            raise ValueError(f"DataSpec.sizes: need three integers >= 1 (train, val, test), got {self.sizes}")
        if self.workers < 1:
            raise ValueError(f"DataSpec.workers: need >= 1, got {self.workers}")


@dataclass(frozen=True)
class BaselineSpec:
    """Baseline runs: preset ``{method}-{task}-{size}`` with the seed of the grid.

    Attributes:
        size: ``"paper"``, ``"cpu"`` or ``"tiny"``.
        num_steps: optimiser steps (0 = the preset's).
        max_wall_s: training wall-time budget in seconds (0 = the preset's).
        batch_size: evaluation batch (test trajectories per rollout call).
    """

    size: str = "cpu"
    num_steps: int = 0
    max_wall_s: float = 0.0
    batch_size: int = 8

    def __post_init__(self) -> None:
        if self.size not in ("paper", "cpu", "tiny"):
            raise ValueError(f"BaselineSpec.size: need 'paper', 'cpu' or 'tiny', got {self.size!r}")
        if self.num_steps < 0 or self.max_wall_s < 0 or self.batch_size < 1:
            raise ValueError("BaselineSpec: need num_steps >= 0, max_wall_s >= 0, batch_size >= 1")


@dataclass(frozen=True)
class ProtocolSpec:
    """The claims protocol (:mod:`ltsgns_pyro.experiment.protocol`, docs/claims_protocol.md): step budgets, one network,
    the same tuning, checkpoint and evaluation rules for every method.

    Attributes:
        steps_ltsgns, steps_mgn, steps_mgn_m, steps_mgn_mp: θ-step budget per method (equal CPU time on one core).
        step_cost_ms: the measured CPU milliseconds per step the budgets were derived from (ltsgns, mgn, mgn-m,
            mgn-mp), recorded beside them.
        cpu_minutes: the CPU budget the step counts stand for.
        validations: validations per budget (every ``steps // validations`` steps).
        val_trajectories: validation trajectories (the first n of the split).
        lrs: learning-rate candidates; mgn_noise: MGN / MGN(M) training-noise σ candidates (a single candidate
            of both is used without tuning runs, and without the sanity gate, which reads them).
        tune_fraction, tune_seed: tuning runs train ``tune_fraction`` of the budget with this seed.
        latent, num_blocks, repeats, decoder_hidden: the network of every method (0 keeps each method's own).
        decoder_init_scale: initial decoder output scale of LTS-GNS and MGN(MP).
        num_anchors: training anchors per trajectory of LTS-GNS and MGN(MP).
        checkpoint_every: θ steps between training checkpoints.
        eval_iters: test-time SEMTRUX iterations; calibration_samples: predictive draws for the intervals;
            pp_samples: draws of the posterior-predictive mean.
        pointcloud_trajectories: test trajectories evaluated with point-cloud context (0 = all).
        scaling, scaling_methods: extra budget multiples evaluated for ``tune_seed`` of these methods;
            scaling_contexts: the C of those extra evaluations (mesh context only; the whole grid at 1×).
        sanity_gate: refuse a method's grid runs unless its tuned run beats "nothing moves" on validation (off
            only for smoke runs too short to learn anything).
    """

    steps_ltsgns: int = 1
    steps_mgn: int = 1
    steps_mgn_m: int = 1
    steps_mgn_mp: int = 1
    step_cost_ms: tuple[float, ...] = ()
    cpu_minutes: float = 30.0
    validations: int = 10
    val_trajectories: int = 20
    lrs: tuple[float, ...] = (5e-4, 1e-3, 2e-3)
    mgn_noise: tuple[float, ...] = (1e-2, 3e-3, 1e-3)
    tune_fraction: float = 1 / 3
    tune_seed: int = 0
    latent: int = 64
    num_blocks: int = 3
    repeats: int = 1
    decoder_hidden: int = 128
    decoder_init_scale: float = 0.01
    num_anchors: int = 5
    checkpoint_every: int = 100
    eval_iters: int = 100
    calibration_samples: int = 199
    pp_samples: int = 16
    pointcloud_trajectories: int = 60
    scaling: tuple[float, ...] = (0.5, 2.0)
    scaling_methods: tuple[str, ...] = ("ltsgns", "mgn", "mgn-m")
    scaling_contexts: tuple[int, ...] = (1, 10)
    sanity_gate: bool = True

    def __post_init__(self) -> None:
        checks = {
            "steps_* >= 1": min(self.steps_ltsgns, self.steps_mgn, self.steps_mgn_m, self.steps_mgn_mp) >= 1,
            "validations >= 1": self.validations >= 1,
            "val_trajectories >= 1": self.val_trajectories >= 1,
            "lrs non-empty, each > 0": bool(self.lrs) and min(self.lrs) > 0,
            "mgn_noise non-empty, each >= 0": bool(self.mgn_noise) and min(self.mgn_noise) >= 0,
            "0 < tune_fraction <= 1": 0 < self.tune_fraction <= 1,
            "latent, num_blocks, repeats, decoder_hidden >= 0":
                min(self.latent, self.num_blocks, self.repeats, self.decoder_hidden) >= 0,
            "decoder_init_scale > 0": self.decoder_init_scale > 0,
            "num_anchors >= 1": self.num_anchors >= 1,
            "checkpoint_every >= 1": self.checkpoint_every >= 1,
            "eval_iters >= 0": self.eval_iters >= 0,
            "calibration_samples >= 19": self.calibration_samples >= 19,
            "pp_samples >= 16": self.pp_samples >= 16,
            "pointcloud_trajectories >= 0": self.pointcloud_trajectories >= 0,
            "scaling: each > 0": all(x > 0 for x in self.scaling),
            f"scaling_methods from {ALL_METHODS}": set(self.scaling_methods) <= set(ALL_METHODS),
            "scaling_contexts non-empty, each >= 1": bool(self.scaling_contexts) and min(self.scaling_contexts) >= 1,
            "step_cost_ms: empty or 4 values": len(self.step_cost_ms) in (0, 4),
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"ProtocolSpec: invalid value, need {'; '.join(bad)}")


@dataclass(frozen=True)
class ExperimentConfig:
    """A grid of (method, seed, context type) runs (docs/spec.md §7: mean ± std over seeds, C ∈ contexts).

    Attributes:
        task: ``"plate"`` or ``"tissue"``.
        methods: subset of ``ltsgns``, ``mgn``, ``mgn-m``, ``mgn-mp``.
        context_types: LTS-GNS context types (``mesh``, ``pointcloud``), used for training and evaluation.
        seeds: training/evaluation seeds.
        contexts: context sizes C evaluated.
        split: evaluation split.
        data, ltsgns, baselines: the sections above; ``ltsgns`` is a full :class:`RunConfig`.
        protocol: the claims protocol (:class:`ProtocolSpec`, a ``[protocol]`` table); with it the grid runs
            :mod:`ltsgns_pyro.experiment.protocol` (step budgets, tuning, best-validation checkpoints).
        train_wall_s: one training budget for every method, in seconds of optimiser-step time (LTS-GNS
            ``train.max_wall_s``, the baselines' ``max_wall_s``), so that the comparison is at equal cost;
            0 = each method's own config. It replaces LTS-GNS's ``train.max_wall_s``; not with
            ``baselines.max_wall_s``.
        budget_clock: what ``train_wall_s`` counts, ``"wall"`` or ``"cpu"`` (process CPU time; see
            :class:`ltsgns_pyro.train.config.TrainConfig`).
    """

    task: str = "plate"
    methods: tuple[str, ...] = ALL_METHODS
    context_types: tuple[str, ...] = CONTEXT_TYPES
    seeds: tuple[int, ...] = (0, 1, 2)
    contexts: tuple[int, ...] = (1, 5, 10, 20, 30)
    split: str = "test"
    data: DataSpec = field(default_factory=DataSpec)
    ltsgns: RunConfig = field(default_factory=RunConfig)
    baselines: BaselineSpec = field(default_factory=BaselineSpec)
    train_wall_s: float = 0.0
    budget_clock: str = "wall"
    protocol: ProtocolSpec | None = None

    def __post_init__(self) -> None:
        checks = {
            "task in {'plate', 'tissue'}": self.task in ("plate", "tissue"),
            f"methods non-empty, unique, from {ALL_METHODS}": bool(self.methods)
            and len(set(self.methods)) == len(self.methods) and set(self.methods) <= set(ALL_METHODS),
            f"context_types non-empty, from {CONTEXT_TYPES}": bool(self.context_types)
            and set(self.context_types) <= set(CONTEXT_TYPES),
            "seeds non-empty and unique": bool(self.seeds) and len(set(self.seeds)) == len(self.seeds),
            "contexts non-empty, each >= 1": bool(self.contexts) and min(self.contexts) >= 1,
            "split in {'train', 'val', 'test'}": self.split in ("train", "val", "test"),
            "ltsgns.data.task == task": self.ltsgns.data.task == self.task,
            "budget_clock in {'wall', 'cpu'}": self.budget_clock in ("wall", "cpu"),
            "train_wall_s >= 0 and finite": 0 <= self.train_wall_s < float("inf"),
            "train_wall_s or baselines.max_wall_s, not both": not (self.train_wall_s and self.baselines.max_wall_s),
            "no train_wall_s with a [protocol] (its budgets are step counts)":
                not (self.protocol and self.train_wall_s),
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"ExperimentConfig: invalid value, need {'; '.join(bad)}")


def _strict(cls: type, values: dict[str, Any], where: str) -> dict[str, Any]:
    """Check keys and value types of one table against a dataclass's fields."""
    known = {f.name: f.type for f in fields(cls)}
    out = {}
    for k, v in values.items():
        if k not in known:
            raise ValueError(f"{where}: unknown key {k!r} (known: {sorted(known)})")
        t = known[k] if isinstance(known[k], str) else str(known[k])
        w = f"{cls.__name__}.{k} in {where}"
        if t.startswith("tuple[int"):
            if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                raise _bad(w, "a list of integers", v)
            v = tuple(v)
        elif t.startswith("tuple[float"):
            if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                raise _bad(w, "a list of numbers", v)
            v = tuple(float(x) for x in v)
        elif t.startswith("tuple[str"):
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise _bad(w, "a list of strings", v)
            v = tuple(v)
        elif t == "bool" and not isinstance(v, bool):
            raise _bad(w, "true or false", v)
        elif t == "int" and (isinstance(v, bool) or not isinstance(v, int)):
            raise _bad(w, "an integer", v)
        elif t == "float":
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise _bad(w, "a number", v)
            v = float(v)
        elif t == "str" and not isinstance(v, str):
            raise _bad(w, "a string", v)
        out[k] = v
    return out


def experiment_from_dict(doc: dict[str, Any], source: str = "<dict>") -> ExperimentConfig:
    """Build an :class:`ExperimentConfig` from a parsed TOML document; errors name key and ``source``."""
    doc = dict(doc)
    tables = {"data": DataSpec, "baselines": BaselineSpec, "protocol": ProtocolSpec}
    kwargs: dict[str, Any] = {}
    for name, cls in tables.items():
        if name in doc:
            values = doc.pop(name)
            if not isinstance(values, dict):
                raise ValueError(f"{source}: {name!r} must be a table")
            try:
                kwargs[name] = cls(**_strict(cls, values, f"{source} [{name}]"))
            except ValueError as e:
                raise ValueError(e if source in str(e) else f"{source}: {e}") from None
    if "ltsgns" in doc:
        values = doc.pop("ltsgns")
        if not isinstance(values, dict):
            raise ValueError(f"{source}: 'ltsgns' must be a table")
        kwargs["ltsgns"] = config_from_dict(values, f"{source} [ltsgns]")
    scalars = {f.name for f in fields(ExperimentConfig)} - set(tables) - {"ltsgns"}
    for k in doc:
        if k not in scalars:
            raise ValueError(f"{source}: unknown key {k!r} (known: {sorted(scalars | set(tables) | {'ltsgns'})})")
    kwargs.update(_strict(ExperimentConfig, doc, source))
    try:
        return ExperimentConfig(**kwargs)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None


def load_experiment(path: str | Path) -> ExperimentConfig:
    """Read an experiment TOML file; a relative ``[data] dir`` is resolved against the file's folder."""
    path = Path(path)
    doc = read_toml(path, "experiment")
    cfg = experiment_from_dict(doc, str(path))
    if cfg.data.dir and not Path(cfg.data.dir).is_absolute():
        from dataclasses import replace

        cfg = replace(cfg, data=replace(cfg.data, dir=str((path.parent / cfg.data.dir).resolve())))
    return cfg
