"""MeshGraphNet step model for deformable meshes pushed by a kinematic object (docs/spec.md §7 baselines; Pfaff
et al. 2021, as the LTS-GNS paper ran it: §5 "Baselines").

The domain model around the generic core (:class:`~ltsgns_pyro.baselines.core.EncodeProcessDecode`), as
DeepMind's ``cloth_model`` is around ``core_model``:

* **Graph** (docs/spec.md §3) of the *current* state, rebuilt every step with torch ops
  (:class:`~ltsgns_pyro.graph.BatchGraphBuilder`): mesh edges with mesh-space (frame-0) *and* world-space
  (current) relative positions and norms; collider–collider edges (plate); kinematic↔mesh edges within
  the task's radius (0.3 plate, 0.2 tissue, at most 100 per kinematic node) from the current positions.
* **Node features**: one-hot type, the kinematic node's next displacement ``c_{t+1} − c_t`` (its
  recorded path), the mesh node's velocity ``x_t − x_{t−1}`` (zero at frame 0), and for MGN(M)
  (``use_material``) the normalised Poisson ratio ``2 (ν − ν_min) / (ν_max − ν_min) − 1`` on every node
  (ν range [−0.9, 0.49]).
* **Output**: per mesh node the next position increment ``Δ = x_{t+1} − x_t`` (a velocity per frame);
  integrator ``x_{t+1} = x_t + Δ``; kinematic nodes are not predicted, they follow the recorded path.
* **Prescribed mesh nodes** (``MeshState.prescribed``: plate bottom row, tissue base and gripped patch)
  carry a flag node feature, get no training noise, are left out of the loss and of the target
  normaliser, and follow their recorded path in the rollout (MeshGraphNets' mask of non-normal nodes).
* **Normalisers** (:class:`~ltsgns_pyro.baselines.normalizer.OnlineNormalizer`) of node features, edge
  features and targets: running mean/std, accumulated by :meth:`MeshStepModel.loss` in training mode,
  frozen after ``norm_max_updates`` updates, std floored at ``norm_epsilon``.
* **Training noise and target correction** (:func:`noisy_training_pair`): Gaussian noise
  ``ε ~ N(0, σ² I)``, ``σ = 0.01``, is added to the current mesh positions, ``x̃_t = x_t + ε``, before
  the graph and the velocity input ``x̃_t − x_{t−1}`` are computed; the target is the increment that
  leads from the *noisy* state back to the true next state, ``Δ* = x_{t+1} − x̃_t = (x_{t+1} − x_t) − ε``.
  A perfect model therefore returns ``x_{t+1}`` exactly from a perturbed input (it learns to undo small
  rollout errors); with ``σ = 0`` the target is the plain increment. The loss is the MSE between the
  network output and the normalised target, over mesh nodes and coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from ltsgns_pyro.baselines.core import EncodeProcessDecode
from ltsgns_pyro.baselines.normalizer import OnlineNormalizer
from ltsgns_pyro.baselines.states import MeshState
from ltsgns_pyro.families import family
from ltsgns_pyro.graph import BatchGraphBuilder, Graph, GraphSpec


@dataclass(frozen=True)
class MGNConfig:
    """Hyper-parameters of the MGN step model (defaults: the paper's, App. Table "hyperparameters").

    ``latent`` 128, ``num_blocks`` 5, ``repeats`` 1 (MGN row of the table), LeakyReLU, mean aggregation,
    input noise ``noise_std`` 0.01 (paper §5). ``use_material`` gives MGN(M). ``velocity_input`` adds the
    mesh velocity ``x_t − x_{t−1}`` to the node features (Pfaff et al.'s input). ``norm_epsilon`` is
    1e-6 rather than MeshGraphNets' 1e-8: a feature that is constant in the data still shows float32
    rounding noise of ~1e-8, which a 1e-8 floor would blow up to O(1) random inputs; the smallest
    meaningful std we measured is 9e-5 (tissue gripper displacement per frame, normalised coordinates).
    """

    latent: int = 128
    num_blocks: int = 5
    repeats: int = 1
    decoder_hidden: int = 128
    decoder_layers: int = 2
    noise_std: float = 0.01
    use_material: bool = False
    velocity_input: bool = True
    norm_max_updates: int = 1_000_000
    norm_epsilon: float = 1e-6

    def __post_init__(self) -> None:
        for name in ("latent", "num_blocks", "repeats", "decoder_hidden", "decoder_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"MGNConfig.{name}: must be at least 1, got {getattr(self, name)}")
        if self.noise_std < 0:
            raise ValueError(f"MGNConfig.noise_std: must be >= 0, got {self.noise_std}")
        if self.norm_max_updates < 0:
            raise ValueError(f"MGNConfig.norm_max_updates: must be >= 0, got {self.norm_max_updates}")
        if self.norm_epsilon <= 0:
            raise ValueError(f"MGNConfig.norm_epsilon: must be positive, got {self.norm_epsilon}")


def noisy_training_pair(
    state: MeshState, next_pos: torch.Tensor, noise_std: float, generator: torch.Generator | None = None
) -> tuple[MeshState, torch.Tensor]:
    """Training input and noise-corrected target (see the module docstring).

    Returns ``(noisy_state, target)`` with ``noisy_state.pos = x_t + ε`` (``ε ~ N(0, noise_std²)`` drawn
    from ``generator`` on the CPU, so a seed fixes it on any device; zero on prescribed nodes) and
    ``target = x_{t+1} − x̃_t``: ``noisy_state.pos + target == next_pos`` for every draw.
    """
    if noise_std > 0:
        eps = torch.randn(state.pos.shape, generator=generator, dtype=torch.float64)
        eps = eps * state.free().cpu().unsqueeze(-1)  # prescribed nodes stay on their recorded path
        state = replace(state, pos=state.pos + (noise_std * eps).to(state.pos))
    return state, next_pos - state.pos


class MeshStepModel(nn.Module):
    """MGN / MGN(M) one-step model: ``MeshState -> next mesh positions`` (see the module docstring).

    Args:
        spec: the task's graph spec; it must have ``world_edges=True`` (use :meth:`for_task`).
        edges: ``[E, 2]`` mesh edges; collider_faces: collider triangles (plate) or None.
        config: :class:`MGNConfig`.
        nu_range: the data's range of Poisson's ratio (``TaskFamily.nu_range``), mapped to [-1, 1] as MGN(M)'s
            material input; required with ``config.use_material`` (:meth:`for_task` passes the family's).
    """

    def __init__(
        self,
        spec: GraphSpec,
        edges: np.ndarray,
        collider_faces: np.ndarray | None,
        config: MGNConfig | None = None,
        nu_range: tuple[float, float] | None = None,
    ) -> None:
        super().__init__()
        if not spec.world_edges:
            raise ValueError("MeshStepModel: MGN needs world-space edge features: a GraphSpec with world_edges=True")
        self.spec, self.config = spec, config or MGNConfig()
        cfg = self.config
        if cfg.use_material and nu_range is None:
            raise ValueError("MeshStepModel.nu_range: MGN(M) (use_material) needs the family's ν range")
        self.nu_range = None if nu_range is None else (float(nu_range[0]), float(nu_range[1]))
        self.builder = BatchGraphBuilder(spec, edges, collider_faces)
        # + 1: the prescribed-node flag (MeshGraphNets' node type of mesh nodes with a scripted path)
        self.node_dim = spec.node_dim + 1 + (spec.dim if cfg.velocity_input else 0) + (1 if cfg.use_material else 0)
        self.core = EncodeProcessDecode(
            self.node_dim, spec.edge_dim, spec.dim, latent=cfg.latent, num_blocks=cfg.num_blocks,
            repeats=cfg.repeats, decoder_hidden=cfg.decoder_hidden, decoder_layers=cfg.decoder_layers,
        )
        norm = dict(max_updates=cfg.norm_max_updates, epsilon=cfg.norm_epsilon)
        self.node_norm = OnlineNormalizer(self.node_dim, **norm)
        self.edge_norm = OnlineNormalizer(spec.edge_dim, **norm)
        self.target_norm = OnlineNormalizer(spec.dim, **norm)

    @classmethod
    def for_task(
        cls, task: str, dim: int, edges: np.ndarray, collider_faces: np.ndarray | None, config: MGNConfig | None = None
    ) -> MeshStepModel:
        """The task's graph spec (docs/spec.md §3 radius, collider edges) with world-space edge features, and its ν
        range."""
        spec = GraphSpec.for_task(task, dim, world_edges=True)
        return cls(spec, edges, collider_faces, config, nu_range=family(task).nu_range)

    # ---- features -----------------------------------------------------------------------------------
    def graph(self, state: MeshState) -> tuple[Graph, torch.Tensor]:
        """The batched graph of the state and its raw node features ``[B·(N+M), node_dim]``."""
        b, n, d = state.pos.shape
        has = self.spec.has_collider
        vel = state.collider_next - state.collider if has else None
        g = self.builder(state.rest, state.pos, state.collider if has else None, vel)
        per = g.node_features.shape[0] // b
        flag = state.prescribed.to(state.pos.dtype) if state.prescribed is not None else state.pos.new_zeros(b, n)
        parts = [g.node_features.view(b, per, -1), torch.cat([flag, flag.new_zeros(b, per - n)], 1).unsqueeze(2)]
        if self.config.velocity_input:
            mesh_vel = state.pos - state.prev
            parts.append(torch.cat([mesh_vel, mesh_vel.new_zeros(b, per - n, d)], 1))
        if self.config.use_material:
            lo, hi = self.nu_range
            nu = 2.0 * (state.nu.to(state.pos.dtype) - lo) / (hi - lo) - 1.0
            parts.append(nu.view(b, 1, 1).expand(b, per, 1))
        return g, torch.cat(parts, 2).reshape(b * per, -1)

    def forward(self, state: MeshState, accumulate: bool = False) -> torch.Tensor:
        """Normalised output ``[B, N, D]`` (``accumulate`` first feeds the input normalisers this batch)."""
        g, x = self.graph(state)
        if accumulate:
            self.node_norm.update(x)
            self.edge_norm.update(g.edge_features)
        b, n = state.pos.shape[:2]
        mesh_nodes = (g.node_ptr[:-1].unsqueeze(1) + torch.arange(n, device=x.device)).reshape(-1)
        out = self.core(self.node_norm(x), self.edge_norm(g.edge_features), g.edge_index, mesh_nodes)
        return out.view(b, n, -1)

    # ---- loss and integrator ------------------------------------------------------------------------
    def loss(self, state: MeshState, next_pos: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """One-step MSE on normalised, noise-corrected targets over the free (not prescribed) mesh nodes; in
        training mode the normalisers accumulate (the target normaliser on free nodes only)."""
        noisy, target = noisy_training_pair(state, next_pos, self.config.noise_std if self.training else 0.0, generator)
        free = state.free()
        if self.training:
            self.target_norm.update(target[free])
        out = self(noisy, accumulate=self.training)
        err = ((out - self.target_norm(target)) ** 2)[free]
        if err.numel() == 0:
            raise ValueError("MeshStepModel.loss: every mesh node of the batch is prescribed")
        return err.mean()

    def integrate(self, state: MeshState, output: torch.Tensor) -> torch.Tensor:
        """Next mesh positions ``x_t + Δ`` from a normalised output ``[B, N, D]`` (first-order integrator)."""
        return state.pos + self.target_norm.inverse(output)

    def step(self, state: MeshState) -> torch.Tensor:
        """Predicted mesh positions at the next frame ``[B, N, D]`` (no normaliser update)."""
        return self.integrate(state, self(state))
