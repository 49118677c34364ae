"""The simulator's output: one recorded trajectory of a scene (docs/spec.md §1–2).

This is the contract between the ground-truth simulator (``ltsgns_pyro.scenes``) and everything above it
(HDF5 storage, graphs, tasks). Arrays are numpy; positions are in world units (normalisation to
[-1, 1] is applied per task by the data layer, docs/spec.md §2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    """One recorded trajectory.

    Attributes:
        task: the task family's name (``"plate"``, ``"tissue"``, ...). The simulator layer does not know the
            families; the data layer checks the name against ``ltsgns_pyro.families`` (``data/hdf5.py``).
        mesh_pos: ``[T+1, N, D]`` float64 positions of the recorded mesh nodes, frame 0 is the initial state.
        faces: ``[F, 3]`` int64 triangles over the recorded nodes (plate: the plane triangles; tissue: the
            triangulated recorded surface), used for drawing, export and point clouds.
        edges: ``[E, 2]`` int64 unique undirected mesh edges with ``i < j``.
        collider_pos: ``[T+1, M, D]`` float64 positions of the kinematic object (plate: the 57 disk nodes;
            tissue: the gripper node(s)).
        collider_faces: ``[Fc, 3]`` int64 triangles over the collider nodes (plate disk), or ``[0, 3]``.
        poisson_ratio: ν of the material.
        youngs_modulus: E of the material.
        seed: the seed the trajectory was generated from (regeneration gives identical arrays).
        params: scalar scene parameters (shape ids, radius, velocity, ...), for storage as attributes.
        prescribed: ``[N]`` bool, the recorded mesh nodes whose path the simulator prescribes (the scene's
            ``boundary`` sets on the recorded mesh: plate bottom row fixed; tissue base fixed and the gripped
            patch moving with the gripper), or None for a trajectory without one (no node prescribed).
    """

    task: str
    mesh_pos: np.ndarray
    faces: np.ndarray
    edges: np.ndarray
    collider_pos: np.ndarray
    collider_faces: np.ndarray
    poisson_ratio: float
    youngs_modulus: float
    seed: int
    params: dict[str, float | int | str] = field(default_factory=dict)
    prescribed: np.ndarray | None = None

    @property
    def num_steps(self) -> int:
        """T, the number of recorded steps after the initial state."""
        return int(self.mesh_pos.shape[0]) - 1

    @property
    def prescribed_mask(self) -> np.ndarray:
        """``[N]`` bool: :attr:`prescribed`, or all False when the trajectory has none."""
        n = int(self.mesh_pos.shape[1])
        return np.zeros(n, dtype=bool) if self.prescribed is None else np.asarray(self.prescribed, dtype=bool)

    @property
    def dim(self) -> int:
        """World dimension D (2 or 3)."""
        return int(self.mesh_pos.shape[2])

    def validate(self) -> None:
        """Raise ``ValueError`` naming the field if shapes or values are inconsistent.

        The family (a registered name, its dimension) is checked by the data layer, ``data.hdf5.check_family``.
        """
        if not isinstance(self.task, str) or not self.task:
            raise ValueError(f"Trajectory.task: expected a task family name, got {self.task!r}")
        if self.mesh_pos.ndim != 3 or self.mesh_pos.shape[2] not in (2, 3):
            raise ValueError(f"Trajectory.mesh_pos: expected [T+1, N, D] with D in (2, 3), got {self.mesh_pos.shape}")
        t1, n, d = self.mesh_pos.shape
        if self.collider_pos.ndim != 3 or self.collider_pos.shape[0] != t1 or self.collider_pos.shape[2] != d:
            raise ValueError(f"Trajectory.collider_pos: expected [{t1}, M, {d}], got {self.collider_pos.shape}")
        for name, arr, width in (("faces", self.faces, 3), ("edges", self.edges, 2)):
            if arr.ndim != 2 or arr.shape[1] != width:
                raise ValueError(f"Trajectory.{name}: expected [*, {width}], got {arr.shape}")
            if arr.size and (arr.min() < 0 or arr.max() >= n):
                raise ValueError(f"Trajectory.{name}: indices must lie in [0, {n}), got [{arr.min()}, {arr.max()}]")
        if self.prescribed is not None and (
            np.asarray(self.prescribed).shape != (n,) or np.asarray(self.prescribed).dtype != bool
        ):
            raise ValueError(f"Trajectory.prescribed: expected a bool mask [{n}], got "
                             f"{np.asarray(self.prescribed).dtype} {np.asarray(self.prescribed).shape}")
        if not np.isfinite(self.mesh_pos).all():
            raise ValueError("Trajectory.mesh_pos: contains NaN or Inf")
        if not np.isfinite(self.collider_pos).all():
            raise ValueError("Trajectory.collider_pos: contains NaN or Inf")
