"""Small synthetic trajectories for tests that must not depend on the simulator."""

from __future__ import annotations

import numpy as np

from ltsgns_pyro.scenes.trajectory import Trajectory


def grid_mesh(n: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An n×n node grid on [-1, 1]² with one diagonal per quad: positions, triangles, unique edges."""
    xs, ys = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    pos = np.stack([xs.ravel(), ys.ravel()], 1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, b, d], [a, d, c]]
    faces = np.array(faces)
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    return pos, faces, np.unique(e, axis=0)


def disk(center: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A 7-node disk (centre + 6 rim nodes) and its 6 triangles."""
    ang = np.linspace(0, 2 * np.pi, 7)[:-1]
    pts = np.concatenate([center[None], center + radius * np.stack([np.cos(ang), np.sin(ang)], 1)])
    faces = np.array([[0, 1 + i, 1 + (i + 1) % 6] for i in range(6)])
    return pts, faces


def fake_plate(seed: int, steps: int = 10, n: int = 4, scale: float = 0.8) -> Trajectory:
    """A plate-like trajectory in normalised coordinates: a grid squashed over time, a disk moving down."""
    rng = np.random.default_rng(seed)
    pos, faces, edges = grid_mesh(n)
    pos = scale * pos
    t = np.linspace(0, 1, steps + 1)[:, None, None]
    squash = 1 - 0.2 * t * (pos[None, :, 1:2] + 1) / 2
    mesh_pos = np.concatenate([pos[None, :, :1] * (1 + 0.1 * t), pos[None, :, 1:2] * squash], 2)
    mesh_pos = mesh_pos + 0.001 * rng.normal(size=mesh_pos.shape)
    prescribed = np.zeros(n * n, dtype=bool)
    prescribed[:n] = True  # the bottom row is fixed, as the plate's
    mesh_pos[:, prescribed] = mesh_pos[:1, prescribed]
    d0, dfaces = disk(np.array([0.1 * rng.normal(), scale + 0.25]), 0.2)
    coll = d0[None] + np.array([0.0, -0.02])[None, None] * np.arange(steps + 1)[:, None, None]
    return Trajectory(
        task="plate",
        mesh_pos=mesh_pos,
        faces=faces,
        edges=edges,
        collider_pos=coll,
        collider_faces=dfaces,
        poisson_ratio=float(rng.choice([-0.9, 0.0, 0.49])),
        youngs_modulus=5000.0,
        seed=seed,
        params={"radius": 0.2},
        prescribed=prescribed,
    )
