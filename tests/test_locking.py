"""Locking and patch tests of the tissue's quadratic tetrahedra (docs/spec.md §1)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.linalg import spsolve

from ltsgns_pyro.scenes.cantilever import cantilever_ratio
from ltsgns_pyro.scenes.elements import element_model
from ltsgns_pyro.scenes.mesh import tet_slab_p2
from ltsgns_pyro.scenes.quadratic import EDGES, CorotationalP2
from ltsgns_pyro.scenes.system import Pattern
from ltsgns_pyro.scenes.tissue import THICKNESS


def distorted_cube(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 2×2×2-cell P2 cube with its interior corner nodes moved (mid-edge nodes kept on the edges)."""
    nodes, cells = tet_slab_p2(2, 2, 2, 1.0, 1.0, 1.0)
    corner = np.unique(cells[:, :4])
    inner = corner[(np.abs(nodes[corner, 0]) < 0.4) & (nodes[corner, 1] > 0.1) & (nodes[corner, 1] < 0.9)
                   & (np.abs(nodes[corner, 2]) < 0.4)]
    nodes = nodes.copy()
    nodes[inner] += np.random.default_rng(seed).uniform(-0.12, 0.12, size=(inner.size, 3))
    for k, (i, j) in enumerate(EDGES):  # re-centre mid-edge nodes
        nodes[cells[:, 4 + k]] = 0.5 * (nodes[cells[:, i]] + nodes[cells[:, j]])
    return nodes, cells


def stiffness(nodes, cells, nu, E=1.0):
    model = element_model(nodes, cells, E, nu)
    pat = Pattern(model.cells, nodes.shape[0], 3)
    return model, pat.matrix(pat.assemble(model.stiffness_blocks(None))).tocsc()


def boundary(nodes):
    return np.flatnonzero((np.abs(np.abs(nodes[:, 0]) - 0.5) < 1e-12) | (np.abs(nodes[:, 2]) > 0.5 - 1e-12)
                          | (nodes[:, 1] < 1e-12) | (nodes[:, 1] > 1 - 1e-12))


@pytest.mark.parametrize("nu", (0.0, 0.3, 0.49, 0.4999))
@pytest.mark.parametrize("kind", ("isochoric", "dilatation"))
def test_displacement_patch_test_near_incompressible(nu, kind):
    """Boundary nodes follow a homogeneous strain; the free interior must reproduce it exactly."""
    nodes, cells = distorted_cube()
    _, K = stiffness(nodes, cells, nu)
    grad = np.array([[0.01, 0.004, 0.0], [0.004, -0.01, 0.002], [0.0, 0.002, 0.0]]) if kind == "isochoric" \
        else 0.01 * np.eye(3)
    u_exact = nodes @ grad.T
    b = boundary(nodes)
    n = nodes.shape[0]
    fixed = (b[:, None] * 3 + np.arange(3)).ravel()
    free = np.setdiff1d(np.arange(3 * n), fixed)
    u = u_exact.ravel().copy()
    u[free] = spsolve(K[free][:, free], -K[free][:, fixed] @ u[fixed])
    assert free.size > 0
    np.testing.assert_allclose(u, u_exact.ravel(), atol=1e-10 * np.abs(u_exact).max() / max(1 - 2 * nu, 1e-3))


@pytest.mark.parametrize("nu", (0.3, 0.49, 0.4999))
def test_pure_pressure_patch_test(nu):
    """Uniform pressure p on the boundary (consistent P2 face loads) gives the uniform strain −p/(3K)."""
    nodes, cells = distorted_cube(1)
    model, K = stiffness(nodes, cells, nu, E=1.0)
    corners = model.cells[:, :4]
    faces = np.sort(np.concatenate([np.delete(corners, i, axis=1) for i in range(4)]), axis=1)
    uniq, count = np.unique(faces, axis=0, return_counts=True)
    outer = uniq[count == 1]
    centre = nodes.mean(axis=0)
    edge_node = {tuple(sorted((c[i], c[j]))): c[4 + k] for c in model.cells for k, (i, j) in enumerate(EDGES)}
    p = 1e-3
    f = np.zeros_like(nodes)
    for a, b_, c in outer:  # consistent load of uniform traction on a P2 triangle: corners 0, mid-edges A/3
        nrm = 0.5 * np.cross(nodes[b_] - nodes[a], nodes[c] - nodes[a])
        if nrm @ (nodes[a] - centre) < 0:
            nrm = -nrm
        for e in ((a, b_), (a, c), (b_, c)):
            f[edge_node[tuple(sorted(e))]] -= p * nrm / 3.0
    assert np.abs(f.sum(axis=0)).max() < 1e-12
    # remove rigid modes: fix the centre node, and two more DOFs of nodes on the axes, compatible with u = eps X
    kbulk = model.lam + 2.0 * model.mu / 3.0
    eps = -p / (3.0 * kbulk)
    u_exact = eps * (nodes - centre)
    n = nodes.shape[0]
    c0 = int(np.argmin(np.linalg.norm(nodes - centre, axis=1)))
    ax = int(np.argmin(np.linalg.norm(nodes - centre - [0.5, 0, 0], axis=1)))
    az = int(np.argmin(np.linalg.norm(nodes - centre - [0, 0, 0.5], axis=1)))
    fixed = np.array([3 * c0, 3 * c0 + 1, 3 * c0 + 2, 3 * ax + 1, 3 * ax + 2, 3 * az + 1])
    free = np.setdiff1d(np.arange(3 * n), fixed)
    u = u_exact.ravel().copy()
    u[free] = spsolve(K[free][:, free], f.ravel()[free] - K[free][:, fixed] @ u[fixed])
    np.testing.assert_allclose(u, u_exact.ravel(), atol=1e-9 * np.abs(u_exact).max())


