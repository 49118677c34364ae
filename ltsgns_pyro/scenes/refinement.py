"""Time-refinement and contact measurements of the ground truth (docs/spec.md §1; used by tests and benchmarks).

``refinement_error`` compares a trajectory with the same seed simulated with ``factor``× more sub-steps:
the RMS over frames and nodes of the position difference, relative to the largest displacement of the
refined run. ``edge_penetration`` is the deepest cut of any plate boundary segment into the disk over
the recorded frames.
"""

from __future__ import annotations

import time

import numpy as np

from .contact import segment_gaps
from .mesh import boundary_segments
from .trajectory import Trajectory


def relative_rms(a: Trajectory, ref: Trajectory) -> float:
    """``RMS_{t,n} |x_a − x_ref| / max_{t,n} |x_ref − x_ref(0)|`` (recorded mesh nodes)."""
    diff = np.linalg.norm(a.mesh_pos - ref.mesh_pos, axis=2)
    scale = np.linalg.norm(ref.mesh_pos - ref.mesh_pos[:1], axis=2).max()
    return float(np.sqrt((diff**2).mean()) / max(scale, 1e-300))


def edge_penetration(traj: Trajectory) -> float:
    """Deepest penetration (≥ 0) of a plate boundary segment into the disk over all frames."""
    if traj.task != "plate":
        raise ValueError(f"edge_penetration: needs a plate trajectory, got {traj.task!r}")
    segs = boundary_segments(traj.faces, 2)
    radius = float(traj.params["collider_radius"])
    worst = 0.0
    for x, c in zip(traj.mesh_pos, traj.collider_pos[:, 0], strict=True):  # disk node 0 is the centre
        worst = max(worst, -float(segment_gaps(x, segs, c, radius)[0].min()))
    return worst


def timed(gen, seed: int, nu, substeps: int | None) -> tuple[Trajectory, float]:
    """``(trajectory, seconds)`` of one generator call."""
    t0 = time.perf_counter()
    tr = gen(seed, nu=nu, substeps=substeps)
    return tr, time.perf_counter() - t0
