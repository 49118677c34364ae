"""Export trajectories (ground truth or prediction) as meshio time series that ParaView opens (docs/spec.md §2).

XDMF time series (``.xdmf`` + ``.h5``): the reference mesh (frame 0) is written once; every frame carries
``displacement`` (relative to frame 0, padded to 3 components so ParaView's *Warp By Vector* applies) and
``position``. The kinematic object (disk or gripper) goes to a second series beside the first. The series
is written into a temporary folder and moved into place, so an interrupted export leaves nothing behind.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import meshio
import numpy as np


def _pad3(x: np.ndarray) -> np.ndarray:
    if x.shape[-1] == 3:
        return x
    return np.concatenate([x, np.zeros((*x.shape[:-1], 3 - x.shape[-1]))], axis=-1)


def _write_series(path: Path, positions: np.ndarray, cells: list, times: np.ndarray) -> None:
    ref = _pad3(positions[0])
    with meshio.xdmf.TimeSeriesWriter(str(path)) as writer:
        writer.write_points_cells(ref, cells)
        for t, x in zip(times, positions, strict=True):
            x3 = _pad3(x)
            writer.write_data(float(t), point_data={"displacement": x3 - ref, "position": x3})


def export_xdmf(
    out: str | os.PathLike,
    mesh_pos: np.ndarray,
    faces: np.ndarray,
    collider_pos: np.ndarray | None = None,
    collider_faces: np.ndarray | None = None,
    dt: float = 1.0,
) -> list[Path]:
    """Write ``out`` (``.xdmf``) and, if given, ``out`` with suffix ``_collider.xdmf``; returns the paths.

    Args:
        mesh_pos: ``[T+1, N, D]`` positions; faces: ``[F, 3]`` triangles.
        collider_pos: ``[T+1, M, D]`` kinematic positions; collider_faces: its triangles (or none: vertices).
        dt: time between frames written to the series.
    """
    out = Path(out)
    if out.suffix != ".xdmf":
        out = out.with_suffix(".xdmf")
    mesh_pos = np.asarray(mesh_pos, dtype=np.float64)
    if mesh_pos.ndim != 3:
        raise ValueError(f"mesh_pos: expected [T+1, N, D], got {mesh_pos.shape}")
    times = np.arange(mesh_pos.shape[0]) * dt
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".export.", dir=out.parent))
    written = []
    try:
        series = [(out.name, mesh_pos, [("triangle", np.asarray(faces, dtype=np.int64))])]
        if collider_pos is not None:
            collider_pos = np.asarray(collider_pos, dtype=np.float64)
            m = collider_pos.shape[1]
            if collider_faces is not None and len(collider_faces):
                ccells = [("triangle", np.asarray(collider_faces, dtype=np.int64))]
            else:
                ccells = [("vertex", np.arange(m, dtype=np.int64)[:, None])]
            series.append((out.stem + "_collider.xdmf", collider_pos, ccells))
        cwd = os.getcwd()
        os.chdir(tmp)  # meshio writes the heavy data file next to the working directory's relative path
        try:
            for name, pos, cells in series:
                _write_series(Path(name), pos, cells, times)
        finally:
            os.chdir(cwd)
        for f in sorted(tmp.iterdir()):
            target = out.parent / f.name
            os.replace(f, target)
            if target.suffix == ".xdmf":
                written.append(target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return written
