"""Explicit RK4 integration of the ProDMP ODE, the reference for tests and benchmarks (docs/spec.md §4).

Integrates the *same* system as :class:`~ltsgns_pyro.nn.prodmp.ProDMP`, but in trajectory time ``t`` and
without any basis precomputation (the forcing is evaluated directly from the RBFs at each RK4 stage
time)::

    tau^2 y_tt = alpha * (beta * (g_abs - y) - tau * y_t) + f(t / tau),   f(s) = forcing_basis(s) @ w_eff

with ``g_abs = y0 + g`` for a relative goal and ``w_eff = w * weight_scale`` (auto-scaling), for either
basis (``ProDMP.forcing_basis`` is the definition of the forcing, checked against the formulas in the tests).
"""

from __future__ import annotations

import numpy as np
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
    tau_t = tau.to(f64)
    dt = prodmp.duration / num_steps
    # the forcing depends on time only: evaluate it at every RK4 stage time (t_n, t_n + dt/2) at once
    half_times = torch.arange(2 * num_steps + 1, dtype=f64) * (0.5 * dt)
    forcing = (prodmp.forcing_basis(half_times / tau_t[:, None]) * w[:, None, :]).sum(-1)  # [B, 2n+1]
    f = forcing.T.numpy()
    tau_np, y = tau_t.numpy(), y0.to(f64).numpy().copy()
    g = goal.to(f64).numpy() + (y if prodmp.relative_goal else 0.0)
    v = np.zeros_like(y) if dy0 is None else dy0.to(f64).numpy().copy()
    a, b = prodmp.alpha, prodmp.beta
    inv_tau2, damp = 1.0 / tau_np**2, a * tau_np

    def acc(y: np.ndarray, v: np.ndarray, fk: np.ndarray) -> np.ndarray:
        return (a * b * (g - y) - damp * v + fk) * inv_tau2

    ys = [y]
    for n in range(num_steps):
        f0, fh, f1 = f[2 * n], f[2 * n + 1], f[2 * n + 2]
        k1y, k1v = v, acc(y, v, f0)
        k2y, k2v = v + 0.5 * dt * k1v, acc(y + 0.5 * dt * k1y, v + 0.5 * dt * k1v, fh)
        k3y, k3v = v + 0.5 * dt * k2v, acc(y + 0.5 * dt * k2y, v + 0.5 * dt * k2v, fh)
        k4y, k4v = v + dt * k3v, acc(y + dt * k3y, v + dt * k3v, f1)
        y = y + dt / 6.0 * (k1y + 2 * k2y + 2 * k3y + k4y)
        v = v + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        ys.append(y)
    times = torch.arange(num_steps + 1, dtype=f64) * dt
    return times, torch.from_numpy(np.stack(ys, axis=-1))
