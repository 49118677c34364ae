"""The MeshGraphNets core: encode, process, decode (Pfaff et al. 2021; DeepMind's ``core_model`` layout).

Encoder and processor are the project's :class:`~ltsgns_pyro.nn.MessagePassingNetwork` (embeddings and
``num_blocks`` blocks with separate weights, ``repeats = 1`` for MGN, docs/spec.md §4); the decoder is an MLP on
every node latent. The core knows nothing about meshes, features or normalisation: that is the job of
the domain model (:mod:`ltsgns_pyro.baselines.mesh_model`).
"""

from __future__ import annotations

import torch
from torch import nn

from ltsgns_pyro.nn import MLP, MessagePassingNetwork


class EncodeProcessDecode(nn.Module):
    """``(node_features [N, Fn], edge_features [E, Fe], edge_index [2, E], nodes=None) -> [N | K, out_dim]``.

    ``nodes`` (long ``[K]``) decodes only those node latents (e.g. the mesh nodes; kinematic nodes need
    no output).

    Args:
        node_in, edge_in: raw (already normalised) feature sizes.
        out_dim: outputs per node (D for a velocity).
        latent: latent size H (128).
        num_blocks: message-passing blocks with separate weights (5).
        repeats: applications of each block with shared weights (1 for MGN, docs/spec.md §4).
        decoder_hidden, decoder_layers: width and hidden layers of the decoder MLP.
    """

    def __init__(
        self, node_in: int, edge_in: int, out_dim: int, *, latent: int = 128, num_blocks: int = 5,
        repeats: int = 1, decoder_hidden: int = 128, decoder_layers: int = 2,
    ) -> None:
        super().__init__()
        self.processor = MessagePassingNetwork(node_in, edge_in, latent=latent, num_blocks=num_blocks, repeats=repeats)
        self.decoder = MLP(latent, decoder_hidden, out_dim, num_hidden_layers=decoder_layers)

    def forward(
        self, node_features: torch.Tensor, edge_features: torch.Tensor, edge_index: torch.Tensor,
        nodes: torch.Tensor | None = None,
    ) -> torch.Tensor:
        h = self.processor(node_features, edge_features, edge_index)
        return self.decoder(h if nodes is None else h.index_select(0, nodes))
