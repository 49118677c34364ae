"""Explicit RK4 integration of the ProDMP ODE, the reference for tests and benchmarks (SPEC §4).

Integrates the *same* system as :class:`~ltsgns_pyro.nn.prodmp.ProDMP`, but in trajectory time ``t`` and
without any basis precomputation (the forcing is evaluated directly from the RBFs at each stage)::

    tau^2 y_tt = alpha * (beta * (g_abs - y) - tau * y_t) + f(t / tau),   f(s) = forcing_basis(s) @ w_eff

with ``g_abs = y0 + g`` for a relative goal and ``w_eff = w * weight_scale`` (auto-scaling).
"""

from __future__ import annotations

import torch

from ltsgns_pyro.nn.prodmp import ProDMP


def rk4_prodmp(
    prodmp: ProDMP, weights: torch.Tensor, goal: torch.Tensor, tau: torch.Tensor, y0: torch.Tensor,
    dy0: torch.Tensor | None = None, num_steps: int = 4000,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Classic RK4 on ``[0, prodmp.duration]`` in float64, batched over ``B`` systems.

    Args:
        weights ``[B, W]``, goal/tau/y0/dy0 ``[B]`` (network-side values, as given to ``positions``).

    Returns:
        ``times [num_steps + 1]`` and positions ``[B, num_steps + 1]`` (float64).
    """
    f64 = torch.float64
    w = weights.to(f64) * prodmp.weight_scale.to(f64)
    tau, y0 = tau.to(f64), y0.to(f64)
    g = goal.to(f64) + (y0 if prodmp.relative_goal else 0.0)
    v0 = torch.zeros_like(y0) if dy0 is None else dy0.to(f64)
    a, b = prodmp.alpha, prodmp.beta
    dt = prodmp.duration / num_steps

    def rhs(t: float, y: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s = t / tau
        f = (prodmp.forcing_basis(s) * w).sum(-1)
        return v, (a * (b * (g - y) - tau * v) + f) / tau**2

    ys = [y0]
    y, v = y0, v0
    for n in range(num_steps):
        t = n * dt
        k1y, k1v = rhs(t, y, v)
        k2y, k2v = rhs(t + 0.5 * dt, y + 0.5 * dt * k1y, v + 0.5 * dt * k1v)
        k3y, k3v = rhs(t + 0.5 * dt, y + 0.5 * dt * k2y, v + 0.5 * dt * k2v)
        k4y, k4v = rhs(t + dt, y + dt * k3y, v + dt * k3v)
        y = y + dt / 6.0 * (k1y + 2 * k2y + 2 * k3y + k4y)
        v = v + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        ys.append(y)
    times = torch.arange(num_steps + 1, dtype=f64) * dt
    return times, torch.stack(ys, dim=-1)
