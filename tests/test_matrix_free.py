"""The fast tissue solver: matrix-free stiffness products, grouped K₀, the reused ordering of
the preconditioner, the drift rule and the batched polar decomposition, each against a direct computation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from ltsgns_pyro.scenes import Simulator
from ltsgns_pyro.scenes.cholesky import CholmodReuse
from ltsgns_pyro.scenes.elasticity import _polar_3d
from ltsgns_pyro.scenes.elements import shared_element_model
from ltsgns_pyro.scenes.mesh import tet_slab_p2
from ltsgns_pyro.scenes.operator import LazyMatrix, RotatedStiffness
from ltsgns_pyro.scenes.ordering import dof_order, nested_dissection, node_graph
from ltsgns_pyro.scenes.quadratic import EDGES, CorotationalP2
from ltsgns_pyro.scenes.scene import EffectSpec, Scene
from ltsgns_pyro.scenes.solver import StepSolver, SymbolicReuse, factorize, galerkin_guess
from ltsgns_pyro.scenes.system import Pattern


def random_rotations(n: int, seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(n, 3, 3)))
    return q * np.sign(np.linalg.det(q))[:, None, None]


def slab_model(nu: float = 0.3, cells=(2, 3, 1)) -> tuple[np.ndarray, CorotationalP2]:
    nodes, tets = tet_slab_p2(*cells, 1.0, 1.5, 0.3)
    return nodes, CorotationalP2.build(nodes, tets, 2.0, nu)


def test_polar_matches_svd_polar_factor():
    """``R`` of ``F = R S`` equals ``U Vᵀ`` of the SVD for small and large stretches, to rounding."""
    rng = np.random.default_rng(0)
    R0 = random_rotations(200, 1)
    for scale in (0.02, 0.6):
        S = np.eye(3) + scale * rng.uniform(-1, 1, (200, 3, 3))
        S = 0.5 * (S + np.swapaxes(S, 1, 2)) + (scale * 2) * np.eye(3)  # SPD
        F = R0 @ S
        u, _, vt = np.linalg.svd(F)
        np.testing.assert_allclose(_polar_3d(F), u @ vt, atol=1e-12)


def test_k0_groups_reproduce_each_elements_stiffness():
    """A structured slab has 6 distinct ``K₀`` (the Kuhn tetrahedra); the grouped product equals the
    per-element one in both element orders, and a mesh with distinct elements is not grouped."""
    nodes, model = slab_model(cells=(4, 4, 1))
    order, bounds, k0t = model.k0_groups()
    assert k0t.shape[0] == 6 and bounds[-1] == model.cells.shape[0] and np.unique(order).size == order.size
    u = np.random.default_rng(2).normal(size=(model.cells.shape[0], 30))
    direct = np.matmul(model.k0, u[:, :, None])[:, :, 0]
    scale = np.abs(direct).max()
    np.testing.assert_allclose(model.k0_apply(u), direct, atol=1e-12 * scale)
    np.testing.assert_allclose(model.k0_apply(u[order], sorted_order=True), direct[order], atol=1e-12 * scale)
    # move the corner nodes, put the mid-edge nodes back on the edge midpoints: every element different
    corners = np.unique(model.cells[:, :4])
    moved = nodes.copy()
    moved[corners] += 0.02 * np.random.default_rng(4).uniform(-1, 1, (corners.size, 3)) * np.array([1, 1, 0.1])
    for k, (i, j) in enumerate(EDGES):
        moved[model.cells[:, 4 + k]] = 0.5 * (moved[model.cells[:, i]] + moved[model.cells[:, j]])
    distinct = CorotationalP2.build(moved, model.cells, 2.0, 0.3)
    assert distinct.k0_groups()[1] is None  # 96 > MAX_K0_GROUPS distinct K₀: not grouped
    ref = np.matmul(distinct.k0, u[:, :, None])[:, :, 0]
    np.testing.assert_allclose(distinct.k0_apply(u), ref, atol=1e-12 * np.abs(ref).max())


def test_matrix_free_stiffness_product_equals_assembled_matrix():
    """``RotatedStiffness.matvec`` equals the assembled ``Σ R K₀ Rᵀ`` times a vector for distinct random
    element rotations; ``data()`` assembles once per rotation update."""
    nodes, model = slab_model()
    n = nodes.shape[0]
    pat = Pattern(model.cells, n, 3)
    op = RotatedStiffness(model, n, lambda R: pat.assemble(model.stiffness_blocks(R)))
    R = random_rotations(model.cells.shape[0], 5)
    op.update(R)
    p = np.random.default_rng(6).normal(size=3 * n)
    K = pat.matrix(op.data())
    ref = K @ p
    np.testing.assert_allclose(op.matvec(p), ref, atol=1e-12 * np.abs(ref).max())
    op.data()
    assert op.assemblies == 1
    op.update(random_rotations(model.cells.shape[0], 7))
    assert np.abs(op.matvec(p) - ref).max() > 1e-3 * np.abs(ref).max()  # the rotations matter


def spd_system(seed: int = 0):
    nodes, model = slab_model(cells=(4, 4, 1))
    n = nodes.shape[0]
    pat = Pattern(model.cells, n, 3)
    mass = np.full(3 * n, 1e-3)
    data = pat.assemble(model.stiffness_blocks(random_rotations(model.cells.shape[0], seed)))
    data[pat.dof_diag] += mass
    free = np.arange(9, 3 * n)  # three nodes held: A_ff is SPD
    _, tmpl = pat.submatrix_map(free, free, "csc")
    return pat.matrix(data).tocsc()[free][:, free].tocsc(), tmpl


def test_reused_ordering_factorisation_solves_like_a_direct_solve():
    """The ``NATURAL``-order factorisation of the permuted matrix (``SymbolicReuse``) has the fill of the
    first one and solves to float32 accuracy; a preconditioned CG with it equals ``spsolve`` to ``rtol``."""
    a, _ = spd_system(0)
    a2, _ = spd_system(1)
    first = factorize(a)
    reuse = SymbolicReuse(a, first)
    assert reuse.matches(a2)
    lu, q = reuse.factorize(a2, dtype=np.float64)
    assert lu.L.nnz + lu.U.nnz == first.L.nnz + first.U.nnz
    b = np.random.default_rng(8).normal(size=a.shape[0])
    x = np.empty_like(b)
    x[q] = lu.solve(b[q])
    exact = spsolve(a2, b)
    np.testing.assert_allclose(x, exact, atol=1e-8 * np.abs(exact).max())
    solver = StepSolver(rtol=1e-10, direct_max_dofs=0)
    for mat in (a, a2, a):  # second and third: CG preconditioned with a factorisation of another matrix
        solver._stale = True  # refactorise each time: the second uses the reused ordering
        y = solver.solve(mat, b, key=1.0)
        ref = spsolve(mat, b)
        np.testing.assert_allclose(y, ref, atol=1e-8 * np.abs(ref).max())
    assert solver._perm is not None and solver.factorizations == 3
    z = solver.solve(a2, b, key=1.0)  # stale preconditioner (factorised for a): more iterations, same answer
    np.testing.assert_allclose(z, spsolve(a2, b), atol=1e-8 * np.abs(ref).max())


def test_lazy_matrix_is_solved_like_its_assembled_matrix():
    """A :class:`LazyMatrix` (product + on-demand assembly) gives the solution of its matrix, assembling only
    for the factorisation."""
    a, _ = spd_system(2)
    calls = []

    def assemble():
        calls.append(1)
        return a

    lazy = LazyMatrix(a.shape[0], lambda p: a @ p, assemble)
    b = np.random.default_rng(9).normal(size=a.shape[0])
    solver = StepSolver(rtol=1e-10, direct_max_dofs=0)
    for _ in range(3):
        x = solver.solve(lazy, b, key=0.5)
    ref = spsolve(a, b)
    np.testing.assert_allclose(x, ref, atol=1e-8 * np.abs(ref).max())
    assert len(calls) == 1 and isinstance(lazy.assembled(), sp.csc_matrix)


def test_drift_rule_refactorises_once_lost_iterations_pay():
    """The iterations of each solve above the fewest since the factorisation are summed; the solve after the
    sum reaches ``factor_cost`` refactorises (and not earlier). Bad values are refused naming the field."""
    a, _ = spd_system(3)
    drifted = (a + 1e-3 * sp.diags(a.diagonal())).tocsc()  # the factorisation of a preconditions it moderately
    b = np.ones(a.shape[0])
    solver = StepSolver(rtol=1e-10, direct_max_dofs=0, factor_cost=6, refactor_iter=None)
    solver.solve(a, b, key=1.0)
    fewest, excess, history, refactored = solver.cg_iterations, 0, [], False
    for _ in range(12):
        before, facts = solver.cg_iterations, solver.factorizations
        x = solver.solve(drifted, b, key=1.0)
        if solver.factorizations > facts:
            refactored = True
            break
        its = solver.cg_iterations - before
        assert its > fewest  # the drifted matrix needs more iterations than the factorised one
        fewest = min(fewest, its)
        excess += its - fewest
        history.append(excess)
    ref = spsolve(drifted, b)
    np.testing.assert_allclose(x, ref, atol=1e-8 * np.abs(ref).max())
    # refactorised on the first solve after the summed excess reached factor_cost, not earlier
    assert refactored and history[-1] >= 6 and (len(history) == 1 or history[-2] < 6)
    for bad in (0, -3):
        with pytest.raises(ValueError, match="factor_cost"):
            StepSolver(factor_cost=bad)


def small_tissue_scene() -> Scene:
    """A 4 × 4 × 1-cell P2 flap (729 DOFs) clamped at its base, pulled at its top row, under gravity."""
    nodes, tets = tet_slab_p2(4, 4, 1, 0.1, 0.1, 0.01)
    base = np.flatnonzero(nodes[:, 1] < 1e-9)
    top = np.flatnonzero(nodes[:, 1] > 0.1 - 1e-9)
    return Scene(
        nodes=nodes, cells=tets, youngs_modulus=2e4, poisson_ratio=0.45, density=1000.0,
        boundary={"fixed": base, "gripper": top},
        effects=[EffectSpec("elasticity"), EffectSpec("lumped_mass"),
                 EffectSpec("rayleigh_damping", {"alpha": 0.1, "beta": 0.1}),
                 EffectSpec("gravity", {"g": (0.0, -9.81, 0.0)}),
                 EffectSpec("fixed_nodes", {"nodes": "fixed"}),
                 EffectSpec("kinematic_nodes", {"nodes": "gripper", "velocity": (0.02, -0.05, 0.03)})],
        dt=0.01, substeps=2, name="small tissue")


def test_matrix_free_trajectory_matches_assembled_solver():
    """The same scene with the matrix-free products and with the matrix assembled every sub-step: the
    positions agree to the CG tolerance (≤ 1e-8 of the largest displacement) and the matrix-free run assembles
    the stiffness only for its factorisations."""
    out = {}
    for mf in (False, True):
        sim = Simulator(small_tissue_scene())
        sim.solver.direct_max = 0  # CG with the reused preconditioner also on this small system
        sim.matrix_free = mf
        sim.settle(3)
        out[mf] = sim.run(12).positions
        if mf:
            op = sim.effects[0]._operator
            assert op.assemblies == sim.solver.factorizations and op.products > 24
    disp = np.abs(out[False] - out[False][0]).max()
    assert disp > 1e-3
    assert np.abs(out[True] - out[False]).max() <= 1e-8 * disp


def test_contact_scenes_keep_the_assembled_matrix():
    """Contact effects scale their penalty by the assembled ``diag(A)``: their scenes are never matrix-free."""
    scene = small_tissue_scene()
    poke = Scene(scene.nodes, scene.cells, 2e4, 0.3, density=1000.0, boundary={"fixed": scene.boundary["fixed"]},
                 effects=[EffectSpec("elasticity"), EffectSpec("lumped_mass"), EffectSpec("rayleigh_damping"),
                          EffectSpec("fixed_nodes", {"nodes": "fixed"}),
                          EffectSpec("sphere_contact", {"radius": 0.01, "center": (0.0, 0.05, 0.02),
                                                        "velocity": (0.0, 0.0, -0.1)})], name="poke")
    sim = Simulator(poke)
    sim.matrix_free = True
    assert not sim.matrix_free and Simulator(scene).matrix_free


def test_nested_dissection_fills_less_and_solves():
    """The node order is a permutation that fills less than SuperLU's minimum degree on a thin P2 slab (1.54 M
    against 1.73 M entries); the solver given node coordinates factorises in that order, solves to ``rtol``."""
    nodes, tets = tet_slab_p2(8, 8, 2, 0.1, 0.1, 0.005)  # a thin flap like the tissue (4326 free DOFs)
    model = CorotationalP2.build(nodes, tets, 2.0, 0.3)
    pat = Pattern(model.cells, nodes.shape[0], 3)
    data = pat.assemble(model.stiffness_blocks(random_rotations(model.cells.shape[0], 14)))
    data[pat.dof_diag] += 1e-3
    a = pat.matrix(data).tocsc()[9:][:, 9:].tocsc()  # three nodes held
    coords = nodes[3:]
    edges = node_graph(a, 3)
    order = nested_dissection(coords, edges, leaf=8)
    assert np.array_equal(np.sort(order), np.arange(coords.shape[0]))
    lu = factorize(a)
    q = dof_order(order, 3)
    nd = factorize(a[q][:, q].tocsc(), "NATURAL")
    assert nd.L.nnz + nd.U.nnz < lu.L.nnz + lu.U.nnz
    b = np.random.default_rng(10).normal(size=a.shape[0])
    ref = spsolve(a, b)
    solver = StepSolver(rtol=1e-10, direct_max_dofs=0)
    solver.node_coords, solver.cholmod = coords, False  # SuperLU's LU in the nested-dissection order
    y = solver.solve(a, b, key=1.0)
    np.testing.assert_array_equal(solver._symbolic.q, q)
    np.testing.assert_allclose(y, ref, atol=1e-8 * np.abs(ref).max())
    solver = StepSolver(rtol=1e-10, direct_max_dofs=0)
    solver.node_coords = coords  # default: CHOLMOD's Cholesky factor in the same order
    y = solver.solve(a, b, key=1.0)
    assert isinstance(solver._lu, CholmodReuse) and solver._symbolic is None
    np.testing.assert_allclose(y, ref, atol=1e-8 * np.abs(ref).max())
    assert solver.cg_iterations <= 1  # a float64 Cholesky factor of the matrix itself: (nearly) exact


def test_cholmod_factor_solves_every_matrix_on_its_pattern_and_refuses_an_indefinite_one():
    """:class:`CholmodReuse` (one symbolic analysis, refactorised per matrix) solves each SPD matrix of the
    pattern to float64 accuracy; a non-positive-definite one raises ``ArithmeticError`` (the solver then
    factorises with SuperLU instead)."""
    a, _ = spd_system(0)
    a2, _ = spd_system(1)
    order = np.random.default_rng(3).permutation(a.shape[0])  # any elimination order is exact
    chol = CholmodReuse(a, order)
    b = np.random.default_rng(4).normal(size=a.shape[0])
    for mat in (a, a2, a):
        assert chol.matches(mat)
        chol.factorize(mat)
        ref = spsolve(mat, b)
        np.testing.assert_allclose(chol.solve(b), ref, atol=1e-10 * np.abs(ref).max())
    assert not chol.matches(a[1:][:, 1:].tocsc())
    indefinite = (a - 2.0 * sp.identity(a.shape[0]) * a.diagonal().max()).tocsc()
    with pytest.raises(ArithmeticError):
        chol.factorize(indefinite)
    chol.factorize(a2)  # usable again after the refusal
    np.testing.assert_allclose(chol.solve(b), spsolve(a2, b), atol=1e-10 * np.abs(spsolve(a2, b)).max())
    solver = StepSolver(rtol=1e-10, direct_max_dofs=0)
    solver.node_coords = np.repeat(np.arange(a.shape[0] // 3, dtype=np.float64)[:, None], 3, axis=1)
    assert solver._factor_cholmod(a) and not solver._factor_cholmod(indefinite)  # False: SuperLU factorises
    assert solver.cholmod_fallbacks == 1  # counted, not silent


@pytest.mark.parametrize("mode", [0, 1])
def test_cholmod_refuses_an_indefinite_matrix_whatever_the_process_wide_options(mode):
    """CHOLMOD's options are global; a simplicial ``L D Lᵀ`` (supernodal 0 / 1) would factor an indefinite
    matrix without error. :class:`CholmodReuse` forces the supernodal ``L Lᵀ`` and restores the caller's
    setting; non-finite entries are refused too."""
    from cvxopt import cholmod

    a, _ = spd_system(0)
    indefinite = (a - 2.0 * sp.identity(a.shape[0]) * a.diagonal().max()).tocsc()
    old = dict(cholmod.options)
    cholmod.options["supernodal"] = mode
    try:
        chol = CholmodReuse(a, np.arange(a.shape[0]))
        with pytest.raises(ArithmeticError):
            chol.factorize(indefinite)
        bad = a.copy()
        bad.data[0] = np.nan
        with pytest.raises(ArithmeticError):
            chol.factorize(bad)
        assert cholmod.options["supernodal"] == mode
    finally:
        cholmod.options.clear()
        cholmod.options.update(old)


def rotated_slab_operator(seed: int) -> tuple[int, RotatedStiffness]:
    """Node count and the matrix-free stiffness of ``slab_model()`` at random element rotations (``seed``)."""
    nodes, model = slab_model()
    n = nodes.shape[0]
    pat = Pattern(model.cells, n, 3)
    op = RotatedStiffness(model, n, lambda R: pat.assemble(model.stiffness_blocks(R)))
    op.update(random_rotations(model.cells.shape[0], seed))
    return n, op


def test_free_matvec_equals_full_product_on_the_free_dofs():
    """``RotatedStiffness.free_matvec`` is ``(K p)_f`` with the prescribed DOFs of ``p`` zero."""
    n, op = rotated_slab_operator(11)
    free = np.arange(12, 3 * n - 6)
    pf = np.random.default_rng(12).normal(size=free.size)
    p = np.zeros(3 * n)
    p[free] = pf
    ref = op.matvec(p)[free]
    np.testing.assert_allclose(op.free_matvec(free)(pf), ref, atol=1e-12 * np.abs(ref).max())


def test_galerkin_guess_is_the_best_approximation_in_the_span():
    """Exact when the solution lies in the span; otherwise no other combination of the basis (here: the
    basis vectors and their extrapolation ``2 v₁ − v₂``) has a smaller error in the ``A``-norm."""
    a, _ = spd_system(5)
    rng = np.random.default_rng(13)
    x = rng.normal(size=a.shape[0])
    basis = np.stack([x + 0.1 * rng.normal(size=x.size), 0.5 * x, rng.normal(size=x.size)], axis=1)
    np.testing.assert_allclose(galerkin_guess(a, a @ x, basis), x, atol=1e-9 * np.abs(x).max())
    basis = np.stack([x + 0.1 * rng.normal(size=x.size), x + 0.2 * rng.normal(size=x.size)], axis=1)
    g = galerkin_guess(a, a @ x, basis)

    def err(y):
        return (y - x) @ (a @ (y - x))

    assert err(g) < min(err(basis[:, 0]), err(basis[:, 1]), err(2 * basis[:, 0] - basis[:, 1]))


def test_shared_models_and_patterns_are_cached_per_mesh_and_material():
    """One model per (mesh, material) and one pattern per mesh; another material or mesh builds a new one."""
    nodes, tets = tet_slab_p2(2, 2, 1, 1.0, 1.0, 0.2)
    m1 = shared_element_model(nodes, tets, 2.0, 0.3)
    assert shared_element_model(nodes.copy(), tets.copy(), 2.0, 0.3) is m1
    assert shared_element_model(nodes, tets, 2.0, 0.31) is not m1
    assert shared_element_model(nodes * 1.5, tets, 2.0, 0.3) is not m1
    p1 = Pattern.shared(m1.cells, nodes.shape[0], 3)
    assert Pattern.shared(m1.cells.copy(), nodes.shape[0], 3) is p1
    assert Pattern.shared(m1.cells, nodes.shape[0] + 1, 3) is not p1


def test_free_matvec_of_a_block_equals_column_products():
    """A block ``[n_free, m]`` gives the products of its columns."""
    n, op = rotated_slab_operator(15)
    free = np.arange(12, 3 * n)
    block = np.random.default_rng(16).normal(size=(free.size, 5))
    prod = op.free_matvec(free)
    ref = np.stack([prod(block[:, j]) for j in range(5)], axis=1)
    np.testing.assert_allclose(prod(block), ref, atol=1e-12 * np.abs(ref).max())
