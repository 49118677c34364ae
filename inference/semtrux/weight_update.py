r"""Step 6 of SEMTRUX: the component-weight update (docs/spec.md §6).

.. math::

    \log w \leftarrow \operatorname{log\_softmax}\big(\log w + \beta_w\,\mathbb E_{\mathcal N_k}[\delta]\big),

then every weight is floored at ``min_weight`` and the weights are renormalised. A task whose rewards
are not all finite keeps its weights.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["update_weights"]


def update_weights(log_weights: Tensor, reward: Tensor, beta: float = 1.0, min_weight: float = 1e-8) -> Tensor:
    """New log-weights ``[B, K]`` (each row sums to one after ``exp``)."""
    ok = torch.isfinite(reward).all(-1, keepdim=True)
    step = torch.where(ok, beta * reward, torch.zeros_like(reward))
    new = torch.log_softmax(log_weights + step, dim=-1)
    if min_weight > 0:
        new = torch.clamp(new, min=math.log(min_weight))
        new = new - torch.logsumexp(new, dim=-1, keepdim=True)
    return torch.where(ok, new, log_weights)
