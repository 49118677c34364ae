"""The LTS-GNS generative model as a Pyro model (docs/spec.md §5; paper §4, eqs. for p_θ(y | x, z, G) p(z)).

    plate "tasks" (size = all tasks of the id space, subsample = batch.task_ids):
        z_l ~ p(z)                                 (N(0, I), or a fixed random GMM)
        h   = MPN_θ(G_l)                            (encoder, independent of z)
        ŷ(t) = ProDMP(decoder_θ(h, z_l))(t)         (whole trajectory from the anchor state)
        y_c ~ N(ŷ(t_c), σ² I)                       (mesh context, site "context")
        or   factor -½ Σ_c Chamfer(ŷ(t_c), P_c)/σ²  (point-cloud context, site "context")
        trajectory = ŷ(t(steps))                     (deterministic site, when steps are requested)

The task plate is Pyro's data-subsampling plate: ``pyro.plate("tasks", size=batch.num_tasks_total,
subsample=batch.task_ids)``, so every site inside it is scaled by ``N / B`` and any guide that opens the same
plate (``GMMGuide`` reads it from the model, autoguides take ``create_plates=model.task_plate``) estimates the
ELBO of all N tasks from a batch.

The model runs vectorised over leading sample dims of z: with ``z`` of shape ``[S, B, d]`` (an outer
``pyro.plate`` at dim -2, or conditioning) every site's log density has shape ``[S, B]``. The encoder result
(:class:`Encoding`) can be computed once per task batch and passed back in (``encoding=``), and
:meth:`LTSGNS.target` returns the fast ``z -> log p̃(z)`` callable that inference uses.

A task batch with no context frames is prior-only: the model samples z and adds no observation site, so
the posterior equals the prior. ``observe=False`` samples the context instead of observing it (posterior
predictive of the context through ``Predictive``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any, NamedTuple

import pyro
import pyro.distributions as dist
import torch
from pyro.nn import PyroModule

from ltsgns_pyro.families import family
from ltsgns_pyro.graph import GraphSpec, mesh_node_index
from ltsgns_pyro.likelihood import chamfer_log_factor, gaussian_log_likelihood
from ltsgns_pyro.nn import MessagePassingNetwork, NodeDecoder, ProDMP, ProDMPParameters, TrajectoryHead, dense
from ltsgns_pyro.seeding import Stream, stream_seed
from ltsgns_pyro.tasks import TaskBatch


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of the model (defaults: the paper's plate setting, docs/spec.md §4–5); frozen.

    ``sigma`` is the observation noise of the likelihood of the Pyro model and of :meth:`LTSGNS.target`
    (0.01); ``target(batch, sigma=...)`` takes another σ explicitly (the reference used σ = 1 for the θ loss).
    ``tau_min``/``tau_range``: the decoder's ``tau = tau_min + tau_range · sigmoid(o)``; the ProDMP basis grid
    covers ``tau >= tau_min``. :meth:`for_family` applies a task family's preset.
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
    auto_scale: bool = True  # the reference LTS-GNS configs set auto_scale_basis: True (docs/spec.md §4)
    basis: str = "phase"  # ProDMP RBFs in the phase (Li et al. 2023) or "time" (docs/spec.md §4)
    tau_min: float = 0.3
    tau_range: float = 3.0
    decoder_init_scale: float = 1.0  # NodeDecoder output_init_scale: initial weight/goal outputs × this

    @classmethod
    def for_family(cls, name: str, **overrides: Any) -> ModelConfig:
        """The config of task family ``name``: its ``sigma`` and ``model_preset`` (``ltsgns_pyro.families``),
        then ``overrides``; an unknown field raises ``ValueError`` naming it."""
        fam = family(name)
        values = {"sigma": fam.sigma, **fam.model_preset, **overrides}
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"ModelConfig.for_family({name!r}): unknown fields {unknown}")
        return cls(**values)

    @classmethod
    def cpu(cls) -> ModelConfig:
        """The 2-core laptop size of the ``*-cpu`` presets, shared by LTS-GNS and MGN(MP) (so that MGN(MP) is
        LTS-GNS with z ≡ 0 at the same size): H = 64, 3 blocks × 1, decoder 64, 10 basis functions, σ 0.01, the
        decoder's initial outputs × 0.01 (untrained predictions near the anchor state)."""
        return cls(latent=64, num_blocks=3, repeats=1, decoder_hidden=64, num_basis=10, sigma=0.01,
                   decoder_init_scale=0.01)

    def replace(self, **changes: Any) -> ModelConfig:
        """A copy with ``changes`` (validated again)."""
        return replace(self, **changes)

    def __post_init__(self) -> None:
        if self.basis not in ("phase", "time"):
            raise ValueError(f"ModelConfig.basis: expected 'phase' or 'time', got {self.basis!r}")
        if self.prior not in ("normal", "gmm"):
            raise ValueError(f"ModelConfig.prior: expected 'normal' or 'gmm', got {self.prior!r}")
        if self.sigma <= 0:
            raise ValueError(f"ModelConfig.sigma: must be positive, got {self.sigma}")
        if not self.decoder_init_scale > 0:
            raise ValueError(f"ModelConfig.decoder_init_scale: must be positive, got {self.decoder_init_scale}")
        if self.tau_min <= 0 or self.tau_range <= 0:
            raise ValueError(f"ModelConfig.tau_min/tau_range: must be positive, got {self.tau_min}, {self.tau_range}")
        for name in ("latent", "num_blocks", "repeats", "decoder_hidden", "num_basis"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig.{name}: must be at least 1, got {getattr(self, name)}")


class Encoding(NamedTuple):
    """Encoder output of a task batch: mesh-node latents ``h [B, N, H]`` (does not depend on z)."""

    h: torch.Tensor


class LTSGNS(PyroModule):
    """LTS-GNS model ``p_θ(y | t, z, G) p(z)``; ``forward(batch)`` is the Pyro model (docs/spec.md §5)."""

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
            tau_min=cfg.tau_min,
            tau_range=cfg.tau_range,
            output_init_scale=cfg.decoder_init_scale,
        )
        self.head = TrajectoryHead(
            ProDMP(num_basis=cfg.num_basis, auto_scale=cfg.auto_scale, basis=cfg.basis, tau_min=cfg.tau_min)
        )
        if cfg.prior == "gmm":
            g = torch.Generator().manual_seed(stream_seed(cfg.prior_seed, Stream.PRIOR))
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
    @property
    def dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    def encode(self, batch: TaskBatch) -> Encoding:
        """Run the MPN once on the batched anchor graphs; keep the mesh-node latents ``[B, N, H]``."""
        batch.check_compatible(self.spec.dim, self.dtype)
        g = batch.graph
        h = self.encoder(g.node_features, g.edge_features, g.edge_index)
        return Encoding(h=h[mesh_node_index(g)])

    def trajectory(
        self, encoding: Encoding, z: torch.Tensor | None, anchor_pos: torch.Tensor, times: torch.Tensor
    ) -> torch.Tensor:
        """Positions ``[..., B, Q, N, D]`` at trajectory times ``times`` (``[B, Q]`` or ``[Q]``)."""
        params = self.decoder(encoding.h, None if z is None else z.to(encoding.h.dtype))
        return self.head(params, anchor_pos, times.to(encoding.h.dtype))

    def _steps(self, batch: TaskBatch, steps: torch.Tensor | None) -> torch.Tensor:
        if steps is None:
            steps = batch.target_steps if batch.target_steps is not None else torch.arange(batch.num_steps + 1)
        steps = torch.as_tensor(steps, device=batch.anchor_pos.device)
        if steps.numel() and (steps.min() < 0 or steps.max() > batch.num_steps):
            raise ValueError(f"steps: frames must lie in [0, {batch.num_steps}], got {steps.tolist()}")
        return steps

    def predict(
        self,
        batch: TaskBatch,
        z: torch.Tensor | None,
        steps: torch.Tensor | None = None,
        encoding: Encoding | None = None,
    ) -> torch.Tensor:
        """Predicted mesh positions ``[..., B, Q, N, D]`` at absolute frames ``steps`` (default: the batch's
        ``target_steps``, else every frame ``0..T``)."""
        encoding = encoding if encoding is not None else self.encode(batch)
        times = batch.times_of(self._steps(batch, steps).expand(batch.num_tasks, -1))
        return self.trajectory(encoding, z, batch.anchor_pos, times)

    def log_likelihood(
        self, batch: TaskBatch, z: torch.Tensor, encoding: Encoding | None = None, sigma: float | None = None
    ) -> torch.Tensor:
        """``log p_θ(context | z, G)`` per sample and task, ``[..., B]`` (0 for an empty context)."""
        sigma = self.config.sigma if sigma is None else sigma
        if batch.context_size == 0:
            return torch.zeros(z.shape[:-1], dtype=z.dtype, device=z.device)
        encoding = encoding if encoding is not None else self.encode(batch)
        nodes = self._context_nodes(batch)
        if nodes is not None:
            encoding = Encoding(encoding.h[:, nodes])
        anchor = batch.anchor_pos if nodes is None else batch.anchor_pos[:, nodes]
        pred = self.trajectory(encoding, z, anchor, batch.context_times)  # [..., B, C, N | Ns, D]
        return self._context_log_factor(batch, pred, sigma)

    @staticmethod
    def _context_nodes(batch: TaskBatch) -> torch.Tensor | None:
        """The mesh nodes the context term reads: None (all) for mesh context, ``batch.surface_nodes`` for point
        clouds unless that is every node. The decoder and ProDMP act per node, so decoding only these nodes
        (slicing ``h`` and the anchor state first) gives exactly the surface predictions of the full decode."""
        if batch.context_pos is not None or len(batch.surface_nodes) == batch.anchor_pos.shape[-2]:
            return None
        return batch.surface_nodes.to(batch.anchor_pos.device)

    def _context_log_factor(self, batch: TaskBatch, pred: torch.Tensor, sigma: float) -> torch.Tensor:
        """The context term (docs/spec.md §5) of ``pred [..., B, C, N', D]``: the predictions at :meth:`_context_nodes`
        (for point clouds N' = Ns surface nodes, or all N nodes when the surface is the whole mesh)."""
        if batch.context_pos is not None:
            return gaussian_log_likelihood(pred, batch.context_pos, sigma)
        if pred.shape[-2] != len(batch.surface_nodes):
            pred = pred[..., batch.surface_nodes, :]
        return chamfer_log_factor(pred, batch.point_clouds, batch.point_mask, sigma)

    # ---- the Pyro model ----------------------------------------------------------------------------------
    def task_plate(self, batch: TaskBatch, *args: Any, **kwargs: Any) -> pyro.plate:
        """The model's task plate for ``batch``: ``pyro.plate("tasks", size=num_tasks_total, subsample=task_ids)``.

        Pass it to Pyro's autoguides so they follow the batch's subsample:
        ``AutoNormal(model, create_plates=model.task_plate)``.
        """
        return pyro.plate("tasks", size=batch.num_tasks_total, subsample=batch.task_ids, dim=-1)

    def forward(
        self,
        batch: TaskBatch,
        encoding: Encoding | None = None,
        steps: torch.Tensor | None = None,
        observe: bool = True,
    ) -> torch.Tensor:
        """Pyro model: sample site ``"z"`` ``[B, d]`` in the task plate, observe site ``"context"``.

        Args:
            batch: the task batch (its ``task_ids`` are the plate's subsample of ``num_tasks_total`` tasks).
            encoding: a precomputed :meth:`encode` result for this batch.
            steps: absolute frames ``[Q]`` for the deterministic site ``"trajectory"`` ``[..., B, Q, N, D]`` (the
                predicted mesh); default ``batch.target_steps`` (evaluation batches), no site if both are None.
            observe: False samples ``"context"`` from ``Normal(ŷ(t_c), σ)`` over the mesh at the context
                frames (``obs=None``) instead of scoring the data, so ``Predictive`` returns posterior-predictive
                context samples ``[..., B, C, N, D]``; for point-cloud batches too (the Chamfer factor is not a
                distribution one can sample).
        """
        if steps is None:
            steps = batch.target_steps
        with self.task_plate(batch) as ids:
            if not torch.equal(ids.to(batch.task_ids.device), batch.task_ids):
                raise ValueError(
                    "the guide opened plate 'tasks' with other tasks than batch.task_ids (Pyro replays the guide's "
                    "subsample into the model). AutoContinuous guides (AutoMultivariateNormal, AutoIAFNormal, ...) "
                    "draw their own subsample and hold one joint latent for one batch shape: use them on a full, "
                    "ordered batch of all tasks, or use GMMGuide or AutoNormal(model, create_plates=model.task_plate)"
                )
            z = pyro.sample("z", self.prior())
            if batch.context_size == 0 and steps is None:
                return z
            encoding = encoding if encoding is not None else self.encode(batch)
            zz = z.to(encoding.h.dtype)
            # point clouds read only the surface nodes: decode just those when no trajectory needs all (exact)
            nodes = self._context_nodes(batch) if observe and batch.context_size else None
            params = self.decoder(encoding.h, zz) if steps is not None or nodes is None else None
            if steps is not None:
                times = batch.times_of(self._steps(batch, steps).expand(batch.num_tasks, -1))
                pyro.deterministic("trajectory", self.head(params, batch.anchor_pos, times), event_dim=3)
            if batch.context_size == 0:
                return z
            if nodes is not None:
                params = self.decoder(encoding.h[:, nodes], zz) if params is None else ProDMPParameters(
                    params.weights[..., nodes, :, :], params.goal[..., nodes, :], params.tau[..., nodes])
            anchor = batch.anchor_pos if nodes is None else batch.anchor_pos[:, nodes]
            pred = self.head(params, anchor, batch.context_times.to(encoding.h.dtype))
            if not observe:
                pyro.sample("context", dist.Normal(pred, self.config.sigma).to_event(3))
            elif batch.context_pos is not None:
                pyro.sample("context", dist.Normal(pred, self.config.sigma).to_event(3), obs=batch.context_pos)
            else:
                pyro.factor("context", self._context_log_factor(batch, pred, self.config.sigma))
        return z

    def target(self, batch: TaskBatch, sigma: float | None = None) -> Callable[[torch.Tensor], torch.Tensor]:
        """``z [..., B, d] -> log p̃(z) = log p(context | z) + log p(z)`` ``[..., B]`` with the encoder run once.

        The fast path for inference: the returned callable reuses one :class:`Encoding` for every call. Its
        values are per task and unscaled (no ``N / B`` factor: that belongs to the ELBO of the plate). Use it
        with ``GMMGuide.update(target=..., task_ids=batch.task_ids)``. It is a function of z alone: the encoder
        runs once without gradient and the decoder's layers under :func:`~ltsgns_pyro.nn.dense.frozen_weights`
        (detached weights), so no θ gradient flows through it and only ∇_z costs anything (take it with
        ``torch.autograd.grad(..., inputs=z)``); for a θ loss use the model itself (``Trace_ELBO``).
        """
        batch.check_compatible(self.spec.dim, self.dtype)
        with torch.no_grad():  # ∇_z only: the encoding is a constant of the target
            encoding = self.encode(batch) if batch.context_size else None
        prior = self.prior()

        def log_p_tilde(z: torch.Tensor) -> torch.Tensor:
            zz = z.to(self.dtype)
            with dense.frozen_weights():  # ∇_z only: no weight gradient is computed (nn/dense.py)
                ll = self.log_likelihood(batch, zz, encoding, sigma) if encoding is not None else 0.0
            return prior.log_prob(zz) + ll

        return log_p_tilde
