"""Typed, frozen configuration of the baselines and their named presets (docs/spec.md §7; paper App. Table).

A preset is ``"{method}-{task}-{size}"`` with method ``mgn | mgn-m | mgn-mp``, task a registered family
(``ltsgns_pyro.families``: ``plate | tissue``) and size:

* ``paper``: the paper's table — latent 128, 5 message-passing blocks (MGN: 1 repeat; MGN(MP), the
  LTS-GNS network: 2 repeats, the family's decoder width via ``ModelConfig.for_family``: 128 plate / 256
  tissue), Adam lr 5e-4, 500 batches × 1000 epochs =
  500 000 optimiser steps, input noise σ = 0.01 (MGN). The table gives no MGN batch size; we use 32
  one-step pairs (MGN) and 16 / 32 whole-future tasks (MGN(MP), plate / tissue). MGN normalisers freeze
  after 10⁶ updates (MeshGraphNets' default).
* ``cpu``: the paper's network under the same wall-time budget for every method on a 2-core CPU
  (``max_wall_s`` 30 min plate, 60 min tissue, the budgets of the LTS-GNS ``*-cpu`` presets); normalisers
  freeze after 1000 updates.
* ``tiny``: a seconds-long smoke run (latent 32, 2 blocks, 60 steps).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10 with the tomli backport
    import tomli as tomllib

from ltsgns_pyro.baselines.mesh_model import MGNConfig
from ltsgns_pyro.families import FAMILIES
from ltsgns_pyro.model import ModelConfig

METHODS = ("mgn", "mgn-m", "mgn-mp")
SIZES = ("paper", "cpu", "tiny")


@dataclass(frozen=True)
class BaselineConfig:
    """One baseline training run.

    Attributes:
        method: ``"mgn"``, ``"mgn-m"`` (MGN with ν; requires ``mgn.use_material``) or ``"mgn-mp"``.
        task: a registered task family (``ltsgns_pyro.families.FAMILIES``).
        mgn: the step model (methods ``mgn``, ``mgn-m``).
        mp: the LTS-GNS network used with z ≡ 0 (method ``mgn-mp``).
        lr: Adam learning rate.
        num_steps: optimiser steps.
        batch_size: one-step pairs (MGN) or whole-future tasks (MGN(MP)) per step.
        num_anchors: MGN(MP) anchors ``0 .. num_anchors−1`` per trajectory (30, as LTS-GNS's tasks).
        max_wall_s: stop once this much training time has accumulated (over resumes), or None.
        budget_clock: what ``max_wall_s`` counts: ``"wall"`` (elapsed time) or ``"cpu"`` (the process's CPU time:
            for single-threaded runs on a shared machine, the time the run would take on a core of its own,
            so that runs that shared the machine with other work still get equal budgets).
        seed: seeds the initial parameters and every draw (pairs, anchors, noise) per step.
        checkpoint_every: steps between checkpoints (and one at the end).
        log_every: steps between history rows.
    """

    method: str
    task: str
    mgn: MGNConfig = field(default_factory=MGNConfig)
    mp: ModelConfig = field(default_factory=ModelConfig)
    lr: float = 5e-4
    num_steps: int = 500_000
    batch_size: int = 32
    num_anchors: int = 30
    max_wall_s: float | None = None
    budget_clock: str = "wall"
    seed: int = 0
    checkpoint_every: int = 1000
    log_every: int = 50

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"BaselineConfig.method: expected one of {METHODS}, got {self.method!r}")
        if self.task not in FAMILIES:
            raise ValueError(f"BaselineConfig.task: expected one of {tuple(FAMILIES)}, got {self.task!r}")
        if (self.method == "mgn-m") != self.mgn.use_material:
            raise ValueError(
                f"BaselineConfig.mgn.use_material: must be {self.method == 'mgn-m'} for method {self.method!r}"
            )
        if self.lr <= 0:
            raise ValueError(f"BaselineConfig.lr: must be positive, got {self.lr}")
        for name in ("num_steps", "batch_size", "num_anchors", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"BaselineConfig.{name}: must be at least 1, got {getattr(self, name)}")
        if self.budget_clock not in ("wall", "cpu"):
            raise ValueError(f"BaselineConfig.budget_clock: expected 'wall' or 'cpu', got {self.budget_clock!r}")
        if self.max_wall_s is not None and self.max_wall_s <= 0:
            raise ValueError(f"BaselineConfig.max_wall_s: must be positive or None, got {self.max_wall_s}")

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (checkpoints, TOML)."""
        return asdict(self)

    def to_toml(self) -> str:
        """The config as TOML that :func:`baseline_config_from_dict` reads back to an equal config (``None``
        values are left out: they are the defaults)."""
        def value(v: Any) -> str:
            if isinstance(v, bool):
                return "true" if v else "false"
            if isinstance(v, str):
                return json.dumps(v)
            if isinstance(v, (list, tuple)):
                return "[" + ", ".join(value(x) for x in v) + "]"
            return repr(v)

        d = self.to_dict()
        lines = [f"{k} = {value(v)}" for k, v in d.items() if not isinstance(v, dict) and v is not None]
        for sec in ("mgn", "mp"):
            lines += ["", f"[{sec}]", *(f"{k} = {value(v)}" for k, v in d[sec].items() if v is not None)]
        return "\n".join(lines) + "\n"

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config") -> BaselineConfig:
        """Inverse of :meth:`to_dict`; an unknown key is an error naming it and ``source``."""
        def build(kind: type, values: dict[str, Any], where: str) -> Any:
            names = {f.name for f in fields(kind)}
            unknown = sorted(set(values) - names)
            if unknown:
                raise ValueError(f"{source}: unknown key(s) {unknown} in [{where}]")
            return kind(**values)

        top = dict(d)
        mgn = build(MGNConfig, dict(top.pop("mgn", {})), "mgn")
        mp = build(ModelConfig, dict(top.pop("mp", {})), "mp")
        return build(cls, {**top, "mgn": mgn, "mp": mp}, "baseline")


def baseline_config_from_dict(doc: dict[str, Any], source: str = "<dict>") -> BaselineConfig:
    """A config from a TOML-style document: optional top-level ``preset = "mgn-plate-tiny"``, then top-level
    :class:`BaselineConfig` fields and ``[mgn]`` / ``[mp]`` tables overriding single fields of the preset.
    An unknown key is an error naming it and ``source``; a bad value names the field."""
    doc = {k: dict(v) if isinstance(v, dict) else v for k, v in doc.items()}
    base: dict[str, Any] = {}
    if "preset" in doc:
        name = doc.pop("preset")
        try:
            base = preset(str(name)).to_dict()
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None
    for sec in ("mgn", "mp"):
        if sec in doc and not isinstance(doc[sec], dict):
            raise ValueError(f"{source}: {sec!r} must be a table")
        base[sec] = {**base.get(sec, {}), **doc.pop(sec, {})}
    merged = {**base, **doc}
    if "method" not in merged or "task" not in merged:
        raise ValueError(f"{source}: give 'preset' or both 'method' and 'task'")
    try:
        return BaselineConfig.from_dict(merged, source=source)
    except (TypeError, ValueError) as e:
        if str(e).startswith(source):
            raise
        raise ValueError(f"{source}: {e}") from None


def read_toml(path: str | Path, what: str = "config") -> dict[str, Any]:
    """A TOML file as a dict; a missing file or bad TOML is an error naming the file (also used by
    :func:`ltsgns_pyro.train.load_config` and the experiment grids; ``what`` names the kind of file)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file {path} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from None


def load_baseline_config(path: str | Path) -> BaselineConfig:
    """Read a TOML baseline config (see :func:`baseline_config_from_dict`); errors name the file."""
    return baseline_config_from_dict(read_toml(path), str(path))


def preset(name: str) -> BaselineConfig:
    """The named preset ``"{method}-{task}-{size}"`` (see the module docstring)."""
    for method in sorted(METHODS, key=len, reverse=True):
        if name.startswith(method + "-"):
            rest = name[len(method) + 1 :].split("-")
            if len(rest) == 2 and rest[0] in FAMILIES and rest[1] in SIZES:
                return _preset(method, rest[0], rest[1])
    raise ValueError(f"preset: unknown baseline preset {name!r}; expected one of {preset_names()}")


def preset_names() -> list[str]:
    return [f"{m}-{t}-{s}" for m in METHODS for t in FAMILIES for s in SIZES]


def _preset(method: str, task: str, size: str) -> BaselineConfig:
    material = method == "mgn-m"
    mgn = MGNConfig(use_material=material)
    mp = ModelConfig.for_family(task, latent=128, num_blocks=5, repeats=2)
    mp_batch = 16 if task == "plate" else 32
    cfg = BaselineConfig(
        method=method, task=task, mgn=mgn, mp=mp, num_steps=500_000,
        batch_size=mp_batch if method == "mgn-mp" else 32,
    )
    if size == "cpu":
        cfg = replace(  # MGN(MP): the LTS-GNS *-cpu network, so that it is LTS-GNS with z = 0 at the same size
            cfg, mgn=replace(mgn, norm_max_updates=1000), mp=ModelConfig.cpu(),
            max_wall_s=1800.0 if task == "plate" else 3600.0,
            batch_size=8 if method == "mgn-mp" else 16, checkpoint_every=500,
        )
    elif size == "tiny":
        cfg = replace(
            cfg,
            mgn=replace(mgn, latent=32, num_blocks=2, decoder_hidden=32, decoder_layers=1, norm_max_updates=20),
            mp=ModelConfig.for_family(task, latent=32, num_blocks=2, repeats=1, decoder_hidden=32),
            num_steps=60, batch_size=8, lr=1e-3, checkpoint_every=30, log_every=10,
        )
    return cfg
