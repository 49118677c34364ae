r"""One meta-training step (docs/spec.md §7, paper §4.2): SEMTRUX on the batch's posteriors, then Adam on θ.

1. **E-like step**: ``semtrux_iters`` SEMTRUX iterations on the batch's rows of the guide table (all training
   auxiliary tasks), through the model's fast target with :math:`\sigma_{infer}` (0.01).
2. **θ step**: :math:`\mathcal L(\theta) = -\frac{1}{SB}\sum_{s,b}\log p_\theta(\text{context}_b\mid z_{sb})`
   with :math:`z_{sb}\sim q_b` detached (S = 32) and :math:`\sigma_{train}` (reference 1.0); the KL term
   does not depend on θ with a fixed prior, so this is the ELBO's θ gradient.

Two implementations of step 2 (``TrainConfig.theta_step``):

* ``"manual"``: the encoder runs once per step; SEMTRUX reuses its (detached) output.
* ``"svi"``: Pyro's ``Trace_ELBO(num_particles=S, vectorize_particles=True).differentiable_loss`` of
  ``poutine.scale(model, (σ_model/σ_train)²)`` with the guide. Scaling every log density by
  :math:`(\sigma_m/\sigma_t)^2` turns :math:`-\tfrac12\|r\|^2/\sigma_m^2` into :math:`-\tfrac12\|r\|^2/\sigma_t^2`;
  the remaining terms (log σ, the prior, log q) have no θ gradient, so the gradient equals the manual one.
  The guide's samples come from torch's global generator, reseeded per step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from pyro import poutine
from pyro.infer import Trace_ELBO

from ltsgns_pyro.seeding import Stream, stream_seed
from ltsgns_pyro.train.components import LTSGNS, GMMGuide, TaskBatch, fast_target
from ltsgns_pyro.train.config import TrainConfig


class DivergenceError(RuntimeError):
    """The θ loss or its gradient became NaN/Inf; parameters were not updated."""


@dataclass
class StepStats:
    """What one step did (the ``metrics.csv`` columns)."""

    loss: float
    elbo: float
    accept: float
    grad_norm: float
    semtrux_s: float
    step_s: float
    batch_size: int
    context_size: int


def step_seed(seed: int, step: int, stream: int = 0) -> int:
    """Seed of the θ step's z samples, a function of (run seed, global step) only: resumed runs redraw them."""
    return stream_seed(seed, Stream.THETA, step, stream)


def batch_elbo(guide: GMMGuide, task_ids: torch.Tensor, reward: torch.Tensor) -> float:
    """Mean over tasks of ELBO_b = Σ_k w_bk E_{N_k}[log p̃ − log q] from SEMTRUX's per-component rewards."""
    w = guide.gmm(task_ids).log_weights.exp()
    r = torch.where(torch.isfinite(reward), reward, torch.zeros_like(reward))
    return float((w * r).sum(-1).mean())


def clip_and_step(model: LTSGNS, optimizer: torch.optim.Optimizer, cfg: TrainConfig, step: int) -> float:
    """Clip the θ gradients to ``cfg.grad_clip`` (0: no clipping), check them, take the Adam step; the norm."""
    params = [p for p in model.parameters() if p.grad is not None]
    clip = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, clip))
    if not torch.isfinite(torch.tensor(grad_norm)):
        raise DivergenceError(f"step {step}: θ gradient norm is {grad_norm} (NaN/Inf); parameters not updated")
    optimizer.step()
    return grad_norm


def theta_step(
    model: LTSGNS,
    guide: GMMGuide,
    optimizer: torch.optim.Optimizer,
    batch: TaskBatch,
    cfg: TrainConfig,
    seed: int,
    step: int,
) -> StepStats:
    """One training step on ``batch`` (global step index ``step``); raises :class:`DivergenceError` on NaN/Inf."""
    t0 = time.perf_counter()
    ids = batch.task_ids.cpu()
    encoding = model.encode(batch) if cfg.theta_step == "manual" else None
    # manual: SEMTRUX reuses the θ step's encoder output (detached); svi: the model's own fast target
    target = fast_target(model, batch, cfg.sigma_infer, encoding) if encoding is not None else model.target(
        batch, cfg.sigma_infer
    )
    res = guide.update(num_iters=cfg.semtrux_iters, task_ids=ids, target=target)
    t1 = time.perf_counter()
    info = res.infos[-1]
    elbo = batch_elbo(guide, ids, info.reward)
    optimizer.zero_grad(set_to_none=True)
    if cfg.theta_step == "manual":
        g = torch.Generator().manual_seed(step_seed(seed, step))
        p = next(model.parameters())
        z = guide.sample_latent(cfg.z_samples, ids, g).to(device=p.device, dtype=p.dtype)
        loss = -model.log_likelihood(batch, z, encoding, cfg.sigma_train).mean()
    else:
        torch.manual_seed(step_seed(seed, step))
        scaled = poutine.scale(model, scale=(model.config.sigma / cfg.sigma_train) ** 2)
        elbo_fn = Trace_ELBO(num_particles=cfg.z_samples, vectorize_particles=True, max_plate_nesting=1)
        # the task plate scales the ELBO by num_tasks_total / B (the batch is a subsample): per-task mean
        loss = elbo_fn.differentiable_loss(scaled, guide, batch) / batch.num_tasks_total
    if not torch.isfinite(loss):
        raise DivergenceError(f"step {step}: θ loss is {float(loss.detach())} (NaN/Inf); parameters not updated")
    loss.backward()
    grad_norm = clip_and_step(model, optimizer, cfg, step)
    return StepStats(
        loss=float(loss.detach()),
        elbo=elbo,
        accept=res.accept_rate,
        grad_norm=grad_norm,
        semtrux_s=t1 - t0,
        step_s=time.perf_counter() - t0,
        batch_size=batch.num_tasks,
        context_size=batch.context_size,
    )
