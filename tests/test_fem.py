"""FEM kernel tests (docs/spec.md §1): forces vs energy, patch tests, stiffness properties, scikit-fem oracle."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from ltsgns_pyro.scenes import CorotationalP1, lame_parameters
from ltsgns_pyro.scenes.mesh import grid_triangles, tet_slab, trapezoid_plate
from ltsgns_pyro.scenes.system import Pattern

NU_3D = (-0.99, -0.9, 0.0, 0.49, 0.499)
NU_PLANE = (-0.99, -0.9, 0.0, 0.3, 0.49, 0.9, 0.99)


def rotation(dim: int, rng: np.random.Generator) -> np.ndarray:
    if dim == 2:
        a = rng.uniform(0.5, 2.5)
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def small_mesh(dim: int):
    if dim == 2:
        return trapezoid_plate(1.2, 0.2, n=4), grid_triangles(4, 4)
    return tet_slab(3, 3, 1.0, 1.0, 0.4)


def deformed(nodes: np.ndarray, rng: np.random.Generator, amp: float = 0.08) -> np.ndarray:
    d = nodes.shape[1]
    return nodes @ rotation(d, rng).T + amp * rng.normal(size=nodes.shape) + 0.3


@pytest.mark.parametrize("dim", [2, 3])
def test_forces_are_minus_energy_gradient(dim):
    rng = np.random.default_rng(dim)
    nodes, cells = small_mesh(dim)
    model = CorotationalP1.build(nodes, cells, 5000.0, 0.3)
    x = deformed(nodes, rng)
    f = model.nodal_forces(x)
    eps = 1e-6
    fd = np.zeros_like(x)
    for i in range(x.shape[0]):
        for k in range(dim):
            xp, xm = x.copy(), x.copy()
            xp[i, k] += eps
            xm[i, k] -= eps
            fd[i, k] = -(model.energy(xp) - model.energy(xm)) / (2 * eps)
    assert np.abs(f).max() > 10.0  # a real, non-trivial deformation
    np.testing.assert_allclose(f, fd, rtol=1e-6, atol=1e-6 * np.abs(f).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_warped_stiffness_is_force_jacobian_at_rotated_rest(dim):
    rng = np.random.default_rng(10 + dim)
    nodes, cells = small_mesh(dim)
    model = CorotationalP1.build(nodes, cells, 1000.0, 0.25)
    Q = rotation(dim, rng)
    x = nodes @ Q.T + 0.5
    _, R = model.forces_and_rotations(x)
    pat = Pattern(model.cells, nodes.shape[0], dim)
    K = pat.matrix(pat.assemble(model.stiffness_blocks(R))).toarray()
    eps = 1e-6
    fd = np.zeros_like(K)
    for j in range(x.size):
        xp, xm = x.ravel().copy(), x.ravel().copy()
        xp[j] += eps
        xm[j] -= eps
        fd[:, j] = -(model.nodal_forces(xp.reshape(x.shape)) - model.nodal_forces(xm.reshape(x.shape))).ravel()
        fd[:, j] /= 2 * eps
    np.testing.assert_allclose(K, fd, atol=1e-6 * np.abs(K).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_patch_rigid_motion_gives_zero_force(dim):
    rng = np.random.default_rng(20 + dim)
    nodes, cells = small_mesh(dim)
    model = CorotationalP1.build(nodes, cells, 5000.0, 0.45)
    for _ in range(3):
        x = nodes @ rotation(dim, rng).T + rng.normal(size=dim) * 5
        f = model.nodal_forces(x)
        assert np.abs(f).max() < 1e-9 * 5000.0
        np.testing.assert_allclose(model.jacobians(x), 1.0, rtol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("rotate", [False, True])
def test_patch_linear_strain_gives_exact_stress(dim, rotate):
    rng = np.random.default_rng(30 + dim)
    nodes, cells = small_mesh(dim)
    E, nu = 5000.0, 0.3
    lam, mu = lame_parameters(E, nu, dim)
    model = CorotationalP1.build(nodes, cells, E, nu)
    a = 0.02 * rng.normal(size=(dim, dim))
    eps_ = 0.5 * (a + a.T)
    Q = rotation(dim, rng) if rotate else np.eye(dim)
    F = Q @ (np.eye(dim) + eps_)
    x = nodes @ F.T + 1.0
    sigma = 2 * mu * eps_ + lam * np.trace(eps_) * np.eye(dim)
    P, _ = model.stress(x)
    np.testing.assert_allclose(P, np.broadcast_to(Q @ sigma, P.shape), rtol=1e-10, atol=1e-10 * E)
    # interior nodes of an affine field carry no net force
    f = model.nodal_forces(x)
    lo, hi = nodes.min(0), nodes.max(0)
    interior = np.all((nodes > lo + 1e-9) & (nodes < hi - 1e-9), axis=1) if dim == 3 else (
        (nodes[:, 1] > lo[1] + 1e-9) & (nodes[:, 1] < hi[1] - 1e-9)
        & ~np.isin(np.arange(len(nodes)) % 4, [0, 3]))
    assert interior.any() or dim == 3
    if interior.any():
        assert np.abs(f[interior]).max() < 1e-9 * E
    assert np.abs(f).max() > 1.0  # boundary nodes do carry the tractions


def _rigid_modes(dim: int) -> int:
    return 3 if dim == 2 else 6


@pytest.mark.parametrize("dim,nus", [(2, NU_PLANE), (3, NU_3D)])
def test_element_stiffness_symmetric_psd_with_rigid_kernel(dim, nus):
    rng = np.random.default_rng(40 + dim)
    nodes, cells = small_mesh(dim)
    for nu in nus:
        model = CorotationalP1.build(nodes, cells, 1000.0, nu)
        _, R = model.forces_and_rotations(deformed(nodes, rng, 0.05))
        K = model.stiffness_blocks(R)
        np.testing.assert_allclose(K, np.swapaxes(K, 1, 2), atol=1e-10 * np.abs(K).max())
        w = np.linalg.eigvalsh(K)  # [Ne, (d+1)d] ascending
        nz = _rigid_modes(dim)
        scale = w[:, -1:]
        assert np.all(np.abs(w[:, :nz]) < 1e-9 * scale), f"nu={nu}: rigid modes not in the kernel"
        assert np.all(w[:, nz:] > 1e-6 * scale), f"nu={nu}: element stiffness not positive on deformation modes"


@pytest.mark.parametrize("dim,nus", [(2, NU_PLANE), (3, NU_3D)])
def test_assembled_stiffness_positive_definite_with_fixed_dofs(dim, nus):
    rng = np.random.default_rng(50 + dim)
    nodes, cells = small_mesh(dim)
    pat = Pattern(CorotationalP1.build(nodes, cells, 1.0, 0.0).cells, nodes.shape[0], dim)
    fixed = np.flatnonzero(nodes[:, 1] <= nodes[:, 1].min() + 1e-12)
    free = np.setdiff1d(np.arange(nodes.size), (fixed[:, None] * dim + np.arange(dim)).ravel())
    for nu in nus:
        model = CorotationalP1.build(nodes, cells, 1000.0, nu)
        _, R = model.forces_and_rotations(deformed(nodes, rng, 0.05))
        K = pat.matrix(pat.assemble(model.stiffness_blocks(R))).toarray()
        np.testing.assert_allclose(K, K.T, atol=1e-10 * np.abs(K).max())
        w_full = np.linalg.eigvalsh(K)
        # PSD; translations are always in the kernel (the rotation mode only when all R agree)
        assert w_full[0] > -1e-9 * w_full[-1]
        assert np.sum(np.abs(w_full) < 1e-9 * w_full[-1]) >= dim
        w = np.linalg.eigvalsh(K[np.ix_(free, free)])
        assert w[0] > 1e-8 * w[-1], f"nu={nu}: constrained stiffness not positive definite"


def _skfem_stiffness(nodes, cells, E, nu, dim):
    skfem = pytest.importorskip("skfem")
    from skfem.models.elasticity import linear_elasticity

    lam, mu = lame_parameters(E, nu, 3)
    if dim == 2:
        lam = 2 * lam * mu / (lam + 2 * mu)  # plane-stress λ*
        mesh = skfem.MeshTri(nodes.T.copy(), cells.T.copy())
        elem = skfem.ElementVector(skfem.ElementTriP1())
    else:
        mesh = skfem.MeshTet(nodes.T.copy(), cells.T.copy())
        elem = skfem.ElementVector(skfem.ElementTetP1())
    basis = skfem.Basis(mesh, elem)
    K = skfem.asm(linear_elasticity(lam, mu), basis)
    perm = basis.nodal_dofs.T.ravel()  # our dof n*d+i -> skfem's dof
    return K[perm][:, perm].toarray()


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("nu", [-0.9, 0.0, 0.45])
def test_small_strain_stiffness_matches_scikit_fem(dim, nu):
    if dim == 2:
        nodes, cells = trapezoid_plate(1.2, 0.3, n=9), grid_triangles(9, 9)
    else:
        nodes, cells = tet_slab(5, 4, 1.0, 0.8, 0.2)
    E = 5000.0
    model = CorotationalP1.build(nodes, cells, E, nu)
    pat = Pattern(model.cells, nodes.shape[0], dim)
    K = pat.matrix(pat.assemble(model.stiffness_blocks(None))).toarray()
    K_ref = _skfem_stiffness(nodes, model.cells, E, nu, dim)
    assert np.abs(K_ref).max() > 100.0
    np.testing.assert_allclose(K, K_ref, atol=1e-9 * np.abs(K_ref).max())


def test_warped_stiffness_at_rest_equals_small_strain():
    nodes, cells = tet_slab(3, 3, 1.0, 1.0, 0.4)
    model = CorotationalP1.build(nodes, cells, 100.0, 0.2)
    _, R = model.forces_and_rotations(nodes)
    np.testing.assert_allclose(model.stiffness_blocks(R), model.stiffness_blocks(None), atol=1e-10)


@pytest.mark.parametrize("dim,nu", [(3, 0.5), (3, -1.0), (3, 0.7), (2, 1.0), (2, -1.2), (2, float("nan"))])
def test_poisson_ratio_out_of_range_is_rejected(dim, nu):
    with pytest.raises(ValueError, match="Poisson's ratio nu=.*outside the valid range"):
        lame_parameters(1000.0, nu, dim)


def test_plane_stress_accepts_nu_above_half():
    lam, mu = lame_parameters(1000.0, 0.7, 2)
    assert lam == pytest.approx(1000.0 * 0.7 / (1 - 0.49)) and mu == pytest.approx(1000.0 / 3.4)


def test_negative_youngs_modulus_is_rejected():
    with pytest.raises(ValueError, match="Young's modulus must be positive"):
        lame_parameters(-1.0, 0.3, 3)


def test_degenerate_triangle_is_rejected():
    nodes = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    cells = np.array([[0, 1, 3], [0, 1, 2]])
    with pytest.raises(ValueError, match=r"degenerate \(zero-area\) triangle 1"):
        CorotationalP1.build(nodes, cells, 1.0, 0.0)


def test_degenerate_tetrahedron_is_rejected():
    nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    with pytest.raises(ValueError, match=r"degenerate \(zero-volume\) tetrahedron 0"):
        CorotationalP1.build(nodes, np.array([[0, 1, 2, 3]]), 1.0, 0.0)


def test_inverted_input_elements_are_reoriented():
    nodes, cells = small_mesh(3)
    flipped = cells[:, [0, 2, 1, 3]]
    model = CorotationalP1.build(nodes, flipped, 1.0, 0.0)
    assert np.all(model.volume > 0)
    np.testing.assert_allclose(model.jacobians(nodes), 1.0)


def test_pattern_assembly_matches_dense_scatter():
    nodes, cells = small_mesh(2)
    model = CorotationalP1.build(nodes, cells, 10.0, 0.1)
    blocks = model.stiffness_blocks(None)
    pat = Pattern(model.cells, nodes.shape[0], 2)
    dense = np.zeros((nodes.size, nodes.size))
    dofs = (model.cells[:, :, None] * 2 + np.arange(2)).reshape(len(cells), -1)
    for e in range(len(cells)):
        dense[np.ix_(dofs[e], dofs[e])] += blocks[e]
    got = pat.matrix(pat.assemble(blocks))
    assert isinstance(got, sp.csr_matrix) and got.has_canonical_format
    np.testing.assert_allclose(got.toarray(), dense, atol=1e-12)
