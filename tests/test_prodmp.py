"""ProDMP closed form vs RK4, interpolation, numerical safety and gradients (SPEC §4)."""

from __future__ import annotations

import math

import pytest
import torch
from scipy import integrate

from ltsgns_pyro.nn import ProDMP, rk4_prodmp, tau_from_logit

F64 = torch.float64


@pytest.fixture(scope="module")
def prodmp() -> ProDMP:
    return ProDMP()


def _random_systems(n: int, seed: int, weight_std: float = 1.0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    w = weight_std * torch.randn(n, 10, generator=g, dtype=F64)
    goal, y0, dy0 = (torch.randn(n, generator=g, dtype=F64) for _ in range(3))
    tau = torch.linspace(0.3, 3.3, n, dtype=F64)
    return w, goal, tau, y0, dy0


@pytest.mark.parametrize(
    "kwargs, weight_std",
    [({}, 1.0), ({"auto_scale": True}, 1.0), ({"forcing_scale": 1.0}, 150.0), ({"relative_goal": False}, 1.0)],
)
def test_matches_rk4(kwargs: dict, weight_std: float) -> None:
    p = ProDMP(**kwargs)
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


def test_arbitrary_times_match_quadrature(prodmp: ProDMP) -> None:
    """Interpolated basis at off-grid s equals an adaptive quadrature of the convolution integral."""
    g = torch.Generator().manual_seed(3)
    s_values = torch.rand(6, generator=g, dtype=F64) * 2.0 + 1e-3
    basis = prodmp.weight_basis(s_values)
    for si, row in zip(s_values.tolist(), basis, strict=True):
        for i in (0, 4, 9):
            def integrand(sig: float, si: float = si, i: int = i) -> float:
                sig_t = torch.tensor(sig, dtype=F64)
                kern = prodmp.impulse_response(torch.tensor(si - sig, dtype=F64))
                return float(kern * prodmp.forcing_basis(sig_t)[i])

            val, _ = integrate.quad(integrand, 0.0, si, limit=200, epsabs=1e-12)
            assert abs(row[i].item() - val) < 1e-6, (si, i)
    # RBF centres evenly spaced on s in [0, 1]; normalised basis sums to one
    rbf = prodmp.normalized_rbf(torch.linspace(0, 3.4, 200, dtype=F64))
    torch.testing.assert_close(rbf.sum(-1), torch.ones(200, dtype=F64))
    assert torch.allclose(prodmp.centers, torch.linspace(0, 1, 10, dtype=F64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_no_overflow_any_tau(prodmp: ProDMP, dtype: torch.dtype) -> None:
    o = torch.tensor([-80.0, -20.0, -3.0, 0.0, 3.0, 20.0, 80.0], dtype=dtype)
    tau = tau_from_logit(o).requires_grad_(True)  # spans [0.3, 3.3] including both ends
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


def test_auto_scale_is_weight_rescaling() -> None:
    plain, scaled = ProDMP(), ProDMP(auto_scale=True)
    torch.testing.assert_close(scaled.phi_grid.abs().amax(0), torch.ones(10, dtype=F64))
    w, goal, tau, y0, dy0 = _random_systems(8, seed=6)
    times = torch.linspace(0, 1, 33, dtype=F64)
    torch.testing.assert_close(
        scaled.positions(w, goal, tau, y0, times, dy0),
        plain.positions(w * scaled.weight_scale, goal, tau, y0, times, dy0),
    )


def test_relative_goal_equals_absolute_goal() -> None:
    rel, absolute = ProDMP(relative_goal=True), ProDMP(relative_goal=False)
    w, goal, tau, y0, dy0 = _random_systems(8, seed=7)
    times = torch.linspace(0, 1, 21, dtype=F64)
    torch.testing.assert_close(
        rel.positions(w, goal, tau, y0, times, dy0), absolute.positions(w, y0 + goal, tau, y0, times, dy0)
    )
    # without forcing the system converges to the goal (critically damped, tau small)
    y = rel.positions(torch.zeros_like(w), goal, torch.full_like(tau, 0.3), y0, torch.tensor([1.0], dtype=F64))
    torch.testing.assert_close(y[:, 0], y0 + goal, rtol=0, atol=1e-6 * (1 + goal.abs().max().item()))
    assert math.isclose(rel.forcing_scale, 25.0**2 / 4)


def test_gradcheck_weights_goal_tau(prodmp: ProDMP) -> None:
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
