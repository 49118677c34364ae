"""The LTS-GNS generative model as a Pyro model (SPEC §5; paper §4, eqs. for p_θ(y | x, z, G) p(z)).

    z_l ~ p(z)                                   (N(0, I), or a fixed random GMM)      inside plate "tasks"
    h   = MPN_θ(G_l)                              (encoder, independent of z)
    ŷ(t) = ProDMP(decoder_θ(h, z_l))(t)           (whole trajectory from the anchor state)
    y_c ~ N(ŷ(t_c), σ² I)                         (mesh context, site "context")
    or   factor -½ Σ_c Chamfer(ŷ(t_c), P_c)/σ²    (point-cloud context, site "context")

The model runs vectorised over leading sample dims of z: with ``z`` of shape ``[S, B, d]`` (an outer
``pyro.plate`` at dim -2, or conditioning) every site's log density has shape ``[S, B]``. The encoder result
(:class:`Encoding`) can be computed once per task batch and passed back in (``encoding=``), and
:meth:`LTSGNS.target` returns the fast ``z -> log p̃(z)`` callable that inference uses.

A task batch with no context frames is prior-only: the model samples z and adds no observation site, so
the posterior equals the prior.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import pyro
import pyro.distributions as dist
import torch
from pyro.nn import PyroModule

from ltsgns_pyro.data.pointcloud import boundary_edges
from ltsgns_pyro.data.tasks import TaskBatch
from ltsgns_pyro.graph import GraphSpec, mesh_node_index
from ltsgns_pyro.likelihood import chamfer_log_factor, gaussian_log_likelihood
from ltsgns_pyro.nn import MessagePassingNetwork, NodeDecoder, ProDMP, TrajectoryHead


@dataclass
class ModelConfig:
    """Hyper-parameters of the model (defaults: the paper's plate setting, SPEC §4–5).

    ``sigma`` is the observation noise of the likelihood used for inference (0.01). Meta-training may use
    another σ for the θ loss (the reference used 1); the training loop passes it explicitly.
    """

    latent: int = 128
    num_blocks: int = 5
    repeats: int = 2
    z_dim: int = 8
    decoder_hidden: int = 128
    decoder_layers: int = 2
    num_basis: int = 10
    sigma: float = 0.01
    prior: str = "normal"
    prior_components: int = 3
    prior_seed: int = 0
    split_first_layer: bool = True
    auto_scale: bool = True  # the reference LTS-GNS configs set auto_scale_basis: True (SPEC §4)
    basis: str = "phase"  # ProDMP RBFs in the phase (Li et al. 2023) or "time" (SPEC §4)

    def __post_init__(self) -> None:
        if self.basis not in ("phase", "time"):
            raise ValueError(f"ModelConfig.basis: expected 'phase' or 'time', got {self.basis!r}")
        if self.prior not in ("normal", "gmm"):
            raise ValueError(f"ModelConfig.prior: expected 'normal' or 'gmm', got {self.prior!r}")
        if self.sigma <= 0:
            raise ValueError(f"ModelConfig.sigma: must be positive, got {self.sigma}")
        for name in ("latent", "num_blocks", "repeats", "decoder_hidden", "num_basis"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig.{name}: must be at least 1, got {getattr(self, name)}")


class Encoding(NamedTuple):
    """Encoder output of a task batch: mesh-node latents ``h [B, N, H]`` (does not depend on z)."""

    h: torch.Tensor


class LTSGNS(PyroModule):
    """LTS-GNS model ``p_θ(y | t, z, G) p(z)``; ``forward(batch)`` is the Pyro model (SPEC §5)."""

    def __init__(self, spec: GraphSpec, config: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = config or ModelConfig()
        self.spec, self.config = spec, cfg
        self.encoder = MessagePassingNetwork(
            spec.node_dim,
            spec.edge_dim,
            latent=cfg.latent,
            num_blocks=cfg.num_blocks,
            repeats=cfg.repeats,
            split_first_layer=cfg.split_first_layer,
        )
        self.decoder = NodeDecoder(
            latent=cfg.latent,
            z_dim=cfg.z_dim,
            hidden=cfg.decoder_hidden,
            out_dim=spec.dim,
            num_basis=cfg.num_basis,
            num_hidden_layers=cfg.decoder_layers,
            split_first_layer=cfg.split_first_layer,
        )
        self.head = TrajectoryHead(ProDMP(num_basis=cfg.num_basis, auto_scale=cfg.auto_scale, basis=cfg.basis))
        if cfg.prior == "gmm":
            g = torch.Generator().manual_seed(cfg.prior_seed)
            self.register_buffer("prior_means", torch.randn(cfg.prior_components, cfg.z_dim, generator=g))

    # ---- prior ------------------------------------------------------------------------------------------
    def prior(self) -> dist.Distribution:
        """``p(z)`` with event shape ``[d]``: N(0, I) or the fixed random GMM (means ~ N(0, I), cov I)."""
        d = self.config.z_dim
        p = next(self.parameters())
        f = dict(dtype=p.dtype, device=p.device)
        if self.config.prior == "normal":
            return dist.Normal(torch.zeros(d, **f), torch.ones(d, **f)).to_event(1)
        k = self.prior_means.shape[0]
        comp = dist.MultivariateNormal(self.prior_means.to(**f), scale_tril=torch.eye(d, **f).expand(k, d, d))
        return dist.MixtureSameFamily(dist.Categorical(logits=torch.zeros(k, **f)), comp)

    # ---- deterministic parts ----------------------------------------------------------------------------
    def check_batch(self, batch: TaskBatch) -> None:
        """Clear errors for inconsistent task batches (node counts, NaN, times outside the trajectory)."""
        n = batch.graph.num_mesh_nodes
        if batch.anchor_pos.shape[0] != batch.graph.num_graphs or (n != batch.anchor_pos.shape[1]).any():
            raise ValueError(
                f"TaskBatch: anchor_pos {tuple(batch.anchor_pos.shape)} does not match the graphs' mesh node "
                f"counts {n.tolist()}"
            )
        if batch.anchor_pos.shape[-1] != self.spec.dim:
            raise ValueError(f"TaskBatch: positions have D={batch.anchor_pos.shape[-1]}, the model D={self.spec.dim}")
        if not torch.isfinite(batch.anchor_pos).all():
            raise ValueError("TaskBatch.anchor_pos: contains NaN or Inf")
        if batch.context_pos is not None and not torch.isfinite(batch.context_pos).all():
            raise ValueError("TaskBatch.context_pos: contains NaN or Inf")
        t = batch.context_times
        if t.numel() and (t.min() <= 0 or t.max() > 1 + 1e-6):
            raise ValueError(
                f"TaskBatch.context_times: must lie in (0, 1] (the anchor's future), got [{t.min():.3g}, {t.max():.3g}]"
            )

    def encode(self, batch: TaskBatch) -> Encoding:
        """Run the MPN once on the batched anchor graphs; keep the mesh-node latents ``[B, N, H]``."""
        self.check_batch(batch)
        g = batch.graph
        h = self.encoder(g.node_features, g.edge_features, g.edge_index)
        return Encoding(h=h[mesh_node_index(g)])

    def trajectory(
        self, encoding: Encoding, z: torch.Tensor | None, anchor_pos: torch.Tensor, times: torch.Tensor
    ) -> torch.Tensor:
        """Positions ``[..., B, Q, N, D]`` at trajectory times ``times`` (``[B, Q]`` or ``[Q]``)."""
        params = self.decoder(encoding.h, None if z is None else z.to(encoding.h.dtype))
        return self.head(params, anchor_pos, times.to(encoding.h.dtype))

    def predict(
        self,
        batch: TaskBatch,
        z: torch.Tensor | None,
        steps: torch.Tensor | None = None,
        encoding: Encoding | None = None,
    ) -> torch.Tensor:
        """Predicted mesh positions ``[..., B, Q, N, D]`` at absolute frames ``steps`` (default: anchor..T)."""
        encoding = encoding if encoding is not None else self.encode(batch)
        if steps is None:
            steps = batch.target_steps if batch.target_steps is not None else torch.arange(batch.num_steps + 1)
        steps = torch.as_tensor(steps, device=batch.anchor_pos.device)
        times = batch.times_of(steps.expand(batch.num_tasks, -1))
        return self.trajectory(encoding, z, batch.anchor_pos, times)

    def surface_nodes(self, batch: TaskBatch) -> torch.Tensor:
        """Mesh nodes compared with point clouds: the outline nodes in 2D, all recorded nodes in 3D."""
        if self.spec.dim == 2:
            return torch.as_tensor(boundary_edges(batch.faces).ravel(), device=batch.anchor_pos.device).unique()
        return torch.arange(batch.anchor_pos.shape[1], device=batch.anchor_pos.device)

    def log_likelihood(
        self, batch: TaskBatch, z: torch.Tensor, encoding: Encoding | None = None, sigma: float | None = None
    ) -> torch.Tensor:
        """``log p_θ(context | z, G)`` per sample and task, ``[..., B]`` (0 for an empty context)."""
        sigma = self.config.sigma if sigma is None else sigma
        if batch.context_size == 0:
            return torch.zeros(z.shape[:-1], dtype=z.dtype, device=z.device)
        encoding = encoding if encoding is not None else self.encode(batch)
        pred = self.trajectory(encoding, z, batch.anchor_pos, batch.context_times)  # [..., B, C, N, D]
        if batch.context_pos is not None:
            return gaussian_log_likelihood(pred, batch.context_pos, sigma)
        nodes = self.surface_nodes(batch)
        return chamfer_log_factor(pred[..., nodes, :], batch.point_clouds, batch.point_mask, sigma)

    # ---- the Pyro model ----------------------------------------------------------------------------------
    def forward(self, batch: TaskBatch, encoding: Encoding | None = None) -> torch.Tensor:
        """Pyro model: sample site ``"z"`` ``[B, d]`` in plate ``"tasks"``, observe site ``"context"``."""
        with pyro.plate("tasks", batch.num_tasks, dim=-1):
            z = pyro.sample("z", self.prior())
            if batch.context_size == 0:
                return z
            encoding = encoding if encoding is not None else self.encode(batch)
            pred = self.trajectory(encoding, z, batch.anchor_pos, batch.context_times)
            if batch.context_pos is not None:
                obs = dist.Normal(pred, self.config.sigma).to_event(3)
                pyro.sample("context", obs, obs=batch.context_pos)
            else:
                nodes = self.surface_nodes(batch)
                pyro.factor(
                    "context",
                    chamfer_log_factor(pred[..., nodes, :], batch.point_clouds, batch.point_mask, self.config.sigma),
                )
        return z

    def target(self, batch: TaskBatch, sigma: float | None = None) -> Callable[[torch.Tensor], torch.Tensor]:
        """``z [..., B, d] -> log p̃(z) = log p(context | z) + log p(z)`` ``[..., B]`` with the encoder run once.

        The fast path for inference: the returned callable reuses one :class:`Encoding` for every call.
        Model parameters are not detached; call it under ``torch.no_grad``-free code and differentiate
        with ``torch.autograd.grad(..., inputs=z)`` so no parameter accumulates ``.grad``.
        """
        encoding = self.encode(batch) if batch.context_size else None
        prior = self.prior()

        def log_p_tilde(z: torch.Tensor) -> torch.Tensor:
            zz = z.to(next(self.parameters()).dtype)
            ll = self.log_likelihood(batch, zz, encoding, sigma) if encoding is not None else 0.0
            return prior.log_prob(zz) + ll

        return log_p_tilde
