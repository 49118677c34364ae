"""Node decoder and trajectory head (docs/spec.md §4 "Decoder", LTS-GNS §4: ``z`` concatenated to every node).

:class:`NodeDecoder` maps mesh-node latents ``h`` and a task latent ``z`` to per-node ProDMP parameters
(:class:`ProDMPParameters`); :class:`TrajectoryHead` turns those plus anchor positions and query times
into positions ``[..., Q, N, D]`` (time before nodes, like the stored ``mesh_pos [T+1, N, D]``).

Sample dims: ``h`` is typically ``[B, N, H]`` (or flat ``[N_total, H]`` with a ``batch`` index) and shared
by all z samples, while ``z`` is ``[S, B, d]``. The first decoder layer is split,
``W [h, z] + b = W_h h + (W_z z + b)``, so ``W_h h`` is computed once per node and broadcast over every
sample; ``split_first_layer=False`` evaluates the same function by concatenation.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from ltsgns_pyro.nn.dense import linear
from ltsgns_pyro.nn.mlp import NEGATIVE_SLOPE
from ltsgns_pyro.nn.prodmp import ProDMP, tau_from_logit


class ProDMPParameters(NamedTuple):
    """Per-node ProDMP parameters: ``weights [..., N, D, W]``, ``goal [..., N, D]``, ``tau [..., N]``."""

    weights: torch.Tensor
    goal: torch.Tensor
    tau: torch.Tensor


class NodeDecoder(nn.Module):
    """``MLP([h_n, z]) -> (w [D, W], g [D], tau)`` per mesh node (docs/spec.md §4).

    The MLP is ``Linear(H + d, hidden) -> LeakyReLU -> [Linear(hidden, hidden) -> LeakyReLU]*
    -> Linear(hidden, D (W + 1) + 1)`` with ``num_hidden_layers`` hidden layers (default 2) of width
    ``hidden`` (``ModelConfig.decoder_hidden``). ``tau = tau_min + tau_range * sigmoid(o)`` with ``tau_min`` /
    ``tau_range`` required (their one home is ``ModelConfig``: 0.3 + 3 sigmoid(o)).
    ``output_init_scale`` multiplies the initial output rows of the weights and the goal (not tau): with the
    auto-scaled basis (columns peak at 1) torch's default init predicts displacements of O(0.5) in normalised
    coordinates, far more than the plate's motion; a small scale starts near the anchor state.
    ``z_dim = 0`` gives a z-free decoder (no latent input at all); then pass ``z=None``. (The MGN(MP) baseline
    is not this: it keeps the LTS-GNS network with its ``z_dim`` and feeds ``z ≡ 0``, ``baselines/mgn_mp.py``.)

    ``forward(h, z, batch=None)``:
        * ``batch=None``: ``h [..., N, H]``, ``z [..., d]``; the leading dims broadcast
          (e.g. ``h [B, N, H]`` with ``z [S, B, d]`` -> outputs with leading ``[S, B, N]``).
        * ``batch [N]`` (task index of each node of a flat concatenated batch): ``h [N, H]``,
          ``z [..., B, d]`` -> outputs ``[..., N, ...]``.
    """

    def __init__(
        self, *, latent: int = 128, z_dim: int = 8, hidden: int = 128, out_dim: int, num_basis: int = 10,
        num_hidden_layers: int = 2, split_first_layer: bool = True, tau_min: float, tau_range: float,
        output_init_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if num_hidden_layers < 1:
            raise ValueError(f"num_hidden_layers must be >= 1, got {num_hidden_layers}")
        self.latent, self.z_dim, self.out_dim, self.num_basis = latent, z_dim, out_dim, num_basis
        self.split_first_layer, self.tau_min, self.tau_range = split_first_layer, tau_min, tau_range
        self.first = nn.Linear(latent + z_dim, hidden)
        self.hidden_layers = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(num_hidden_layers - 1))
        self.out = nn.Linear(hidden, out_dim * (num_basis + 1) + 1)
        if not output_init_scale > 0:
            raise ValueError(f"output_init_scale must be positive, got {output_init_scale}")
        with torch.no_grad():  # weight and goal rows only; the tau row keeps its scale
            self.out.weight[:-1].mul_(output_init_scale)
            self.out.bias[:-1].mul_(output_init_scale)

    def first_layer(
        self, h: torch.Tensor, z: torch.Tensor | None, batch: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``W [h, z] + b`` -> ``[..., N, hidden]``: split (``W_h h`` once per node) or by concatenation."""
        if h.shape[-1] != self.latent:
            raise ValueError(f"h must end with latent size {self.latent}, got {tuple(h.shape)}")
        if self.z_dim == 0:
            return linear(h, self.first.weight, self.first.bias)
        if z is None or z.shape[-1] != self.z_dim:
            raise ValueError(f"z must end with z_dim {self.z_dim}, got {None if z is None else tuple(z.shape)}")
        if batch is not None and (h.dim() != 2 or batch.shape != h.shape[:1]):
            raise ValueError(f"with batch, h must be [N, H] and batch [N]; got {tuple(h.shape)}, {tuple(batch.shape)}")
        w, b = self.first.weight, self.first.bias
        if self.split_first_layer:
            zp = linear(z, w[:, self.latent :], b)  # [..., (B,) hidden]: once per sample and task
            zp = zp.index_select(-2, batch) if batch is not None else zp.unsqueeze(-2)
            return linear(h, w[:, : self.latent]) + zp  # W_h h once per node, broadcast over samples
        zn = z.index_select(-2, batch) if batch is not None else z.unsqueeze(-2)  # [..., N | 1, d]
        shape = torch.broadcast_shapes(h.shape[:-1], zn.shape[:-1])
        x = torch.cat([h.expand(*shape, h.shape[-1]), zn.expand(*shape, zn.shape[-1])], dim=-1)
        return linear(x, w, b)

    def forward(
        self, h: torch.Tensor, z: torch.Tensor | None = None, batch: torch.Tensor | None = None
    ) -> ProDMPParameters:
        x = F.leaky_relu(self.first_layer(h, z, batch), NEGATIVE_SLOPE)
        for layer in self.hidden_layers:
            x = F.leaky_relu(linear(x, layer.weight, layer.bias), NEGATIVE_SLOPE)
        out = linear(x, self.out.weight, self.out.bias)  # [..., N, D (W + 1) + 1]
        tau = tau_from_logit(out[..., -1], self.tau_min, self.tau_range)
        wg = out[..., :-1].unflatten(-1, (self.out_dim, self.num_basis + 1))
        return ProDMPParameters(weights=wg[..., : self.num_basis], goal=wg[..., self.num_basis], tau=tau)


