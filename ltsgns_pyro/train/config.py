"""Run configuration: frozen typed dataclasses, TOML files and named presets (docs/spec.md §7, paper appendix table).

A run config has four sections, each a frozen dataclass; a TOML file has the same tables::

    [model]  # ModelConfig fields (ltsgns_pyro.model): latent, num_blocks, repeats, decoder_hidden, ...
    [data]   # task, context type, auxiliary tasks per trajectory, batch cost, context range, resampling
    [train]  # epochs, batches per epoch, lr, σ_train, σ_infer, z samples, SEMTRUX variant, validation
    [eval]   # test-time inference: iterations, SEMTRUX variant, context sizes, samples

Unknown keys (or tables) are an error naming the key and the file; a bad value is an error naming the field.
A file may start from a preset (``preset = "plate-cpu"`` at top level) and override single fields.

Presets: ``plate-paper`` / ``tissue-paper`` are the paper's table (500 batches per epoch, 1000 epochs, H = 128,
decoder 128 / 256, 5 blocks × 2 repeats, lr 5e-4, σ 0.01, 32 z samples, K = 3, KL bound 0.01, 10 basis
functions, 30 auxiliary tasks, batch cost 60 / 300); ``plate-cpu`` / ``tissue-cpu`` are sized for a 2-core
laptop; ``plate-tiny`` is the main job's (``ltsgns run``) few-minute model.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from ltsgns_pyro.model import ModelConfig

SEMTRUX_VARIANTS = ("SEMTRUX", "SEMTRUX_FIXED", "SAMTRUX", "SEMTRUX_STATIC")


def _check(cls_name: str, checks: dict[str, bool]) -> None:
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise ValueError(f"{cls_name}: invalid value, need {'; '.join(bad)}")


@dataclass(frozen=True)
class DataConfig:
    """What tasks are made from the data (docs/spec.md §2).

    Attributes:
        task: ``"plate"`` or ``"tissue"`` (files ``DIR/{task}_{split}.h5``).
        context: ``"mesh"`` or ``"pointcloud"`` context during training.
        num_anchors: auxiliary tasks per training trajectory (anchors 0..num_anchors-1; paper 30).
        batch_cost: batch size = floor(batch_cost / (0.8 + 0.2·C)) (paper: plate 60, tissue 300).
        context_min, context_max: C ~ U{min..max} per training batch (paper 1..29).
        resample: redraw context sets every epoch (False: one fixed draw per task, as the reference).
        max_train_trajectories: use only the first n training trajectories (0 = all).
        max_val_trajectories: validation trajectories used for the validation MSE (0 = all).
        dtype: ``"float32"`` or ``"float64"``.
    """

    task: str = "plate"
    context: str = "mesh"
    num_anchors: int = 30
    batch_cost: float = 60.0
    context_min: int = 1
    context_max: int = 29
    resample: bool = True
    max_train_trajectories: int = 0
    max_val_trajectories: int = 0
    dtype: str = "float32"

    def __post_init__(self) -> None:
        _check(
            "DataConfig",
            {
                "task in {'plate', 'tissue'}": self.task in ("plate", "tissue"),
                "context in {'mesh', 'pointcloud'}": self.context in ("mesh", "pointcloud"),
                "num_anchors >= 1": self.num_anchors >= 1,
                "batch_cost > 0": self.batch_cost > 0,
                "1 <= context_min <= context_max": 1 <= self.context_min <= self.context_max,
                "max_train_trajectories >= 0": self.max_train_trajectories >= 0,
                "max_val_trajectories >= 0": self.max_val_trajectories >= 0,
                "dtype in {'float32', 'float64'}": self.dtype in ("float32", "float64"),
            },
        )


@dataclass(frozen=True)
class TrainConfig:
    """The meta-training loop (docs/spec.md §7, paper §4.2).

    Attributes:
        epochs: number of epochs.
        batches_per_epoch: θ steps per epoch (paper 500); 0 = one pass over all auxiliary tasks.
        lr: Adam learning rate on θ (paper 5e-4).
        sigma_train: σ of the Gaussian likelihood in the θ loss (reference code: 1.0).
        sigma_infer: σ of the likelihood SEMTRUX uses on the training tasks' posteriors (paper 0.01).
        z_samples: samples z ~ q (detached) per task in the θ loss (paper 32).
        semtrux_variant: SEMTRUX variant for the training tasks (reference: SEMTRUX_FIXED, ε = 0.01).
        semtrux_iters: SEMTRUX iterations per θ step (reference 1).
        samples_per_component: SEMTRUX samples per component (docs/spec.md §6: 20–40).
        num_components: K, mixture components per task (paper 3).
        kl_bound: the (initial) KL trust-region bound ε (paper 0.01).
        theta_step: ``"manual"`` (encoder shared with SEMTRUX) or ``"svi"`` (Pyro ``Trace_ELBO`` loss on a
            σ-rescaled model; the same gradient, see :mod:`ltsgns_pyro.train.step`).
        grad_clip: clip the θ gradient norm to this value (0 = no clipping).
        validate_every: validate every k epochs (0 = never); the last epoch always validates.
        val_context: C of the validation tasks (issue: 5).
        val_iters: SEMTRUX iterations of the fresh test-time inference in validation.
        checkpoint_every_steps: also write the checkpoint every n θ steps inside an epoch (0 = epoch ends only).
        max_wall_s: training budget in seconds of θ steps (SEMTRUX updates, batch assembly and the θ update,
            summed over resumes; validation and checkpoints not counted, as for the baselines' ``max_wall_s``):
            training stops after the first step that exhausts it, validates and writes the checkpoints; 0 = none.
        budget_clock: what ``max_wall_s`` counts: ``"wall"`` (elapsed time) or ``"cpu"`` (the process's CPU time:
            for single-threaded runs on a shared machine, the time the run would take on a core of its own,
            so that runs that shared the machine with other work still get equal budgets).
        max_steps: stop after this many θ steps in all (over resumes; 0 = none). A step budget makes a run
            reproducible whatever else the machine does; like ``epochs`` it may grow on resume. A run stopped by it
            validates once at the stop only when ``validate_every > 0``.
    """

    epochs: int = 1000
    batches_per_epoch: int = 500
    lr: float = 5e-4
    sigma_train: float = 1.0
    sigma_infer: float = 0.01
    z_samples: int = 32
    semtrux_variant: str = "SEMTRUX_FIXED"
    semtrux_iters: int = 1
    samples_per_component: int = 40
    num_components: int = 3
    kl_bound: float = 0.01
    theta_step: str = "manual"
    grad_clip: float = 0.0
    validate_every: int = 10
    val_context: int = 5
    val_iters: int = 100
    checkpoint_every_steps: int = 0
    max_wall_s: float = 0.0
    budget_clock: str = "wall"
    max_steps: int = 0

    def __post_init__(self) -> None:
        _check(
            "TrainConfig",
            {
                "epochs >= 1": self.epochs >= 1,
                "batches_per_epoch >= 0": self.batches_per_epoch >= 0,
                "lr > 0": self.lr > 0,
                "sigma_train > 0": self.sigma_train > 0,
                "sigma_infer > 0": self.sigma_infer > 0,
                "z_samples >= 1": self.z_samples >= 1,
                f"semtrux_variant in {SEMTRUX_VARIANTS}": self.semtrux_variant in SEMTRUX_VARIANTS,
                "semtrux_iters >= 1": self.semtrux_iters >= 1,
                "samples_per_component >= 2": self.samples_per_component >= 2,
                "num_components >= 1": self.num_components >= 1,
                "kl_bound > 0": self.kl_bound > 0,
                "theta_step in {'manual', 'svi'}": self.theta_step in ("manual", "svi"),
                "grad_clip >= 0": self.grad_clip >= 0,
                "validate_every >= 0": self.validate_every >= 0,
                "val_context >= 1": self.val_context >= 1,
                "val_iters >= 1": self.val_iters >= 1,
                "checkpoint_every_steps >= 0": self.checkpoint_every_steps >= 0,
                "max_wall_s >= 0 and finite": 0 <= self.max_wall_s < math.inf,
                "budget_clock in {'wall', 'cpu'}": self.budget_clock in ("wall", "cpu"),
                "max_steps >= 0": self.max_steps >= 0,
            },
        )


@dataclass(frozen=True)
class EvalConfig:
    """Test-time inference and metrics (docs/spec.md §7).

    Attributes:
        iters: SEMTRUX iterations from fresh prior mixtures (reference 100–200).
        semtrux_variant: SEMTRUX variant at test time (adaptive ε by default).
        samples_per_component: SEMTRUX samples per component at test time.
        sigma: σ of the likelihood at test time (paper 0.01).
        contexts: context sizes C evaluated.
        samples: S samples for the posterior-predictive mean.
        calibration_samples: draws for the predictive spread and the 90 % interval (199: nominal coverage
            exactly 0.9; fewer than 19 leave the coverage undefined, NaN).
        batch_size: test tasks per inference batch.
        start: where test-time inference starts: ``"prior"`` (fresh mixtures from the prior) or ``"library"``
            (the training posteriors that explain each task's context best, probed against the prior start and
            falling back to it per task; docs/adaptation.md).
        stop_rule, stop_window, stop_rel_tol: a SEMTRUX stopping rule (``"none"``, ``"elbo"``, ``"mixture"``) that
            makes ``iters`` an upper bound, its window and relative tolerance (``inference.semtrux.stopping``).
    """

    iters: int = 100
    semtrux_variant: str = "SEMTRUX"
    samples_per_component: int = 40
    sigma: float = 0.01
    contexts: tuple[int, ...] = (1, 5, 10, 20, 30)
    samples: int = 1
    calibration_samples: int = 199
    batch_size: int = 16
    start: str = "prior"
    stop_rule: str = "none"
    stop_window: int = 10
    stop_rel_tol: float = 3e-3

    def __post_init__(self) -> None:
        object.__setattr__(self, "contexts", tuple(int(c) for c in self.contexts))
        _check(
            "EvalConfig",
            {
                "iters >= 0": self.iters >= 0,
                f"semtrux_variant in {SEMTRUX_VARIANTS}": self.semtrux_variant in SEMTRUX_VARIANTS,
                "samples_per_component >= 2": self.samples_per_component >= 2,
                "sigma > 0": self.sigma > 0,
                "contexts non-empty, each >= 1": bool(self.contexts) and min(self.contexts) >= 1,
                "samples >= 1": self.samples >= 1,
                "calibration_samples >= 2": self.calibration_samples >= 2,
                "batch_size >= 1": self.batch_size >= 1,
                "start in {'prior', 'library'}": self.start in ("prior", "library"),
                "stop_rule in {'none', 'elbo', 'mixture'}": self.stop_rule in ("none", "elbo", "mixture"),
                "stop_window >= 2": self.stop_window >= 2,
                "stop_rel_tol >= 0": self.stop_rel_tol >= 0,
            },
        )


@dataclass(frozen=True)
class RunConfig:
    """A whole run: model, data, training and evaluation sections (each frozen)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (tuples as lists), the form stored in checkpoints and ``config.json``."""
        out = {}
        for f in fields(self):
            sec = dataclasses.asdict(getattr(self, f.name))
            out[f.name] = {k: list(v) if isinstance(v, tuple) else v for k, v in sec.items()}
        return out

    def fingerprint(self) -> str:
        """Short SHA-256 of the canonical JSON form."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def to_toml(self) -> str:
        """The config as a TOML document that :func:`load_config` reads back to an equal config."""
        lines = []
        for sec, values in self.to_dict().items():
            lines.append(f"[{sec}]")
            for k, v in values.items():
                lines.append(f"{k} = {_toml_value(v)}")
            lines.append("")
        return "\n".join(lines)


_SECTIONS = {"model": ModelConfig, "data": DataConfig, "train": TrainConfig, "eval": EvalConfig}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def _coerce(cls: type, name: str, value: Any, source: str) -> Any:
    """Check a TOML value against the field's declared type (int promoted to float; lists to tuples)."""
    ftype = {f.name: f.type for f in fields(cls)}[name]
    ftype = ftype if isinstance(ftype, str) else getattr(ftype, "__name__", str(ftype))
    where = f"{cls.__name__}.{name} in {source}"
    if ftype == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true/false, got {value!r}")
    elif ftype == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
    elif ftype == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        value = float(value)
    elif ftype == "str":
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
    elif ftype.startswith("tuple"):
        if not isinstance(value, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in value):
            raise ValueError(f"{where}: expected a list of integers, got {value!r}")
        value = tuple(value)
    return value


def config_from_dict(doc: dict[str, Any], source: str = "<dict>", base: RunConfig | None = None) -> RunConfig:
    """Build a :class:`RunConfig` from nested tables; unknown tables or keys raise naming key and ``source``."""
    doc = dict(doc)
    if "preset" in doc:
        if base is not None:
            raise ValueError(f"{source}: 'preset' given twice")
        base = preset(str(doc.pop("preset")))
    cfg = base if base is not None else RunConfig()
    for sec, values in doc.items():
        if sec not in _SECTIONS:
            raise ValueError(f"{source}: unknown key {sec!r} (known tables: {sorted(_SECTIONS)}, or 'preset')")
        if not isinstance(values, dict):
            raise ValueError(f"{source}: {sec!r} must be a table")
        cls = _SECTIONS[sec]
        known = {f.name for f in fields(cls)}
        for k in values:
            if k not in known:
                raise ValueError(f"{source}: unknown key {sec}.{k!r} (known: {sorted(known)})")
        current = getattr(cfg, sec)
        kwargs = {k: _coerce(cls, k, v, source) for k, v in values.items()}
        try:
            cfg = replace(cfg, **{sec: replace(current, **kwargs)})
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None
    return cfg


def load_config(path: str | Path) -> RunConfig:
    """Read a TOML run config (see the module docstring); errors name the file."""
    from ltsgns_pyro.baselines.config import read_toml

    return config_from_dict(read_toml(path), str(path))


def _paper(task: str) -> RunConfig:
    return RunConfig(
        model=ModelConfig.for_family(  # decoder width from the family (128 plate, 256 tissue)
            task, latent=128, num_blocks=5, repeats=2, z_dim=8, num_basis=10, sigma=0.01
        ),
        data=DataConfig(task=task, num_anchors=30, batch_cost=60.0 if task == "plate" else 300.0),
        train=TrainConfig(epochs=1000, batches_per_epoch=500, lr=5e-4, z_samples=32, num_components=3, kl_bound=0.01),
        eval=EvalConfig(iters=100),
    )


def _cpu(task: str) -> RunConfig:
    """Sized for a 2-core laptop: a smaller MPN, few anchors per trajectory (so that every training task's
    posterior is updated often), 3 adaptive SEMTRUX iterations per θ step instead of 1 fixed-ε one; the decoder's
    initial weight/goal outputs × 0.01 (untrained predictions near the anchor state, not displacements of order one).
    Its length is the wall-time budget every ``*-cpu`` method gets (30 min plate, 60 min tissue of θ-step
    time; ``epochs`` is only an upper bound)."""
    plate = task == "plate"
    return RunConfig(
        model=ModelConfig.cpu(),
        data=DataConfig(
            task=task, num_anchors=5, batch_cost=30.0 if plate else 20.0, max_train_trajectories=60,
            max_val_trajectories=10,
        ),
        train=TrainConfig(
            epochs=1000, batches_per_epoch=60, lr=1e-3, samples_per_component=10,
            semtrux_variant="SEMTRUX", semtrux_iters=3, kl_bound=0.05, validate_every=5, val_iters=50,
            max_wall_s=1800.0 if plate else 3600.0,
        ),
        eval=EvalConfig(iters=100, samples_per_component=20),
    )


def _tiny() -> RunConfig:
    """The main job's model (``ltsgns run``): a few minutes on 2 cores. One SEMTRUX iteration per θ step at a higher
    learning rate spends the job's time on more θ steps (SEMTRUX is most of a step's cost), validation runs three
    times and evaluation runs 40 test-time iterations; the comparison of the variants is in benchmarks/RESULTS.md."""
    return RunConfig(
        model=ModelConfig(
            latent=32, num_blocks=2, repeats=1, decoder_hidden=32, num_basis=10, sigma=0.01, decoder_init_scale=0.01
        ),
        data=DataConfig(task="plate", num_anchors=3, batch_cost=20.0, max_val_trajectories=4),
        train=TrainConfig(
            epochs=30, batches_per_epoch=40, lr=3e-3, samples_per_component=10, semtrux_variant="SEMTRUX",
            semtrux_iters=1, kl_bound=0.05, validate_every=10, val_iters=30,
        ),
        eval=EvalConfig(iters=40, samples_per_component=10, contexts=(1, 5, 10)),
    )


PRESETS = {
    "plate-paper": lambda: _paper("plate"),
    "tissue-paper": lambda: _paper("tissue"),
    "plate-cpu": lambda: _cpu("plate"),
    "tissue-cpu": lambda: _cpu("tissue"),
    "plate-tiny": _tiny,
}


def preset(name: str) -> RunConfig:
    """A named preset (see :data:`PRESETS`)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name]()
