"""Pictures of trajectories: the mesh (and collider/gripper) at a few frames, optionally with a prediction.

Used by ``ltsgns show``. Files are written atomically (temporary file, rename).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402


def default_frames(num_frames: int, count: int = 4) -> list[int]:
    """``count`` frames evenly spread over ``0..num_frames-1`` (first and last included)."""
    return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, count)})


def save_figure(fig: plt.Figure, out: str | os.PathLike, dpi: int = 120) -> Path:
    """Save ``fig`` to ``out`` atomically and close it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=out.suffix or ".png", dir=out.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
        os.replace(tmp, out)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.remove(tmp)
    return out


def plot_frames(
    mesh_pos: np.ndarray,
    faces: np.ndarray,
    collider_pos: np.ndarray | None = None,
    collider_faces: np.ndarray | None = None,
    frames: Sequence[int] | None = None,
    pred_pos: np.ndarray | None = None,
    title: str = "",
) -> plt.Figure:
    """One panel per frame: ground truth mesh in blue, prediction (if any) as an orange wireframe,
    the kinematic object in grey. Works for 2D (``D = 2``) and 3D (``D = 3``) trajectories; in 3D the
    world's y axis (the up direction of the scenes, against gravity) is drawn vertically."""
    mesh_pos = np.asarray(mesh_pos)
    if mesh_pos.shape[2] == 3:  # world (x, y, z) -> plot (x, z, y): y up
        up = [0, 2, 1]
        mesh_pos = mesh_pos[..., up]
        collider_pos = None if collider_pos is None else np.asarray(collider_pos)[..., up]
        pred_pos = None if pred_pos is None else np.asarray(pred_pos)[..., up]
    frames = list(frames) if frames is not None else default_frames(mesh_pos.shape[0])
    dim = mesh_pos.shape[2]
    fig = plt.figure(figsize=(3.6 * len(frames), 3.8))
    all_pts = [mesh_pos.reshape(-1, dim)]
    if collider_pos is not None:
        all_pts.append(collider_pos.reshape(-1, dim))
    lo, hi = np.concatenate(all_pts).min(0), np.concatenate(all_pts).max(0)
    pad = 0.05 * (hi - lo).max()
    for j, t in enumerate(frames):
        if dim == 2:
            ax = fig.add_subplot(1, len(frames), j + 1)
            ax.tripcolor(*mesh_pos[t].T, faces, np.ones(len(faces)), cmap="Blues", vmin=0, vmax=2.5, alpha=0.6)
            ax.triplot(*mesh_pos[t].T, faces, color="tab:blue", lw=0.5)
            if pred_pos is not None:
                ax.triplot(*pred_pos[t].T, faces, color="tab:orange", lw=0.7)
            if collider_pos is not None:
                c = collider_pos[t]
                if collider_faces is not None and len(collider_faces):
                    ax.tripcolor(*c.T, collider_faces, np.ones(len(collider_faces)), cmap="Greys", vmin=0, vmax=2)
                else:
                    ax.plot(*c.T, "o", color="grey", ms=4)
            ax.set_xlim(lo[0] - pad, hi[0] + pad)
            ax.set_ylim(lo[1] - pad, hi[1] + pad)
            ax.set_aspect("equal")
        else:
            ax = fig.add_subplot(1, len(frames), j + 1, projection="3d")
            ax.add_collection3d(
                Poly3DCollection(mesh_pos[t][faces], facecolor="tab:blue", edgecolor="navy", lw=0.2, alpha=0.5)
            )
            if pred_pos is not None:
                ax.add_collection3d(
                    Poly3DCollection(pred_pos[t][faces], facecolor=(0, 0, 0, 0), edgecolor="tab:orange", lw=0.4)
                )
            if collider_pos is not None:
                ax.scatter(*collider_pos[t].T, color="k", s=25)
            ax.set_xlim(lo[0] - pad, hi[0] + pad)
            ax.set_ylim(lo[1] - pad, hi[1] + pad)
            ax.set_zlim(lo[2] - pad, hi[2] + pad)
            extent = hi - lo + 2 * pad
            ax.set_box_aspect(np.maximum(extent, 0.3 * extent.max()))  # keep thin flaps readable
            ax.set_xlabel("x")
            ax.set_ylabel("z")
            ax.set_zlabel("y")
        ax.set_title(f"t = {t}")
    if title:
        fig.suptitle(title)
    return fig
