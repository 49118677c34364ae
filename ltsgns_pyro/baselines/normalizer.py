"""Online feature normaliser in the style of MeshGraphNets (Pfaff et al. 2021, "normalization" of inputs
and targets): running mean and standard deviation, accumulated while training, frozen after a number of
updates, with the standard deviation floored at ``epsilon``.

``y = (x - mean) / max(std, epsilon)`` with ``mean = Σx / n`` and ``std = sqrt(max(Σx² / n - mean², 0))``
over every row seen by :meth:`OnlineNormalizer.update` (``n`` rows in total). Statistics are held in
float64 buffers, so they travel with ``state_dict`` (checkpoints) and never get gradients. Before the
first update the map is the identity (mean 0, std 1).
"""

from __future__ import annotations

import torch
from torch import nn


class OnlineNormalizer(nn.Module):
    """Running mean/std normaliser of ``[..., size]`` features, frozen after ``max_updates`` updates.

    Args:
        size: feature width (the last dimension).
        max_updates: calls of :meth:`update` that change the statistics; later calls are ignored (frozen).
        epsilon: floor of the standard deviation (constant features map to 0 instead of ±inf).
    """

    def __init__(self, size: int, max_updates: int = 1_000_000, epsilon: float = 1e-8) -> None:
        super().__init__()
        if size < 1 or max_updates < 0 or epsilon <= 0:
            raise ValueError(
                f"OnlineNormalizer: need size >= 1, max_updates >= 0, epsilon > 0; got {size}, {max_updates}, {epsilon}"
            )
        self.size, self.max_updates, self.epsilon = size, max_updates, epsilon
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("total", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("total_sq", torch.zeros(size, dtype=torch.float64))

    @property
    def frozen(self) -> bool:
        """True once ``max_updates`` updates have been accumulated."""
        return int(self.num_updates) >= self.max_updates

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Accumulate the rows of ``x [..., size]`` (a no-op once frozen or for an empty ``x``)."""
        if x.shape[-1] != self.size:
            raise ValueError(f"OnlineNormalizer.update: expected [..., {self.size}], got {tuple(x.shape)}")
        if self.frozen or x.numel() == 0:
            return
        rows = x.detach().reshape(-1, self.size).to(torch.float64)
        self.total += rows.sum(0)
        self.total_sq += (rows * rows).sum(0)
        self.count += rows.shape[0]
        self.num_updates += 1

    def mean(self) -> torch.Tensor:
        """``[size]`` float64 running mean (0 before any update)."""
        return self.total / self.count.clamp_min(1.0)

    def std(self) -> torch.Tensor:
        """``[size]`` float64 running standard deviation, floored at ``epsilon`` (1 before any update)."""
        if float(self.count) == 0:
            return torch.ones_like(self.total)
        var = (self.total_sq / self.count - self.mean() ** 2).clamp_min(0.0)
        return var.sqrt().clamp_min(self.epsilon)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise: ``(x - mean) / std`` in ``x``'s dtype."""
        return (x - self.mean().to(x.dtype)) / self.std().to(x.dtype)

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        """Undo :meth:`forward`: ``y · std + mean``."""
        return y * self.std().to(y.dtype) + self.mean().to(y.dtype)