class TrajectoryHead(nn.Module):
    """ProDMP parameters + anchor positions + query times -> positions ``[..., Q, N, D]`` (docs/spec.md §4).

    Initial state: ``y_b = y0`` (the anchor positions), ``y'_b = 0`` unless ``dy0`` is given.

    ``forward(params, y0 [..., N, D], times, dy0=None, batch=None)`` with ``times``:
        * ``[Q]``: one time grid for everything;
        * ``[..., Q]`` whose leading dims are the task dims of ``params`` before ``N`` (e.g. ``[B, Q]``
          against weights ``[S, B, N, D, W]``);
        * with ``batch [N]`` (flat node batch): ``[B, Q]``, gathered per node.
    """

    def __init__(self, prodmp: ProDMP) -> None:
        super().__init__()
        self.prodmp = prodmp

    def forward(
        self, params: ProDMPParameters, y0: torch.Tensor, times: torch.Tensor,
        dy0: torch.Tensor | None = None, batch: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if times.dim() > 1:
            times = times.index_select(0, batch) if batch is not None else times.unsqueeze(-2)
            times = times.unsqueeze(-2)  # [..., N | 1, 1, Q]
        y = self.prodmp.positions(
            params.weights, params.goal, params.tau.unsqueeze(-1), y0, times, dy0
        )  # [..., N, D, Q]
        return y.movedim(-1, -3)  # [..., Q, N, D]
