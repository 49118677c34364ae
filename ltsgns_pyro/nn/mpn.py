"""Message passing network (docs/spec.md §4; MeshGraphNets ``core_model.py`` style: encode, process).

Shapes: ``N`` nodes and ``E`` directed edges of one graph or of many graphs concatenated with index
offsets (nothing here is graph-specific); ``edge_index[0]`` = source, ``edge_index[1]`` = destination;
messages flow source -> destination and a node aggregates its *incoming* edges.

Equations (Pfaff et al. 2021, eqs. 1-2, with the LTS-GNS choices of docs/spec.md §4):

* edge update  e'_ij = e_ij + LN(MLP_e([h_i, h_j, e_ij]))           -> :class:`EdgeUpdate`
* node update  h'_j  = h_j  + LN(MLP_v([h_j, mean_{i->j} e'_ij]))   -> :class:`NodeUpdate`
* mean aggregation (zero for nodes without incoming edges)           -> :func:`scatter_mean`

The first edge layer ``W [h_src, h_dst, e] + b`` is split as ``W1 h_src + W2 h_dst + W3 e + b``, with the
node projections ``W1 h``, ``W2 h`` computed on the N nodes *before* gathering to the E edges
(``split_first_layer=True``; ~3x fewer edge FLOPs in that layer). ``split_first_layer=False`` evaluates
the same function with the same parameters through the concatenation (the textbook form).

Kernels: every affine map is :func:`~ltsgns_pyro.nn.dense.linear` (oneDNN on AVX-512 CPUs); outside autograd
the gather + activation of the split edge layer and the residual LayerNorm of both updates are fused passes
(:mod:`~ltsgns_pyro.nn.fused`). Same function, float32 rounding aside.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ltsgns_pyro.nn.dense import linear
from ltsgns_pyro.nn.fused import concat_mean_compiled, edge_preactivation, residual_layer_norm
from ltsgns_pyro.nn.mlp import MLP, NEGATIVE_SLOPE, Embedding


def scatter_mean(values: torch.Tensor, index: torch.Tensor, inv_count: torch.Tensor) -> torch.Tensor:
    """Mean of ``values [E, H]`` grouped by ``index [E]`` -> ``[N, H]`` (docs/spec.md §4 mean aggregation).

    ``inv_count [N]`` is ``1 / max(count, 1)`` (see :func:`inverse_in_degree`), so nodes without incoming
    edges get exactly zero. Uses native ``index_add``.
    """
    out = values.new_zeros(inv_count.shape[0], values.shape[-1]).index_add_(0, index, values)
    return out * inv_count.unsqueeze(-1)


def inverse_in_degree(dst: torch.Tensor, num_nodes: int, dtype: torch.dtype) -> torch.Tensor:
    """``1 / max(in-degree, 1)`` per node, ``[N]``; computed once per forward and reused by every block."""
    deg = torch.zeros(num_nodes, dtype=dtype, device=dst.device)
    deg.index_add_(0, dst, torch.ones_like(dst, dtype=dtype))
    return 1.0 / deg.clamp_min(1.0)


class EdgeUpdate(nn.Module):
    """Edge update ``e' = e + LN(MLP([h_src, h_dst, e]))`` (MGN eq. 1, docs/spec.md §4).

    The MLP is ``Linear(3H, hidden) -> LeakyReLU -> Linear(hidden, H)``; its first ``Linear`` holds the
    stacked weight ``W = [W1 | W2 | W3]`` used by both evaluation modes.
    """

    def __init__(self, latent: int, hidden: int | None = None) -> None:
        super().__init__()
        hidden = latent if hidden is None else hidden
        self.latent = latent
        self.first = nn.Linear(3 * latent, hidden)
        self.second = nn.Linear(hidden, latent)
        self.norm = nn.LayerNorm(latent)

    def hidden_layer(
        self, h: torch.Tensor, e: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, split: bool
    ) -> torch.Tensor:
        """``LeakyReLU(W [h_src, h_dst, e] + b)`` -> ``[E, hidden]``, split (project nodes, then gather) or concat."""
        w, b, H = self.first.weight, self.first.bias, self.latent
        if split:
            p_src = linear(h, w[:, :H])  # [N, hidden]: W1 h on nodes, before gathering
            p_dst = linear(h, w[:, H : 2 * H])  # [N, hidden]: W2 h
            pre = linear(e, w[:, 2 * H :], b)  # [E, hidden]: W3 e + b
            return edge_preactivation(pre, p_src, p_dst, src, dst, NEGATIVE_SLOPE)  # + gathers, activated
        x = torch.cat([h.index_select(0, src), h.index_select(0, dst), e], dim=-1)  # [E, 3H]
        return F.leaky_relu(linear(x, w, b), NEGATIVE_SLOPE)

    def forward(
        self, h: torch.Tensor, e: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, split: bool = True
    ) -> torch.Tensor:
        m = self.hidden_layer(h, e, src, dst, split)
        return residual_layer_norm(e, linear(m, self.second.weight, self.second.bias), self.norm)


class NodeUpdate(nn.Module):
    """Node update ``h' = h + LN(MLP([h, mean of incoming e']))`` (MGN eq. 2, docs/spec.md §4)."""

    def __init__(self, latent: int, hidden: int | None = None) -> None:
        super().__init__()
        hidden = latent if hidden is None else hidden
        self.mlp = MLP(2 * latent, hidden, latent, num_hidden_layers=1)
        self.norm = nn.LayerNorm(latent)

    def forward(
        self, h: torch.Tensor, e: torch.Tensor, dst: torch.Tensor, inv_deg: torch.Tensor
    ) -> torch.Tensor:
        x = concat_mean_compiled(h, e, dst, inv_deg)  # [h, mean of incoming e'] in one pass, or None
        if x is None:
            x = torch.cat([h, scatter_mean(e, dst, inv_deg)], dim=-1)  # [N, 2H]
        return residual_layer_norm(h, self.mlp(x), self.norm)


class MessagePassingBlock(nn.Module):
    """One message-passing step: :class:`EdgeUpdate` then :class:`NodeUpdate` (own weights per block)."""

    def __init__(self, latent: int, hidden: int | None = None) -> None:
        super().__init__()
        self.edge = EdgeUpdate(latent, hidden)
        self.node = NodeUpdate(latent, hidden)

    def forward(
        self, h: torch.Tensor, e: torch.Tensor, src: torch.Tensor, dst: torch.Tensor,
        inv_deg: torch.Tensor, split: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        e = self.edge(h, e, src, dst, split)
        h = self.node(h, e, dst, inv_deg)
        return h, e


class MessagePassingNetwork(nn.Module):
    """Encoder + processor of docs/spec.md §4: embeddings, ``num_blocks`` blocks each applied ``repeats`` times.

    Args:
        node_in, edge_in: raw node / edge feature sizes.
        latent: latent size H (128 in the paper).
        num_blocks: number of blocks with separate weights (5).
        repeats: times each block is applied with shared weights (2 for LTS-GNS, 1 for MGN).
        split_first_layer: evaluate the first edge layer in split form (fast) or via concatenation
            (reference); same parameters, same function. May be toggled after construction.
        hidden: hidden width of the update MLPs (default ``latent``).
        embed_norm: LayerNorm after the linear embeddings (see :class:`~ltsgns_pyro.nn.mlp.Embedding`).

    ``forward(node_features [N, Fn], edge_features [E, Fe], edge_index [2, E]) -> node latents [N, H]``.
    """

    def __init__(
        self, node_in: int, edge_in: int, latent: int = 128, num_blocks: int = 5, repeats: int = 2,
        split_first_layer: bool = True, hidden: int | None = None, embed_norm: bool = True,
    ) -> None:
        super().__init__()
        if num_blocks < 0 or repeats < 1:
            raise ValueError(f"need num_blocks >= 0 and repeats >= 1, got {num_blocks}, {repeats}")
        self.node_in, self.edge_in, self.latent, self.repeats = node_in, edge_in, latent, repeats
        self.split_first_layer = split_first_layer
        self.node_embed = Embedding(node_in, latent, norm=embed_norm)
        self.edge_embed = Embedding(edge_in, latent, norm=embed_norm)
        self.blocks = nn.ModuleList(MessagePassingBlock(latent, hidden) for _ in range(num_blocks))

    def _check(self, x: torch.Tensor, ea: torch.Tensor, edge_index: torch.Tensor) -> None:
        if x.dim() != 2 or x.shape[1] != self.node_in:
            raise ValueError(f"node_features must be [N, {self.node_in}], got {tuple(x.shape)}")
        if ea.dim() != 2 or ea.shape[1] != self.edge_in:
            raise ValueError(f"edge_features must be [E, {self.edge_in}], got {tuple(ea.shape)}")
        if edge_index.dim() != 2 or edge_index.shape[0] != 2 or edge_index.shape[1] != ea.shape[0]:
            raise ValueError(
                f"edge_index must be [2, E] with E = {ea.shape[0]}, got {tuple(edge_index.shape)}"
            )
        if edge_index.dtype != torch.long:
            raise TypeError(f"edge_index must be a LongTensor, got {edge_index.dtype}")
        if edge_index.numel() and (int(edge_index.min()) < 0 or int(edge_index.max()) >= x.shape[0]):
            raise IndexError(f"edge_index out of range for {x.shape[0]} nodes")

    def forward(
        self, node_features: torch.Tensor, edge_features: torch.Tensor, edge_index: torch.Tensor
    ) -> torch.Tensor:
        self._check(node_features, edge_features, edge_index)
        src, dst = edge_index[0], edge_index[1]
        h = self.node_embed(node_features)
        e = self.edge_embed(edge_features)
        inv_deg = inverse_in_degree(dst, h.shape[0], h.dtype)
        for block in self.blocks:
            for _ in range(self.repeats):
                h, e = block(h, e, src, dst, inv_deg, self.split_first_layer)
        return h
