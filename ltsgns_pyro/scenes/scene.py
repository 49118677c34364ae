"""A scene is data: geometry, material, boundary sets and the effects it declares (docs/spec.md §1)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


class SimulationError(ValueError):
    """A simulated state is invalid (an element Jacobian ``J ≤ 0`` or a NaN) and must not be stored."""


@dataclass(frozen=True)
class EffectSpec:
    """One declared effect: a registry name (see ``EFFECTS``) and its keyword parameters."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class Scene:
    """Everything the simulator needs, as plain data (docs/spec.md §1).

    Attributes:
        nodes: ``[N, d]`` rest positions (``d = 2``: plane-stress triangles, ``d = 3``: tetrahedra).
        cells: ``[Ne, d+1]`` P1 elements over ``nodes``.
        youngs_modulus, poisson_ratio, density: material (density per area in 2D, unit thickness).
        boundary: named node-index sets (e.g. ``"fixed"``, ``"gripper"``) that effects refer to by name.
        effects: the declared effects, built and run in this order (damping after stiffness).
        dt: time between recorded frames.
        substeps: sub-steps per frame, or ``None`` to choose them automatically (kinematic objects move
            less than 1/4 of the shortest edge per sub-step).
        min_substeps: lower bound for automatic sub-stepping.
        seed: the generator seed, named in error messages.
        name: a label for messages.
    """

    nodes: np.ndarray
    cells: np.ndarray
    youngs_modulus: float
    poisson_ratio: float
    density: float = 1.0
    boundary: dict[str, np.ndarray] = field(default_factory=dict)
    effects: list[EffectSpec] = field(default_factory=list)
    dt: float = 0.01
    substeps: int | None = None
    min_substeps: int = 1
    seed: int | None = None
    name: str = "scene"

    def __post_init__(self) -> None:
        """Reject bad scalar input with a message naming the field (docs/spec.md §1, bad input)."""
        for name in ("youngs_modulus", "density", "dt"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float, np.floating, np.integer)) and np.isfinite(val) and val > 0):
                raise ValueError(f"Scene {self.name!r}: {name} must be positive and finite, got {val!r}")
        if not np.isfinite(self.poisson_ratio):
            raise ValueError(f"Scene {self.name!r}: poisson_ratio must be finite, got {self.poisson_ratio!r}")
        for name in ("substeps", "min_substeps"):
            val = getattr(self, name)
            if val is None and name == "substeps":
                continue
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 1:
                raise ValueError(f"Scene {self.name!r}: {name} must be an integer >= 1, got {val!r}")

    @property
    def dim(self) -> int:
        return int(np.asarray(self.nodes).shape[1])

    def node_set(self, key: str | np.ndarray | list[int]) -> np.ndarray:
        """Resolve a boundary-set name (or an explicit index list) to an ``int64`` index array."""
        if isinstance(key, str):
            if key not in self.boundary:
                raise ValueError(
                    f"Scene {self.name!r}: unknown boundary set {key!r}, known: {sorted(self.boundary)}"
                )
            key = self.boundary[key]
        idx = np.asarray(key, dtype=np.int64).ravel()
        n = int(np.asarray(self.nodes).shape[0])
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(f"Scene {self.name!r}: node indices must lie in [0, {n})")
        return idx

    def without(self, effect_name: str) -> Scene:
        """A copy of the scene minus every effect of the given name (e.g. the collider)."""
        from dataclasses import replace

        if not any(e.name == effect_name for e in self.effects):
            declared = [e.name for e in self.effects]
            raise ValueError(f"Scene.without: {self.where()} declares no effect {effect_name!r}; it has {declared}")
        return replace(self, effects=[e for e in self.effects if e.name != effect_name])

    def where(self) -> str:
        """``"scene 'plate' (seed 3)"`` for error messages."""
        return f"scene {self.name!r}" + (f" (seed {self.seed})" if self.seed is not None else "")
