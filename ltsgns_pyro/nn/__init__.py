"""Networks: message passing network, ProDMP basis, decoders (docs/spec.md §4).

Works on plain tensors only (no imports from other ``ltsgns_pyro`` packages).

* :class:`MessagePassingNetwork` — ``(x [N, Fn], edge_attr [E, Fe], edge_index [2, E]) -> h [N, H]``
* :class:`ProDMP` — closed-form trajectories ``positions(w [..., W], g, tau, y0, times) -> [..., Q]``
* :class:`NodeDecoder` — ``(h, z) -> ProDMPParameters(weights [..., N, D, W], goal [..., N, D], tau [..., N])``
* :class:`TrajectoryHead` — ``(params, y0 [..., N, D], times) -> positions [..., Q, N, D]``
* :func:`rk4_prodmp` — RK4 reference integration of the ProDMP ODE
* :mod:`~ltsgns_pyro.nn.dense` — the affine map of every layer (oneDNN on AVX-512 CPUs, ``set_linear_backend``)
* :mod:`~ltsgns_pyro.nn.fused` — compiled prediction passes of the MPN updates (``set_fused_backend``)
"""

from ltsgns_pyro.nn import dense, fused
from ltsgns_pyro.nn.decoder import NodeDecoder, ProDMPParameters, TrajectoryHead
from ltsgns_pyro.nn.mlp import MLP, NEGATIVE_SLOPE, Embedding
from ltsgns_pyro.nn.mpn import (
    EdgeUpdate,
    MessagePassingBlock,
    MessagePassingNetwork,
    NodeUpdate,
    inverse_in_degree,
    scatter_mean,
)
from ltsgns_pyro.nn.prodmp import ProDMP, tau_from_logit
from ltsgns_pyro.nn.prodmp_rk4 import rk4_prodmp

__all__ = [
    "MLP",
    "NEGATIVE_SLOPE",
    "EdgeUpdate",
    "Embedding",
    "MessagePassingBlock",
    "MessagePassingNetwork",
    "NodeDecoder",
    "NodeUpdate",
    "ProDMP",
    "ProDMPParameters",
    "TrajectoryHead",
    "dense",
    "fused",
    "inverse_in_degree",
    "rk4_prodmp",
    "scatter_mean",
    "tau_from_logit",
]
