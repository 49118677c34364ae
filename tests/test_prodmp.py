"""ProDMP basis definition, closed form vs RK4, interpolation, numerical safety and gradients (docs/spec.md §4)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy import integrate

from ltsgns_pyro.graph import AnchorGraphBuilder
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.nn import ProDMP, rk4_prodmp, tau_from_logit

F64 = torch.float64
TAU_MIN, TAU_RANGE = ModelConfig().tau_min, ModelConfig().tau_range  # their one home


@pytest.fixture(scope="module")
def prodmp() -> ProDMP:
    return ProDMP(tau_min=TAU_MIN)


def _random_systems(n: int, seed: int, weight_std: float = 1.0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    w = weight_std * torch.randn(n, 10, generator=g, dtype=F64)
    goal, y0, dy0 = (torch.randn(n, generator=g, dtype=F64) for _ in range(3))
    tau = torch.linspace(0.3, 3.3, n, dtype=F64)
    return w, goal, tau, y0, dy0


@pytest.mark.parametrize(
    "kwargs, weight_std",
    [
        ({}, 1.0),  # the reference: phase basis, auto-scaled
        ({"auto_scale": False}, 1000.0),  # bare phase basis: columns peak at ~1e-3
        ({"bandwidth_factor": 2.0}, 1.0),  # the reference library's default bandwidth
        ({"relative_goal": False}, 1.0),
        ({"basis": "time"}, 1.0),
        ({"basis": "time", "auto_scale": False}, 1.0),
        ({"basis": "time", "auto_scale": False, "forcing_scale": 1.0}, 150.0),
    ],
)
def test_matches_rk4(kwargs: dict, weight_std: float) -> None:
    p = ProDMP(tau_min=TAU_MIN, **kwargs)
    w, goal, tau, y0, dy0 = _random_systems(24, seed=1, weight_std=weight_std)
    times, ref = rk4_prodmp(p, w, goal, tau, y0, dy0, num_steps=2000)
    y = p.positions(w, goal, tau, y0, times, dy0)
    # the forcing must matter: trajectories move well away from the pure spring solution
    spring = p.positions(torch.zeros_like(w), goal, tau, y0, times, dy0)
    assert (ref - spring).abs().max() > 0.3
    assert (y - ref).abs().max().item() < 1e-4
    # zero initial velocity (the default) also matches
    _, ref0 = rk4_prodmp(p, w[:4], goal[:4], tau[:4], y0[:4], None, num_steps=2000)
    assert (p.positions(w[:4], goal[:4], tau[:4], y0[:4], times) - ref0).abs().max().item() < 1e-4


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exact_initial_position(prodmp: ProDMP, dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(2)
    n = 50
    w = 10 * torch.randn(n, 10, generator=g).to(dtype)
    goal, y0, dy0 = (torch.randn(n, generator=g).to(dtype) for _ in range(3))
    tau = (0.3 + 3 * torch.rand(n, generator=g)).to(dtype)
    times = torch.tensor([0.0, 0.5, 1.0], dtype=dtype)
    y = prodmp.positions(w, goal, tau, y0, times, dy0)
    assert torch.equal(y[:, 0], y0)
    assert not torch.equal(y[:, 1], y0)


def test_grid_points_and_midpoints(prodmp: ProDMP) -> None:
    h = prodmp.grid_step
    j = torch.tensor([0, 1, 17, 1000, 12345, prodmp.phi_grid.shape[0] - 2])
    on = prodmp.weight_basis(j.to(F64) * h)
    torch.testing.assert_close(on, prodmp.phi_grid[j], rtol=0, atol=1e-12)
    mid = prodmp.weight_basis((j.to(F64) + 0.5) * h)
    torch.testing.assert_close(mid, 0.5 * (prodmp.phi_grid[j] + prodmp.phi_grid[j + 1]), rtol=0, atol=1e-12)
    # a time query t with tau hits the grid value at s = t / tau
    tau = torch.tensor(0.75, dtype=F64)
    t = j[3].to(F64) * h * tau
    torch.testing.assert_close(prodmp.weight_basis(t / tau), prodmp.phi_grid[j[3]], rtol=0, atol=1e-12)


@pytest.mark.parametrize("basis", ["phase", "time"])
def test_arbitrary_times_match_quadrature(basis: str) -> None:
    """Interpolated basis at off-grid s equals an adaptive quadrature of the convolution integral."""
    prodmp = ProDMP(tau_min=TAU_MIN, basis=basis)
    g = torch.Generator().manual_seed(3)
    s_values = torch.rand(6, generator=g, dtype=F64) * 2.0 + 1e-3
    basis_values = prodmp.weight_basis(s_values)
    for si, row in zip(s_values.tolist(), basis_values, strict=True):
        for i in (0, 4, 9):
            def integrand(sig: float, si: float = si, i: int = i) -> float:
                sig_t = torch.tensor(sig, dtype=F64)
                kern = prodmp.impulse_response(torch.tensor(si - sig, dtype=F64))
                return float(kern * prodmp.forcing_basis(sig_t)[i])

            val, _ = integrate.quad(integrand, 0.0, si, limit=200, epsabs=1e-14)
            val *= prodmp.weight_scale[i].item()  # auto-scaled columns (peak 1)
            assert abs(row[i].item() - val) < 1e-6, (si, i)
    # normalised basis sums to one everywhere, also far beyond the last centre
    rbf = prodmp.normalized_rbf(torch.linspace(0, 3.4, 200, dtype=F64))
    torch.testing.assert_close(rbf.sum(-1), torch.ones(200, dtype=F64))


def _reference_phase_forcing(s: np.ndarray, num_basis: int, alpha_x: float, factor: float) -> np.ndarray:
    """``x(s) * phi_hat(x(s))`` of Li et al. (2023), written out independently with NumPy -> ``[len(s), W]``."""
    spacing = 1.0 / (num_basis - 1)
    s_c = np.arange(num_basis) * spacing  # centre times on [0, 1]
    x_c, x_next = np.exp(-alpha_x * s_c), np.exp(-alpha_x * (s_c + spacing))  # next centre (one beyond s = 1)
    b = factor / (x_next - x_c) ** 2
    x = np.exp(-alpha_x * s)[:, None]
    phi = np.exp(-0.5 * b * (x - x_c) ** 2)
    return x * phi / phi.sum(-1, keepdims=True)


@pytest.mark.parametrize("factor", [1.0, 2.0])
def test_phase_basis_definition(factor: float) -> None:
    p = ProDMP(tau_min=TAU_MIN, bandwidth_factor=factor, auto_scale=False)
    # centres: times evenly spaced on [0, 1], mapped to the phase
    torch.testing.assert_close(p.centers, torch.linspace(0, 1, 10, dtype=F64), rtol=0, atol=1e-15)
    x_c = torch.exp(-2.0 * torch.arange(10, dtype=F64) / 9)
    torch.testing.assert_close(p.phase_centers, x_c, rtol=1e-14, atol=0)
    # bandwidths from the spacing to the next centre; the last uses x(1 + 1/9)
    gaps = torch.cat([x_c[1:], torch.tensor([math.exp(-2.0 * 10 / 9)], dtype=F64)]) - x_c
    torch.testing.assert_close(p.bandwidths, factor / gaps**2, rtol=1e-12, atol=0)
    assert p.bandwidths[0].item() == pytest.approx(factor / (math.exp(-2 / 9) - 1) ** 2, rel=1e-12)
    assert p.bandwidths[-1].item() == pytest.approx(factor / (math.exp(-20 / 9) - math.exp(-2)) ** 2, rel=1e-12)
    # normalised Gaussians in x and the forcing x * sum phi_hat w with no alpha * beta factor
    s = np.concatenate([np.linspace(0.0, 3.4, 301), [1.0 / 9, 0.5, 1.0, 6.0, 20.0]])
    ref = _reference_phase_forcing(s, 10, 2.0, factor)
    st = torch.from_numpy(s)
    rbf = p.normalized_rbf(st)
    torch.testing.assert_close(rbf.sum(-1), torch.ones(len(s), dtype=F64), rtol=0, atol=1e-14)
    torch.testing.assert_close(rbf * torch.exp(-2.0 * st)[:, None], torch.from_numpy(ref), rtol=1e-12, atol=1e-15)
    assert p.forcing_scale == 1.0
    torch.testing.assert_close(p.forcing_basis(st), torch.from_numpy(ref), rtol=1e-12, atol=1e-15)
    # at its own centre time each RBF is the largest (the ordering of the basis follows time)
    assert torch.equal(p.normalized_rbf(p.centers).argmax(-1), torch.arange(10))


def test_time_basis_definition() -> None:
    p = ProDMP(tau_min=TAU_MIN, basis="time", auto_scale=False, bandwidth_factor=1.5)
    s = torch.linspace(0.0, 3.4, 101, dtype=F64)
    phi = torch.exp(-0.5 * ((s[:, None] - torch.linspace(0, 1, 10, dtype=F64)) / (1.5 / 9)) ** 2)
    ref = 25.0**2 / 4 * torch.exp(-2.0 * s)[:, None] * phi / phi.sum(-1, keepdim=True)
    torch.testing.assert_close(p.forcing_basis(s), ref, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("basis", ["phase", "time"])
def test_ode_residual_of_closed_form(basis: str) -> None:
    """The closed form solves y'' = alpha (beta (g - y) - y') + f(s) with f from the definition (tau = 1)."""
    p = ProDMP(tau_min=TAU_MIN, basis=basis, auto_scale=False)
    g = torch.Generator().manual_seed(11)
    w = (1000.0 if basis == "phase" else 1.0) * torch.randn(3, 10, generator=g, dtype=F64)
    goal, y0, dy0 = (torch.randn(3, generator=g, dtype=F64) for _ in range(3))
    h = 2e-3
    s = torch.linspace(0.05, 1.0, 40, dtype=F64)
    stencil = torch.stack([s - h, s, s + h], dim=-1).reshape(-1)  # three points per s
    y = p.positions(w, goal, torch.ones(3, dtype=F64), y0, stencil, dy0).reshape(3, 40, 3)
    d1 = (y[..., 2] - y[..., 0]) / (2 * h)
    d2 = (y[..., 2] - 2 * y[..., 1] + y[..., 0]) / h**2
    if basis == "phase":
        forcing = torch.from_numpy(_reference_phase_forcing(s.numpy(), 10, 2.0, 1.0)) @ w.T  # [40, 3]
    else:
        forcing = p.forcing_basis(s) @ w.T
    rhs = 25.0 * (25.0 / 4 * ((y0 + goal)[:, None] - y[..., 1]) - d1) + forcing.T
    assert (d2 - rhs).abs().max() < 2e-3 * rhs.abs().max()
    assert forcing.abs().max() > 0.3 * rhs.abs().max()  # the forcing is a large part of the dynamics


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_no_overflow_any_tau(prodmp: ProDMP, dtype: torch.dtype) -> None:
    o = torch.tensor([-80.0, -20.0, -3.0, 0.0, 3.0, 20.0, 80.0], dtype=dtype)
    tau = tau_from_logit(o, TAU_MIN, TAU_RANGE).requires_grad_(True)  # spans [0.3, 3.3] including both ends
    assert tau.min() >= 0.3 and tau.max() <= 3.3
    w = (1e3 * torch.randn(7, 10)).to(dtype).requires_grad_(True)
    goal = torch.randn(7, dtype=dtype, requires_grad=True)
    times = torch.linspace(0.0, 1.2, 301, dtype=dtype)  # includes s beyond the grid end (clamped)
    y = prodmp.positions(w, goal, tau, torch.zeros(7, dtype=dtype), times, torch.ones(7, dtype=dtype))
    assert torch.isfinite(y).all()
    y.sum().backward()
    for t in (w, goal, tau):
        assert torch.isfinite(t.grad).all()
    basis = prodmp.basis(torch.tensor([0.0, 1.0, prodmp.s_max, 1e3], dtype=dtype))
    assert torch.isfinite(basis).all() and basis.shape == (4, 11)


def test_float32_agrees_with_float64(prodmp: ProDMP) -> None:
    w, goal, tau, y0, dy0 = _random_systems(16, seed=4)
    times = torch.linspace(0, 1, 51, dtype=F64)
    y64 = prodmp.positions(w, goal, tau, y0, times, dy0)
    y32 = prodmp.positions(*(a.float() for a in (w, goal, tau, y0, times, dy0)))
    assert (y32.double() - y64).abs().max() < 2e-5


def test_broadcasting_over_samples_tasks_nodes_dofs(prodmp: ProDMP) -> None:
    g = torch.Generator().manual_seed(5)
    S, B, N, D, Q = 3, 2, 4, 2, 7
    w = torch.randn(S, B, N, D, 10, generator=g, dtype=F64)
    goal = torch.randn(S, B, N, D, generator=g, dtype=F64)
    tau = 0.3 + 3 * torch.rand(S, B, N, 1, generator=g, dtype=F64)  # one tau per node, shared by DOFs
    y0 = torch.randn(B, N, D, generator=g, dtype=F64)  # shared by samples
    times = torch.rand(B, 1, 1, Q, generator=g, dtype=F64)  # per task
    y = prodmp.positions(w, goal, tau, y0, times)
    assert y.shape == (S, B, N, D, Q)
    for s, b, n, d in [(0, 0, 0, 0), (2, 1, 3, 1), (1, 0, 2, 1)]:
        one = prodmp.positions(w[s, b, n, d], goal[s, b, n, d], tau[s, b, n, 0], y0[b, n, d], times[b, 0, 0])
        torch.testing.assert_close(y[s, b, n, d], one, rtol=0, atol=1e-12)


@pytest.mark.parametrize("basis", ["phase", "time"])
def test_auto_scale_is_weight_rescaling(basis: str) -> None:
    plain, scaled = ProDMP(tau_min=TAU_MIN, basis=basis, auto_scale=False), ProDMP(tau_min=TAU_MIN, basis=basis)
    assert scaled.auto_scale  # on by default, as in the reference configuration
    # every column peaks at exactly +1 (within the default grid, which holds all the peaks)
    torch.testing.assert_close(scaled.phi_grid.amax(0), torch.ones(10, dtype=F64), rtol=0, atol=1e-12)
    assert scaled.phi_grid.min() > -1e-12
    w, goal, tau, y0, dy0 = _random_systems(8, seed=6)
    times = torch.linspace(0, 1, 33, dtype=F64)
    torch.testing.assert_close(
        scaled.positions(w, goal, tau, y0, times, dy0),
        plain.positions(w * scaled.weight_scale, goal, tau, y0, times, dy0),
    )


@pytest.mark.parametrize("basis", ["phase", "time"])
def test_auto_scale_uses_signed_maximum_on_0_to_6(basis: str) -> None:
    ref = ProDMP(tau_min=TAU_MIN, basis=basis)
    # a grid that covers exactly s in [0, 6] (tau_min = 1/6): its columns' signed maxima are the divisors
    wide = ProDMP(basis=basis, auto_scale=False, tau_min=1.0 / 6, num_grid=60001)
    assert wide.s_max == pytest.approx(6.0)
    col = wide.phi_grid
    signed_max = col.gather(0, col.abs().argmax(0, keepdim=True)).squeeze(0)
    torch.testing.assert_close(ref.weight_scale, 1.0 / signed_max, rtol=1e-7, atol=0)
    # a grid beyond s = 6 (tau_min = 0.1, s_max = 10, 3x coarser: the peaks are located to ~1e-6) agrees
    torch.testing.assert_close(ProDMP(basis=basis, tau_min=0.1).weight_scale, ref.weight_scale, rtol=1e-5, atol=0)
    # a negative forcing constant flips every column: the signed maximum flips with it
    neg = ProDMP(tau_min=TAU_MIN, basis=basis, forcing_scale=-ref.forcing_scale)
    torch.testing.assert_close(neg.weight_scale, -ref.weight_scale, rtol=1e-12, atol=0)
    torch.testing.assert_close(neg.phi_grid, ref.phi_grid, rtol=0, atol=1e-12)
    assert neg.phi_grid.amax(0).min() > 1 - 1e-12


def test_relative_goal_equals_absolute_goal() -> None:
    rel, absolute = ProDMP(tau_min=TAU_MIN, relative_goal=True), ProDMP(tau_min=TAU_MIN, relative_goal=False)
    w, goal, tau, y0, dy0 = _random_systems(8, seed=7)
    times = torch.linspace(0, 1, 21, dtype=F64)
    torch.testing.assert_close(
        rel.positions(w, goal, tau, y0, times, dy0), absolute.positions(w, y0 + goal, tau, y0, times, dy0)
    )
    # without forcing the system converges to the goal (critically damped, tau small)
    y = rel.positions(torch.zeros_like(w), goal, torch.full_like(tau, 0.3), y0, torch.tensor([1.0], dtype=F64))
    torch.testing.assert_close(y[:, 0], y0 + goal, rtol=0, atol=1e-6 * (1 + goal.abs().max().item()))
    assert rel.forcing_scale == 1.0
    assert math.isclose(ProDMP(tau_min=TAU_MIN, basis="time").forcing_scale, 25.0**2 / 4)


@pytest.mark.parametrize("basis", ["phase", "time"])
def test_gradcheck_weights_goal_tau(basis: str) -> None:
    prodmp = ProDMP(tau_min=TAU_MIN, basis=basis)
    g = torch.Generator().manual_seed(8)
    n, q = 3, 5
    w = torch.randn(n, 10, generator=g, dtype=F64, requires_grad=True)
    goal = torch.randn(n, generator=g, dtype=F64, requires_grad=True)
    tau = torch.tensor([0.4, 1.3, 3.1], dtype=F64, requires_grad=True)
    y0, dy0 = torch.randn(n, generator=g, dtype=F64), torch.randn(n, generator=g, dtype=F64)
    # put s = t / tau at grid-cell centres so finite differences in tau never cross a grid node
    cells = torch.randint(1, int(0.9 / prodmp.grid_step), (n, q), generator=g).to(F64)
    times = (cells + 0.5) * prodmp.grid_step * tau.detach()[:, None]

    def f(w: torch.Tensor, goal: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        return prodmp.positions(w, goal, tau, y0, times, dy0)

    assert torch.autograd.gradcheck(f, (w, goal, tau), eps=1e-6, atol=1e-6)


def test_defaults_are_the_reference_prodmp() -> None:
    p = ProDMP(tau_min=TAU_MIN)
    assert (p.basis_type, p.auto_scale, p.bandwidth_factor, p.forcing_scale) == ("phase", True, 1.0, 1.0)
    assert (p.num_basis, p.alpha, p.alpha_phase, p.relative_goal) == (10, 25.0, 2.0, True)
    cfg = ModelConfig()
    assert (cfg.basis, cfg.auto_scale, cfg.tau_min, cfg.tau_range) == ("phase", True, 0.3, 3.0)
    spec = AnchorGraphBuilder.for_task("plate", 2).spec
    small = ModelConfig(latent=8, num_blocks=1, repeats=1, decoder_hidden=8)
    assert LTSGNS(spec, small).head.prodmp.basis_type == "phase"
    timed = LTSGNS(spec, replace(small, basis="time", auto_scale=False)).head.prodmp
    assert (timed.basis_type, timed.auto_scale, timed.forcing_scale) == ("time", False, 25.0**2 / 4)
    with pytest.raises(ValueError, match="ModelConfig.basis"):
        ModelConfig(basis="space")
    with pytest.raises(TypeError, match="tau_min"):
        ProDMP()  # tau_min has one home, ModelConfig: no second default here
    with pytest.raises(TypeError, match="tau_min"):
        tau_from_logit(torch.zeros(1))
    with pytest.raises(ValueError, match="basis"):
        ProDMP(tau_min=TAU_MIN, basis="space")


@pytest.mark.parametrize("shared", [True, False])
def test_forced_part_equals_the_basis_times_the_weights_with_its_gradients(shared):
    p = ProDMP(num_basis=6, tau_min=0.3, num_grid=2049).double()
    g = torch.Generator().manual_seed(3)
    tau = (0.3 + 3 * torch.rand(4, 5, 1 if shared else 2, generator=g, dtype=torch.float64)).requires_grad_(True)
    times = torch.rand(7, generator=g, dtype=torch.float64) * 1.2 - 0.1  # some before 0, some beyond the grid
    w = torch.randn(4, 5, 2, 6, generator=g, dtype=torch.float64, requires_grad=True)
    s = (times / tau.unsqueeze(-1)).clamp(0.0, p.s_max)
    ref = (p.weight_basis(s) @ w.unsqueeze(-1)).squeeze(-1)  # [4, 5, 2, 7] by broadcasting over the DOFs
    out = p.forced(s, w)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    up = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    g_ref = torch.autograd.grad((ref * up).sum(), (tau, w), retain_graph=True)
    g_out = torch.autograd.grad((out * up).sum(), (tau, w))
    for a, b in zip(g_out, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
