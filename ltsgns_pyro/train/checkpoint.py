"""Checkpoints (docs/spec.md §7): θ, optimiser state, the whole guide table with step sizes, RNG states, epoch/step,
config and data fingerprint, written atomically (temporary file, fsync, rename).

:func:`check_compatible` refuses a checkpoint made with another config or data set, naming the field.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ltsgns_pyro.train.config import RunConfig

FORMAT = "ltsgns-pyro-checkpoint"
VERSION = 1


def rng_state() -> dict[str, Any]:
    """Global RNG states (torch CPU, numpy, python); the training draws are keyed by (seed, step) besides."""
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (plus format marker) to ``path`` atomically; a kill leaves the old file or the new."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        torch.save({"format": FORMAT, "version": VERSION, **payload}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint; a foreign or damaged file is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a damaged file
        raise ValueError(f"checkpoint {path} cannot be read (damaged?): {e}") from e
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise ValueError(f"{path} is not an ltsgns-pyro checkpoint")
    if ck.get("version") != VERSION:
        raise ValueError(f"checkpoint {path} has version {ck.get('version')}, this code reads {VERSION}")
    return ck


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


RUN_LENGTH = ("train.epochs", "train.max_wall_s", "train.max_steps")


def check_compatible(
    ck: dict[str, Any], config: dict[str, Any], data: dict[str, str], seed: int, path: str | os.PathLike
) -> None:
    """Raise ``ValueError`` naming the first differing config field, data split or seed.

    The run's length (:data:`RUN_LENGTH`: ``train.epochs``, ``train.max_wall_s``, ``train.max_steps``) may
    change, so a finished run can be extended (no draw depends on it: they are keyed by seed, epoch, task and
    step), and so may the ``eval`` section, which does not touch training. A field the checkpoint lacks (added
    to the config later) compares as its default, the behaviour the run had."""
    defaults = _flatten(RunConfig().to_dict())
    a, b = _flatten(ck["config"]), _flatten(config)
    for k in sorted(set(a) | set(b)):
        if k in RUN_LENGTH or k.startswith("eval."):  # test-time settings do not touch the training
            continue
        if k not in a and k in defaults:
            a[k] = defaults[k]
        if a.get(k, "<missing>") != b.get(k, "<missing>"):
            raise ValueError(
                f"checkpoint {path} was made with another config: {k} is {a.get(k, '<missing>')!r} there, "
                f"{b.get(k, '<missing>')!r} here"
            )
    for split in sorted(set(ck["data"]) | set(data)):
        if ck["data"].get(split) != data.get(split):
            raise ValueError(
                f"checkpoint {path} was made with another data set: the {split} file's fingerprint is "
                f"{ck['data'].get(split)} there, {data.get(split)} here"
            )
    if ck["seed"] != seed:
        raise ValueError(f"checkpoint {path} was made with seed {ck['seed']}, this run has seed {seed}")
