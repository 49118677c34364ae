"""ProDMP: probabilistic dynamic movement primitives in closed form (docs/spec.md §4; Li et al. 2023).

Implemented from the maths below (not from mp_pytorch).

**Dynamical system** (scaled time ``s = t / tau``, primes are d/ds)::

    y'' = alpha * (beta * (g - y) - y') + f(s),     beta = alpha / 4   (critically damped)
    f(s) = c * x(s) * sum_i w_i * phi_hat_i(s),     x(s) = exp(-alpha_x * s)

**Basis** ``basis="phase"`` (default; Li et al. 2023 and their reference library): ``W`` normalised Gaussian
RBFs in the *phase* ``x``. Centre times ``s_c`` evenly spaced on ``[0, 1]`` (``t in [0, tau]``) are mapped to
phase centres ``x_c = exp(-alpha_x s_c)``; each Gaussian has its own bandwidth
``b_i = bandwidth_factor / (x_c[i+1] - x_c[i])^2``, the last one using the phase one more centre spacing
beyond ``s = 1``, ``x(1 + Δs) - x_c[W-1]``; ``phi_i(x) = exp(-b_i (x - x_c[i])^2 / 2)`` and
``phi_hat_i = phi_i / sum_j phi_j``. The forcing constant is ``c = 1`` (``f = x sum_i phi_hat_i w_i``).

``basis="time"`` (an option, not the paper's): ``phi_i(s) = exp(-(s - s_c[i])^2 / (2 h^2))`` in scaled time,
uniform width ``h`` = centre spacing * ``bandwidth_factor``, and by default ``c = alpha * beta = alpha^2 / 4``
(the forcing then acts as a moving offset of the attractor, so weights are in position units like the goal).

``bandwidth_factor`` defaults to 1.0: the LTS-GNS reference configurations (plate and tissue) set
``basis_bandwidth_factor: 1.0``, overriding the reference library's default of 2.

**Closed form** (double root ``-alpha/2``, homogeneous solutions ``e^{-alpha s/2}``, ``s e^{-alpha s/2}``)::

    y(s) = xi1(s) y_b + xi2(s) y'_b + sum_i w_i Phi_i(s) + (1 - xi1(s)) g
    xi1(s) = (1 + alpha s / 2) e^{-alpha s / 2},   xi2(s) = s e^{-alpha s / 2}
    Phi_i(s) = int_0^s k(s - sigma) c x(sigma) phi_hat_i(sigma) d sigma,   k(u) = u e^{-alpha u / 2}

``1 - xi1`` is the goal basis. ``Phi`` is the convolution with the impulse response ``k`` (only decaying
exponentials, so no ``e^{+alpha s/2}`` overflow). With ``relative_goal`` the goal is an offset,
``g_abs = y_b + g``, giving ``y = y_b + (1 - xi1) g + xi2 y'_b + Phi w``. ``y'_b = tau * dy0`` where ``dy0``
is the initial velocity in trajectory time units (default 0).

**Auto-scaling** (``auto_scale``) divides each column ``Phi_i`` by its signed maximum over ``s in [0, 6]``
(the value of largest magnitude, sign kept), so every scaled column peaks at exactly +1.

``Phi`` is precomputed once in float64 on a dense grid ``s in [0, duration / tau_min]`` (trapezoidal
quadrature of the convolution by FFT) and queried by linear interpolation; ``xi1``/``xi2`` are analytic.
``positions`` clamps ``s`` to ``[0, s_max]``: before ``t = 0`` the trajectory is ``y_b``, beyond the grid
(``t > duration`` or ``tau < tau_min``) it holds its value at ``s_max`` (where ``xi1, xi2 ~ e^{-41}``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

BASES = ("phase", "time")
AUTO_SCALE_S_MAX = 6.0  # auto-scaling takes each column's signed maximum over s in [0, 6]


class ProDMP(nn.Module):
    """Closed-form ProDMP with a precomputed float64 weight basis (docs/spec.md §4).

    Args:
        num_basis: number of RBF weights W (10).
        alpha: spring constant alpha (25); ``beta = alpha / 4``.
        alpha_phase: phase decay alpha_x (2).
        duration: time of the last trajectory step, trajectory times lie in ``[0, duration]``.
        num_grid: number of float64 grid points of the precomputed basis on ``[0, duration / tau_min]``.
        relative_goal: goal is an offset added to ``y_b``.
        auto_scale: divide each weight-basis column by its signed maximum over ``s in [0, 6]`` (on by default,
            as in the LTS-GNS reference configuration); equivalent to forcing weights ``w_i * weight_scale[i]``
            in the ODE (the ``weight_scale`` buffer holds the divisors' reciprocals).
        tau_min: smallest tau the grid must cover, keyword-only and required: the lower end of the decoder's
            ``tau_min + tau_range sigmoid(o)``, whose one home is ``ModelConfig.tau_min`` (0.3).
        forcing_scale: constant ``c`` in ``f = c x sum w phi_hat``; ``None`` means 1 for the phase basis and
            ``alpha * beta`` for the time basis.
        bandwidth_factor: phase basis: ``b_i = bandwidth_factor / (x_c[i+1] - x_c[i])^2``; time basis: RBF
            width = centre spacing * this factor. Default 1.0 (the LTS-GNS reference configurations).
        basis: ``"phase"`` (default, Li et al. 2023) or ``"time"`` (RBFs evenly spaced in scaled time).
    """

    def __init__(
        self, num_basis: int = 10, alpha: float = 25.0, alpha_phase: float = 2.0, duration: float = 1.0,
        num_grid: int = 32769, relative_goal: bool = True, auto_scale: bool = True, *, tau_min: float,
        forcing_scale: float | None = None, bandwidth_factor: float = 1.0, basis: str = "phase",
    ) -> None:
        super().__init__()
        if num_basis < 1 or num_grid < 2 or duration <= 0 or tau_min <= 0:
            raise ValueError("need num_basis >= 1, num_grid >= 2, duration > 0, tau_min > 0")
        if basis not in BASES:
            raise ValueError(f"ProDMP basis: expected one of {BASES}, got {basis!r}")
        if bandwidth_factor <= 0 or (basis == "phase" and alpha_phase <= 0):
            raise ValueError(
                f"ProDMP: need bandwidth_factor > 0 (got {bandwidth_factor}) and, for the phase basis, "
                f"alpha_phase > 0 (got {alpha_phase})"
            )
        self.num_basis, self.alpha, self.alpha_phase = num_basis, float(alpha), float(alpha_phase)
        self.beta = self.alpha / 4.0
        self.basis_type, self.bandwidth_factor = basis, float(bandwidth_factor)
        self.duration, self.tau_min = float(duration), float(tau_min)
        self.relative_goal, self.auto_scale = relative_goal, auto_scale
        if forcing_scale is None:
            forcing_scale = 1.0 if basis == "phase" else self.alpha * self.beta
        self.forcing_scale = float(forcing_scale)
        self.s_max = self.duration / self.tau_min
        self.grid_step = self.s_max / (num_grid - 1)
        spacing = 1.0 / (num_basis - 1) if num_basis > 1 else 1.0
        self.rbf_width = spacing * self.bandwidth_factor  # time basis only
        centers = torch.linspace(0.0, 1.0, num_basis, dtype=torch.float64)
        self.register_buffer("centers", centers)  # centre times s_c (both bases)
        phase_centers = torch.exp(-self.alpha_phase * centers)
        beyond = torch.tensor([math.exp(-self.alpha_phase * (1.0 + spacing))], dtype=torch.float64)
        gaps = torch.diff(torch.cat([phase_centers, beyond]))
        self.register_buffer("phase_centers", phase_centers)  # x_c (phase basis)
        self.register_buffer("bandwidths", self.bandwidth_factor / gaps**2)  # b_i (phase basis)
        # the convolution is causal: a grid that extends to s = 6 gives the same values on [0, s_max]
        num_six = math.floor(AUTO_SCALE_S_MAX / self.grid_step + 1e-9) + 1  # grid points with s <= 6
        grid = self._precompute(max(num_grid, num_six) if auto_scale else num_grid)  # [G', W] float64
        if auto_scale:
            on_six = grid[:num_six]
            signed_max = on_six.gather(0, on_six.abs().argmax(0, keepdim=True)).squeeze(0)
            if (signed_max.abs() < 1e-300).any():
                raise ValueError("ProDMP auto_scale: a weight-basis column is zero on s in [0, 6]")
            scale = 1.0 / signed_max
        else:
            scale = torch.ones(num_basis, dtype=torch.float64)
        self.register_buffer("weight_scale", scale)
        self.register_buffer("phi_grid", grid[:num_grid] * scale)

    # --- definition of the ODE's forcing term ------------------------------------------------------
    def phase(self, s: torch.Tensor) -> torch.Tensor:
        """``x(s) = exp(-alpha_x s)``."""
        return torch.exp(-self.alpha_phase * s)

    def normalized_rbf(self, s: torch.Tensor) -> torch.Tensor:
        """``phi_hat_i(s) = phi_i / sum_j phi_j`` -> ``[..., W]`` (softmax of log-RBFs: no 0/0 far out).

        Phase basis: ``log phi_i = -b_i (x(s) - x_c[i])^2 / 2``; time basis: ``-(s - s_c[i])^2 / (2 h^2)``.
        """
        if self.basis_type == "phase":
            d = self.phase(s).unsqueeze(-1) - self.phase_centers.to(s.dtype)
            return torch.softmax(-0.5 * self.bandwidths.to(s.dtype) * d * d, dim=-1)
        c = self.centers.to(s.dtype)
        return torch.softmax(-0.5 * ((s.unsqueeze(-1) - c) / self.rbf_width) ** 2, dim=-1)

    def forcing_basis(self, s: torch.Tensor) -> torch.Tensor:
        """``c * x(s) * phi_hat(s)`` -> ``[..., W]``; the forcing is ``f(s) = forcing_basis(s) @ w``."""
        return self.forcing_scale * self.phase(s).unsqueeze(-1) * self.normalized_rbf(s)

    def impulse_response(self, u: torch.Tensor) -> torch.Tensor:
        """``k(u) = u e^{-alpha u / 2}``: response of the critically damped system to a unit impulse."""
        return u * torch.exp(-0.5 * self.alpha * u)

    def _precompute(self, num_grid: int) -> torch.Tensor:
        """``Phi_i(s_n) = int_0^{s_n} k(s_n - sigma) c x(sigma) phi_hat_i(sigma) d sigma``, ``s_n = n * grid_step``.

        Trapezoidal rule on the uniform grid (the ``sigma = s_n`` end term vanishes since ``k(0) = 0``),
        i.e. a causal discrete convolution evaluated with a float64 FFT. Error O(grid_step^2).
        """
        s = torch.arange(num_grid, dtype=torch.float64) * self.grid_step
        g = self.forcing_basis(s)  # [G, W]
        g[0] *= 0.5  # trapezoid weight at sigma = 0
        k = self.impulse_response(s)  # [G]
        n = 2 * num_grid
        spec = torch.fft.rfft(k, n=n).unsqueeze(-1) * torch.fft.rfft(g, n=n, dim=0)
        phi = torch.fft.irfft(spec, n=n, dim=0)[:num_grid] * self.grid_step
        phi[0] = 0.0
        return phi

    # --- closed-form solution ----------------------------------------------------------------------
    def weight_basis(self, s: torch.Tensor) -> torch.Tensor:
        """``Phi(s)`` -> ``[..., W]`` by linear interpolation of the float64 grid (auto-scaled if enabled).

        Differentiable w.r.t. ``s`` (slope of the grid segment); ``s`` is clamped to ``[0, s_max]``. One
        gather per query from the table ``[Phi(s_n), Phi(s_{n+1}) - Phi(s_n)]`` (see ``_segments``).
        """
        seg = self._segments(s.dtype)
        pos = s.clamp(0.0, self.s_max) / self.grid_step
        i0 = pos.detach().floor().long().clamp_(0, seg.shape[0] - 1)
        frac = (pos - i0.to(pos.dtype)).unsqueeze(-1)
        g0, dg = seg[i0].chunk(2, dim=-1)
        return torch.addcmul(g0, frac, dg)

    def forced(self, s: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """The forced part ``Phi(s) @ w`` of the closed form, without materialising ``Phi(s)``.

        With ``s = s_n + f Δs`` on grid segment ``n`` (``weight_basis``), ``Phi(s) @ w = Phi(s_n) @ w
        + f (ΔPhi_n @ w)``: one gather of the segment rows and one batched product give both terms, and the
        backward pass needs only ``∂/∂w`` (rows ᵀ @ grad) and ``∂/∂f = ΔPhi_n @ w · grad`` over the DOFs, never a
        gradient the size of ``Phi(s)`` (``[..., Q, W]``). Same value and slope as ``weight_basis(s) @ w``.

        Args:
            s: ``[..., Q]`` scaled times, or ``[..., 1, Q]`` with tau shared over a DOF dim of ``weights``.
            weights: ``[..., W]`` (broadcast against ``s`` without its ``Q``), or ``[..., D, W]`` for the
                shared case.

        Returns:
            ``[..., Q]``, or ``[..., D, Q]`` in the shared case.
        """
        seg = self._segments(s.dtype)
        num_basis = self.num_basis
        pos = s.clamp(0.0, self.s_max) / self.grid_step
        i0 = pos.detach().floor().long().clamp_(0, seg.shape[0] - 1)
        frac = pos - i0.to(pos.dtype)
        rows = seg.index_select(0, i0.reshape(-1))  # [n, 2W]: Phi(s_n), ΔPhi_n
        q = s.shape[-1]
        if s.dim() >= 2 and s.shape[-2] == 1 and weights.dim() >= 2:
            # tau shared over the DOF dim: one [D, W] @ [W, 2Q] product per node instead of D broadcast copies
            # (this orientation, with the long axis last, runs faster on the CPU than [2Q, W] @ [W, D])
            rows = rows.view(*s.shape[:-2], 2 * q, num_basis)
            both = torch.matmul(weights, rows.transpose(-1, -2)).unflatten(-1, (q, 2))  # [..., D, Q, 2]
            start, slope = both.unbind(-1)  # (unbind: its backward is one stack, not two zero-filled copies)
            return torch.addcmul(start, frac, slope)  # [..., D, Q]
        rows = rows.view(*s.shape, 2, num_basis)
        both = (rows * weights.unsqueeze(-2).unsqueeze(-2)).sum(-1)  # [..., Q, 2]
        start, slope = both.unbind(-1)
        return torch.addcmul(start, frac, slope)

    def _segments(self, dtype: torch.dtype) -> torch.Tensor:
        """``[G-1, 2W]`` table of segment starts and increments in ``dtype`` (cached per dtype)."""
        cache = self.__dict__.setdefault("_segment_cache", {})
        key = (dtype, self.phi_grid.device, self.phi_grid.data_ptr(), self.phi_grid._version)
        if key not in cache:
            grid = self.phi_grid.to(dtype)
            cache.clear()
            cache[key] = torch.cat([grid[:-1], grid[1:] - grid[:-1]], dim=-1)
        return cache[key]

    def homogeneous(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``xi1(s) = (1 + alpha s/2) e^{-alpha s/2}``, ``xi2(s) = s e^{-alpha s/2}`` (analytic)."""
        e = torch.exp(-0.5 * self.alpha * s)
        return (1.0 + 0.5 * self.alpha * s) * e, s * e

    def basis(self, s: torch.Tensor) -> torch.Tensor:
        """``H(s) = [Phi_1..Phi_W, 1 - xi1]`` -> ``[..., W + 1]``, so that the forced part is ``H^T [w; g]``."""
        xi1, _ = self.homogeneous(s)
        return torch.cat([self.weight_basis(s), (1.0 - xi1).unsqueeze(-1)], dim=-1)

    def positions(
        self, weights: torch.Tensor, goal: torch.Tensor, tau: torch.Tensor, y0: torch.Tensor,
        times: torch.Tensor, dy0: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``y(t)`` of the closed form above -> ``[..., Q]`` (docs/spec.md §4).

        Args:
            weights: ``[..., W]``; goal, tau, y0 (and dy0, velocity dy/dt at t = 0, default 0): ``[...]``.
            times: ``[..., Q]`` or ``[Q]`` in trajectory time units; ``s = t / tau`` is clamped to
                ``[0, s_max]`` (see the module docstring).

        All leading dims broadcast. The basis is evaluated on ``broadcast(tau[..., None], times)`` only,
        so give tau a singleton DOF dim (e.g. ``[N, 1]`` against weights ``[N, D, W]``) to share it.
        Gradients flow to weights, goal, tau (and y0, dy0).
        """
        if weights.shape[-1] != self.num_basis:
            raise ValueError(f"weights must end with {self.num_basis} basis weights, got {tuple(weights.shape)}")
        s = (times / tau.unsqueeze(-1)).clamp(0.0, self.s_max)  # [..., Q]
        forced = self.forced(s, weights)
        xi1, xi2 = self.homogeneous(s)
        y0_, g_ = y0.unsqueeze(-1), goal.unsqueeze(-1)
        if self.relative_goal:
            y = y0_ + (1.0 - xi1) * g_ + forced
        else:
            y = xi1 * y0_ + (1.0 - xi1) * g_ + forced
        if dy0 is not None:
            y = y + xi2 * (tau * dy0).unsqueeze(-1)
        return y

    def extra_repr(self) -> str:
        return (
            f"basis={self.basis_type!r}, num_basis={self.num_basis}, alpha={self.alpha}, "
            f"alpha_phase={self.alpha_phase}, bandwidth_factor={self.bandwidth_factor}, duration={self.duration}, "
            f"tau_min={self.tau_min}, grid={self.phi_grid.shape[0]}, "
            f"forcing_scale={self.forcing_scale:g}, relative_goal={self.relative_goal}, "
            f"auto_scale={self.auto_scale}"
        )


def tau_from_logit(o: torch.Tensor, tau_min: float, tau_range: float) -> torch.Tensor:
    """Per-node time constant ``tau = tau_min + tau_range * sigmoid(o)`` in ``(tau_min, tau_min + tau_range)``
    (docs/spec.md §4; both from ``ModelConfig``: 0.3 and 3, i.e. ``(0.3, 3.3)``)."""
    return tau_min + tau_range * torch.sigmoid(o)


__all__ = ["ProDMP", "tau_from_logit"]
