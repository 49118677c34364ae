"""Point clouds of the deformed object as a camera would see it (docs/spec.md §1, context for inference).

* 2D (plate): points on the outline of the deformed mesh (boundary edges, length-weighted), minus the part
  hidden behind the collider disk.
* 3D (tissue): points on the recorded surface triangles that face the camera (back-face culling against
  a viewing direction), area-weighted. Self-occlusion of a strongly folded flap is not modelled.

Optional isotropic Gaussian noise; every draw comes from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import numpy as np


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Edges ``[B, 2]`` that belong to exactly one triangle."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq[counts == 1]


def _sample_segments(a: np.ndarray, b: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    length = np.linalg.norm(b - a, axis=1)
    idx = rng.choice(len(a), size=n, p=length / length.sum())
    u = rng.random((n, 1))
    return a[idx] + u * (b[idx] - a[idx])


def _sample_triangles(tri: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    idx = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random((2, n, 1))
    s = np.sqrt(r1)
    t = tri[idx]
    return (1 - s) * t[:, 0] + s * (1 - r2) * t[:, 1] + s * r2 * t[:, 2]


def sample_point_cloud(
    positions: np.ndarray,
    faces: np.ndarray,
    *,
    num_points: int,
    noise_std: float = 0.0,
    seed: int = 0,
    collider_center: np.ndarray | None = None,
    collider_radius: float | None = None,
    view_dir: np.ndarray | None = None,
) -> np.ndarray:
    """Sample ``[num_points, D]`` visible-surface points of one frame.

    Args:
        positions: ``[N, D]`` node positions of the frame (D = 2 or 3).
        faces: ``[F, 3]`` triangles over those nodes.
        num_points: number of points; a task family's is ``TaskFamily.points_per_cloud`` (600 plate, 850
            tissue), which ``TaskSet`` passes.
        noise_std: standard deviation of additive Gaussian noise.
        seed: seed of the draw.
        collider_center, collider_radius: in 2D, outline points inside this disk are occluded.
        view_dir: in 3D, the camera's viewing direction (default ``-z`` of the flap's best-fit normal
            frame: the camera looks along the negative mean normal). Triangles whose normal points away
            from the camera are culled.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] not in (2, 3):
        raise ValueError(f"positions: expected [N, 2] or [N, 3], got {positions.shape}")
    if not np.isfinite(positions).all():
        raise ValueError("positions: contains NaN or Inf")
    dim = positions.shape[1]
    n = int(num_points)
    if n < 0:
        raise ValueError(f"num_points: must be non-negative, got {n}")
    rng = np.random.default_rng(seed)
    if dim == 2:
        be = boundary_edges(np.asarray(faces))
        a, b = positions[be[:, 0]], positions[be[:, 1]]
        if collider_center is None:
            pts = _sample_segments(a, b, n, rng)
        else:
            # Oversample then drop occluded points, keeping exactly n (repeat until enough are visible).
            pts = np.zeros((0, 2))
            while len(pts) < n:
                cand = _sample_segments(a, b, 2 * n + 16, rng)
                vis = np.linalg.norm(cand - collider_center, axis=1) > (collider_radius or 0.0)
                pts = np.concatenate([pts, cand[vis]])
            pts = pts[:n]
    else:
        tri = positions[np.asarray(faces)]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        if view_dir is None:
            view_dir = -normal.sum(0)
        view_dir = np.asarray(view_dir, dtype=np.float64)
        visible = normal @ view_dir < 0
        if not visible.any():
            visible = normal @ view_dir > 0  # the camera sees the other side of the flap
        pts = _sample_triangles(tri[visible], n, rng)
    if noise_std > 0:
        pts = pts + rng.normal(scale=noise_std, size=pts.shape)
    return pts
