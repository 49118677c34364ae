"""Structured meshes used by the scenes (docs/spec.md §1): trapezoid plates, disk colliders and tet slabs.

All functions are vectorised with numpy and return ``float64`` positions and ``int64`` connectivity.
"""

from __future__ import annotations

import numpy as np


def grid_triangles(nx: int, ny: int) -> np.ndarray:
    """Triangles of an ``nx × ny`` node grid (row-major, ``id = j*nx + i``), one diagonal per quad.

    Each quad ``(i, j)`` is split along its ``(i, j)–(i+1, j+1)`` diagonal into two counter-clockwise
    triangles, giving ``2 (nx-1)(ny-1)`` triangles (128 for the 9×9 plate, 648 for the 19×19 tissue).
    """
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="xy")
    a = (j * nx + i).ravel()
    b, c, d = a + 1, a + nx + 1, a + nx
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int64)


def edges_from_cells(cells: np.ndarray) -> np.ndarray:
    """Unique undirected edges ``[E, 2]`` (``i < j``, lexicographically sorted) of triangles or tets."""
    k = cells.shape[1]
    pairs = np.concatenate([cells[:, [a, b]] for a in range(k) for b in range(a + 1, k)])
    pairs = np.sort(pairs, axis=1)
    return np.unique(pairs, axis=0).astype(np.int64)


def min_edge_length(nodes: np.ndarray, cells: np.ndarray) -> float:
    """Shortest edge of the mesh (the length scale for automatic sub-stepping, docs/spec.md §1)."""
    e = edges_from_cells(cells)
    return float(np.linalg.norm(nodes[e[:, 1]] - nodes[e[:, 0]], axis=1).min())


def trapezoid_plate(top_width: float, top_offset: float, n: int = 9, height: float = 2.0) -> np.ndarray:
    """Node positions ``[n*n, 2]`` of the trapezoid plate (docs/spec.md §1, Deformable Plate).

    The bottom row spans ``x ∈ [-1, 1]`` at ``y = -1``; the top row spans
    ``[top_offset - top_width/2, top_offset + top_width/2]`` at ``y = -1 + height``; rows in between
    interpolate linearly, nodes are equally spaced within a row.
    """
    s = np.linspace(0.0, 1.0, n)
    u, w = np.meshgrid(s, s, indexing="xy")  # u along x (columns), w along y (rows)
    left = -1.0 + w * (top_offset - 0.5 * top_width + 1.0)
    right = 1.0 + w * (top_offset + 0.5 * top_width - 1.0)
    x = left + u * (right - left)
    y = -1.0 + w * height
    return np.stack([x.ravel(), y.ravel()], 1)


def disk_mesh(radius: float, rings: tuple[int, ...] = (8, 16, 32)) -> tuple[np.ndarray, np.ndarray]:
    """Disk collider mesh centred at the origin: centre node plus rings of 8/16/32 nodes (57 nodes).

    Ring ``k`` (1-based) has radius ``k/len(rings) * radius``; consecutive rings are joined by triangles
    (each ring must double the previous one, except the centre fan). Returns ``(nodes [57, 2],
    faces [80, 3])``.
    """
    pts = [np.zeros((1, 2))]
    faces = []
    start = [0]
    offset = 1
    for k, m in enumerate(rings):
        ang = 2.0 * np.pi * np.arange(m) / m
        r = radius * (k + 1) / len(rings)
        pts.append(np.stack([r * np.cos(ang), r * np.sin(ang)], 1))
        start.append(offset)
        offset += m
    # centre fan
    m0 = rings[0]
    idx = start[1] + np.arange(m0)
    faces.append(np.stack([np.zeros(m0, dtype=np.int64), idx, start[1] + (np.arange(m0) + 1) % m0], 1))
    for k in range(1, len(rings)):
        m_in, m_out = rings[k - 1], rings[k]
        if m_out != 2 * m_in:
            raise ValueError(f"disk_mesh: ring sizes must double, got {rings}")
        q = np.arange(m_in)
        i0, i1 = start[k] + q, start[k] + (q + 1) % m_in
        o0, o1, o2 = start[k + 1] + 2 * q, start[k + 1] + 2 * q + 1, start[k + 1] + (2 * q + 2) % m_out
        faces += [np.stack([i0, o0, o1], 1), np.stack([i0, o1, i1], 1), np.stack([i1, o1, o2], 1)]
    return np.concatenate(pts), np.concatenate(faces).astype(np.int64)


