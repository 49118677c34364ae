"""Small MLP building blocks shared by the MPN and the decoders (docs/spec.md §4).

Reading of the paper's "1-layer MLP" (LTS-GNS §5 / App. "Message passing blocks ... 1-layer MLPs"):
one hidden layer, i.e. ``Linear -> LeakyReLU -> Linear``. The embeddings are a single ``Linear`` to the
latent size followed by a LayerNorm (see :class:`Embedding`).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ltsgns_pyro.nn.dense import linear

#: LeakyReLU negative slope used everywhere in ``ltsgns_pyro.nn`` (torch's default).
NEGATIVE_SLOPE: float = 0.01


class MLP(nn.Module):
    """``Linear(in, hidden) -> LeakyReLU -> [Linear(hidden, hidden) -> LeakyReLU]* -> Linear(hidden, out)``.

    ``num_hidden_layers=1`` is the paper's "1-layer MLP" (one hidden layer). No activation after the
    output layer; callers add LayerNorm/residuals themselves.
    """

    def __init__(
        self, in_dim: int, hidden: int, out_dim: int, num_hidden_layers: int = 1,
        negative_slope: float = NEGATIVE_SLOPE,
    ) -> None:
        super().__init__()
        if num_hidden_layers < 1:
            raise ValueError(f"num_hidden_layers must be >= 1, got {num_hidden_layers}")
        dims = [in_dim] + [hidden] * num_hidden_layers
        self.hidden_layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.out = nn.Linear(hidden, out_dim)
        self.negative_slope = negative_slope

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.hidden_layers:
            x = F.leaky_relu(linear(x, layer.weight, layer.bias), self.negative_slope)
        return linear(x, self.out.weight, self.out.bias)


class Embedding(nn.Module):
    """Input embedding of the MPN (docs/spec.md §4 "embeddings (1-layer MLP to H)").

    ``LayerNorm(Linear(x))``: a single affine map to the latent size, normalised so that the scale of
    raw features (one-hot types next to small relative positions) does not set the scale of the latents.
    No activation: the first message-passing update supplies the non-linearity. ``norm=False`` gives
    the bare linear embedding.
    """

    def __init__(self, in_dim: int, latent: int, norm: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(in_dim, latent)
        self.norm = nn.LayerNorm(latent) if norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(linear(x, self.linear.weight, self.linear.bias))