@pytest.mark.parametrize("nu", (0.0, 0.49))
def test_cantilever_not_locked(nu):
    """The tissue's discretisation bends within 10 % of beam theory on a thin 5 mm strip and at the flap's
    thickness (the old linear slab: 0.23 / 0.03 on the thin strip)."""
    assert cantilever_ratio(nu) == pytest.approx(1.0, rel=0.10)
    assert cantilever_ratio(nu, thickness=THICKNESS) == pytest.approx(1.0, rel=0.10)
    assert cantilever_ratio(nu, element="p1") < 0.3  # the locking this replaces


def test_p2_rigid_rotation_gives_zero_force_and_rotated_tangent():
    nodes, cells = tet_slab_p2(2, 2, 1, 1.0, 1.0, 0.3)
    model = CorotationalP2.build(nodes, cells, 3.0, 0.45)
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1.0]]) @ \
        np.array([[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    x = nodes @ R.T + [0.3, -1.0, 2.0]
    assert np.abs(model.nodal_forces(x)).max() < 1e-12
    pat = Pattern(model.cells, nodes.shape[0], 3)
    Kx = pat.matrix(pat.assemble(model.stiffness_blocks(model.rotations_of(x)))).toarray()
    # central finite differences of the force at the rotated rest state
    rng = np.random.default_rng(0)
    dx = rng.normal(size=x.shape) * 1e-6
    df = model.nodal_forces(x + dx) - model.nodal_forces(x - dx)
    np.testing.assert_allclose(-df.ravel() / 2.0, Kx @ dx.ravel(), atol=1e-8 * np.abs(Kx @ dx.ravel()).max())


def test_p2_element_stiffness_has_six_rigid_modes_and_is_psd():
    nodes, cells = tet_slab_p2(1, 1, 1, 1.0, 1.0, 0.5)
    model = CorotationalP2.build(nodes, cells, 1.0, 0.49)
    ev = np.linalg.eigvalsh(model.k0)
    assert (ev > -1e-12 * ev.max()).all()
    assert ((np.abs(ev) < 1e-10 * ev.max(axis=1, keepdims=True)).sum(axis=1) == 6).all()


def test_p2_rejects_off_midpoint_nodes_and_reorients():
    nodes, cells = tet_slab_p2(1, 1, 1, 1.0, 1.0, 1.0)
    bad = nodes.copy()
    bad[cells[0, 4]] += 0.05
    with pytest.raises(ValueError, match="mid-edge node off its edge midpoint"):
        CorotationalP2.build(bad, cells, 1.0, 0.3)
    flipped = cells[:, [0, 2, 1, 3, 5, 4, 6, 7, 9, 8]]
    a = CorotationalP2.build(nodes, cells, 1.0, 0.3)
    b = CorotationalP2.build(nodes, flipped, 1.0, 0.3)
    np.testing.assert_allclose(a.volume, b.volume)
    assert (a.volume > 0).all()


def test_p2_lumped_mass_is_positive_and_conserves_mass():
    nodes, cells = tet_slab_p2(2, 3, 1, 1.0, 2.0, 0.4)
    model = CorotationalP2.build(nodes, cells, 1.0, 0.3)
    m = np.bincount(model.cells.ravel(), weights=(model.volume[:, None] * model.lumped_mass_shares()).ravel())
    assert m.min() > 0 and m.sum() == pytest.approx(0.8)


def test_p2_kronecker_tangents_match_the_element_blocks():
    """``stiffness_rotated`` (the integrator's fast path, ``((i,l),(a,b))`` order) holds the same numbers as
    ``stiffness_blocks`` for distinct random element rotations."""
    nodes, cells = tet_slab_p2(2, 2, 1, 1.0, 1.0, 0.3)
    model = CorotationalP2.build(nodes, cells, 3.0, 0.3)
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(model.cells.shape[0], 3, 3)))
    R = q * np.sign(np.linalg.det(q))[:, None, None]
    ne = R.shape[0]
    kron = model.stiffness_rotated(R).reshape(ne, 3, 3, 10, 10).transpose(0, 3, 1, 4, 2).reshape(ne, 30, 30)
    blocks = model.stiffness_blocks(R)
    np.testing.assert_allclose(kron, blocks, atol=1e-13 * np.abs(blocks).max())
    assert np.abs(blocks - model.stiffness_blocks(None)).max() > 1e-3 * np.abs(blocks).max()  # R matters
