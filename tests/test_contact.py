"""Contact convergence tests (docs/spec.md §1): segment gaps, velocity consistency, time refinement."""

from __future__ import annotations

import numpy as np
import pytest

from ltsgns_pyro.scenes import Simulator, build_plate_scene, generate_plate
from ltsgns_pyro.scenes.contact import segment_gaps
from ltsgns_pyro.scenes.refinement import edge_penetration, relative_rms

# seeds whose disk lands near a top corner or on an edge midpoint (the hard cases for contact)
HARD = (53917133, 1835504127, 3831201730)


def test_segment_gaps_match_dense_sampling():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(6, 2))
    segs = np.array([[0, 1], [2, 3], [4, 5], [1, 2]])
    c, r = np.array([0.1, -0.2]), 0.7
    g, s, n = segment_gaps(pts, segs, c, r)
    u = np.linspace(0.0, 1.0, 20001)
    for k, (a, b) in enumerate(segs):
        p = pts[a] + u[:, None] * (pts[b] - pts[a])
        d = np.linalg.norm(p - c, axis=1)
        assert g[k] == pytest.approx(d.min() - r, abs=1e-8)
        assert s[k] == pytest.approx(u[np.argmin(d)], abs=1e-3)
        np.testing.assert_allclose(n[k], (p[np.argmin(d)] - c) / d.min(), atol=1e-3)


def test_contact_moves_positions_only_through_the_velocity():
    """No projection: every sub-step ends with ``x₁ = x₀ + h v₁`` for every node, in contact or not."""
    scene, _ = build_plate_scene(HARD[0], 0.49)
    sim = Simulator(scene)
    h = scene.dt / sim.substeps
    sim.run(30)  # the disk is in contact from frame 25
    contact = sim.effects[-1]
    assert (contact.segment_gaps(sim.x, sim.t) < 1e-6).any()
    x0 = sim.x.copy()
    sim.step(h, sim.t + h)
    np.testing.assert_allclose(sim.x, x0 + h * sim.v, rtol=0, atol=1e-14)


@pytest.mark.parametrize("seed", HARD[:2])
def test_edge_penetration_below_tolerance(seed):
    for nu in (-0.9, 0.49):
        assert edge_penetration(generate_plate(seed, nu)) <= 1e-3


def test_plate_contact_converges_under_refinement():
    """Default sub-steps vs 4x refined: <= 1 % RMS of the largest displacement."""
    a = generate_plate(HARD[0], 0.49)
    b = generate_plate(HARD[0], 0.49, substeps=4 * a.params["substeps"])
    assert a.params["substeps"] == 2 and b.params["substeps"] == 8
    err = relative_rms(a, b)
    assert err <= 0.01
    assert err > 0.0  # genuinely different runs


@pytest.mark.slow
@pytest.mark.parametrize("seed", HARD)
@pytest.mark.parametrize("nu", (-0.9, 0.0, 0.49))
def test_plate_refined_16x_converges_and_never_inverts(seed, nu):
    """16x refined runs complete (no inversion: SimulationError would raise) and match the default run."""
    a = generate_plate(seed, nu)
    b = generate_plate(seed, nu, substeps=16 * a.params["substeps"])
    assert relative_rms(a, b) <= 0.01
    assert edge_penetration(a) <= 1e-3 and edge_penetration(b) <= 1e-3
