r"""Step 5 of SEMTRUX: the KL bound ε per component (docs/spec.md §6).

Improvement-based adaptation: if the component's reward :math:`\mathbb E_{\mathcal N_k}[\delta]` is larger
than at the previous iteration, :math:`\varepsilon \leftarrow 1.15\,\varepsilon`, otherwise
:math:`\varepsilon \leftarrow 0.85\,\varepsilon`, clipped to ``[min_stepsize, max_stepsize]``
(default [1e-3, 1]). Without a previous reward (NaN) or with a non-finite reward ε is kept.
``stepsize_mode="fixed"`` keeps ε constant (reference meta-training: 0.01).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .config import SemtruxConfig

__all__ = ["adapt_stepsize"]


def adapt_stepsize(stepsize: Tensor, reward: Tensor, last_reward: Tensor, config: SemtruxConfig) -> Tensor:
    """New ε ``[B, K]`` from the current and previous rewards ``[B, K]``."""
    if config.stepsize_mode == "fixed":
        return stepsize
    known = torch.isfinite(reward) & torch.isfinite(last_reward)
    factor = torch.where(reward > last_reward, config.stepsize_increase, config.stepsize_decrease)
    new = torch.where(known, stepsize * factor, stepsize)
    return new.clamp(config.min_stepsize, config.max_stepsize)