def tet_slab(nx: int, ny: int, width: float, height: float, thickness: float) -> tuple[np.ndarray, np.ndarray]:
    """A structured slab of ``nx × ny × 2`` nodes split into Kuhn tetrahedra (6 per hexahedral cell).

    Node ``id = (k*ny + j)*nx + i`` sits at ``x = (i/(nx-1) - 1/2)·width``, ``y = j/(ny-1)·height``,
    ``z = (k - 1/2)·thickness``. The Kuhn split (one tet per axis permutation, all sharing the cell's
    main diagonal) is conforming between neighbouring cells, and its in-plane face diagonals coincide
    with :func:`grid_triangles`. Returns ``(nodes [2 nx ny, 3], tets [6 (nx-1)(ny-1), 4])`` with
    positive orientation.
    """
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(2), indexing="ij")
    nid = lambda a, b, c: (c * ny + b) * nx + a  # noqa: E731
    x = np.zeros((2 * nx * ny, 3))
    ids = nid(i, j, k).ravel()
    x[ids, 0] = (i.ravel() / (nx - 1) - 0.5) * width
    x[ids, 1] = j.ravel() / (ny - 1) * height
    x[ids, 2] = (k.ravel() - 0.5) * thickness
    ci, cj = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    ci, cj = ci.ravel(), cj.ravel()
    tets = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        corner = np.zeros((ci.size, 3), dtype=np.int64)
        verts = [nid(ci, cj, 0)]
        for axis in perm:
            corner[:, axis] += 1
            verts.append(nid(ci + corner[:, 0], cj + corner[:, 1], corner[:, 2]))
        tets.append(np.stack(verts, 1))
    tets = np.concatenate(tets).astype(np.int64)
    d = x[tets[:, 1:]] - x[tets[:, :1]]
    neg = np.linalg.det(d) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return x, tets


def tet_slab_p2(cx: int, cy: int, cz: int, width: float, height: float,
                thickness: float) -> tuple[np.ndarray, np.ndarray]:
    """A structured slab of ``cx × cy × cz`` hexahedral cells, Kuhn-split into 10-node (P2) tetrahedra.

    The mid-edge nodes of the Kuhn tets (cube edges, the monotone face diagonals and the main diagonal)
    are exactly the points of the twice-finer grid, so the nodes are the ``(2cx+1) × (2cy+1) × (2cz+1)``
    grid, ``id = (k*ny + j)*nx + i`` with ``nx = 2cx+1`` etc., at ``x = (i/(nx-1) − ½)·width``,
    ``y = j/(ny-1)·height``, ``z = (k/(nz-1) − ½)·thickness``. Returns ``(nodes [nx ny nz, 3],
    tets [6 cx cy cz, 10])``, corners positively oriented, edge order 01, 02, 03, 12, 13, 23.
    """
    nx, ny, nz = 2 * cx + 1, 2 * cy + 1, 2 * cz + 1
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    fid = lambda a, b, c: (c * ny + b) * nx + a  # noqa: E731
    x = np.zeros((nx * ny * nz, 3))
    ids = fid(i, j, k).ravel()
    x[ids, 0] = (i.ravel() / (nx - 1) - 0.5) * width
    x[ids, 1] = j.ravel() / (ny - 1) * height
    x[ids, 2] = (k.ravel() / (nz - 1) - 0.5) * thickness
    ci, cj, ck = (a.ravel() for a in np.meshgrid(np.arange(cx), np.arange(cy), np.arange(cz), indexing="ij"))
    tets = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        corner = np.zeros((ci.size, 3), dtype=np.int64)
        pts = [corner.copy()]
        for axis in perm:
            corner[:, axis] += 1
            pts.append(corner.copy())
        base = np.stack([ci, cj, ck], 1)
        c = [2 * (base + p) for p in pts]  # fine-grid coordinates of the 4 corners
        d = np.stack([c[1] - c[0], c[2] - c[0], c[3] - c[0]], 2).astype(np.float64)
        if np.linalg.det(d[:1])[0] < 0:  # same orientation for every cell of this permutation
            c[1], c[2] = c[2], c[1]
        edges = [(c[a] + c[b]) // 2 for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))]
        tets.append(np.stack([fid(p[:, 0], p[:, 1], p[:, 2]) for p in c + edges], 1))
    return x, np.concatenate(tets).astype(np.int64)


def boundary_segments(cells: np.ndarray, dim: int) -> np.ndarray:
    """Boundary segments ``[S, 2]`` (sorted, unique) of a P1/P2 mesh, from its corner nodes.

    2D: the edges that belong to exactly one triangle. 3D: the edges of the faces that belong to exactly
    one tetrahedron. For 10-node (P2) tetrahedra each boundary edge is split at its mid-edge node into
    two segments, so every boundary node is a segment end.
    """
    cells = np.asarray(cells, dtype=np.int64)
    corners = cells[:, : dim + 1]
    k = dim + 1
    facets = np.sort(np.concatenate([np.delete(corners, i, axis=1) for i in range(k)]), axis=1)
    uniq, count = np.unique(facets, axis=0, return_counts=True)
    outer = uniq[count == 1]
    if dim == 2:
        return outer
    edges = edges_from_cells(outer)
    if cells.shape[1] != 10:
        return edges
    pairs = np.concatenate([cells[:, [i, j, 4 + k]] for k, (i, j) in enumerate(
        ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)))])
    pairs[:, :2] = np.sort(pairs[:, :2], axis=1)
    key = pairs[:, 0] * (cells.max() + 1) + pairs[:, 1]
    ukey, first = np.unique(key, return_index=True)
    mid = pairs[first, 2][np.searchsorted(ukey, edges[:, 0] * (cells.max() + 1) + edges[:, 1])]
    halves = np.concatenate([np.stack([edges[:, 0], mid], 1), np.stack([mid, edges[:, 1]], 1)])
    return np.unique(np.sort(halves, axis=1), axis=0)
