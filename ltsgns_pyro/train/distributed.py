r"""Data-parallel meta-training with ``torch.distributed`` (docs/spec.md §7).

Launched by ``torchrun --nproc_per_node N -m ltsgns_pyro.train ...`` (or ``ltsgns train`` under torchrun):
:func:`setup` finds torchrun's environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``) and joins
the process group, backend ``gloo`` on CPU and ``nccl`` on CUDA (rank ``r`` on ``cuda:LOCAL_RANK``).

One θ step over the **global batch** :math:`G` of ``B`` tasks (the single-process run's batch, drawn identically
on every rank from (seed, epoch)):

1. rank ``r`` owns the tasks at positions ``r, r + N, r + 2N, …`` of ``G`` (:func:`shard_spec`) and assembles
   only their data;
2. it runs SEMTRUX on its tasks' rows of the guide table, then the updated rows of all ranks are all-gathered
   (:func:`sync_rows`): every rank holds the whole, current table, so rank 0's checkpoint is complete and
   resumes on any number of ranks;
3. the z samples are drawn for all of ``G`` from the step's generator (as the single process does) and rank
   ``r`` keeps its columns; its loss is :math:`-\frac{1}{SB}\sum_{s,\,b\in r}\log p_\theta(\cdot\mid z_{sb})`,
   so the all-reduced (summed) θ gradient is the gradient of the global batch mean — the single-process
   gradient up to floating-point summation order;
4. clipping, the NaN/Inf check and Adam act on the reduced gradient, identically on every rank.

Only ``theta_step = "manual"`` runs distributed (the ``"svi"`` loss has the same gradient, see
``tests/test_train.py``, but draws its z from the global RNG per sub-batch).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace

import torch
import torch.distributed as dist

from ltsgns_pyro.tasks import BatchSpec
from ltsgns_pyro.train.components import LTSGNS, GMMGuide, TaskSet, fast_target
from ltsgns_pyro.train.config import TrainConfig
from ltsgns_pyro.train.step import DivergenceError, StepStats, batch_elbo, clip_and_step, step_seed


@dataclass(frozen=True)
class DistContext:
    """This process's place in the job: rank, world size, local rank; ``owns_group`` if :func:`setup` joined it."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    owns_group: bool = False

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name)
    if v is None:
        return default
    try:
        return int(v)
    except ValueError:
        raise ValueError(f"environment variable {name}={v!r} is not an integer (set by torchrun)") from None


def setup(device: str = "cpu") -> tuple[DistContext, str]:
    """Join torchrun's process group (if ``WORLD_SIZE`` > 1 or a group exists); the context and this rank's device.

    ``device="cuda"`` becomes ``cuda:LOCAL_RANK`` with backend ``nccl``; otherwise backend ``gloo``.
    """
    if dist.is_available() and dist.is_initialized():
        world, rank = dist.get_world_size(), dist.get_rank()
        local = _env_int("LOCAL_RANK", 0)
        owns = False
    else:
        world, rank, local = _env_int("WORLD_SIZE", 1), _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
        if world <= 1:
            return DistContext(), device
        if not dist.is_available():
            raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
        owns = True
    if device == "cuda":
        device = f"cuda:{local}"
    if device.startswith("cuda"):
        torch.cuda.set_device(torch.device(device))
    if owns:
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return DistContext(rank, world, local, owns), device


def teardown(ctx: DistContext) -> None:
    """Leave the process group if :func:`setup` joined it."""
    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def rank_positions(num_tasks: int, rank: int, world_size: int) -> list[int]:
    """Positions in the global batch owned by ``rank``: ``rank, rank + N, …`` (deterministic, balanced ±1)."""
    return list(range(rank, num_tasks, world_size))


def shard_spec(spec: BatchSpec, rank: int, world_size: int) -> BatchSpec | None:
    """The part of a global batch that ``rank`` assembles (``None`` when it owns no task of it)."""
    pos = rank_positions(len(spec.traj_index), rank, world_size)
    if not pos:
        return None
    return replace(
        spec,
        traj_index=tuple(spec.traj_index[p] for p in pos),
        anchors=tuple(spec.anchors[p] for p in pos),
        context_steps=spec.context_steps[pos],
    )


def _row_buffers(guide: GMMGuide) -> list[tuple[str, torch.Tensor]]:
    """The guide's per-task buffers (mixtures, step sizes, rewards, step counters, sample history)."""
    n = guide.num_tasks
    return [(k, b) for k, b in guide.named_buffers() if k != "seed" and b.dim() > 0 and b.shape[0] == n]


def sync_rows(guide: GMMGuide, ids: torch.Tensor) -> None:
    """All-gather the rows ``ids`` (this rank's tasks, possibly empty) of every rank into every rank's table."""
    bufs = _row_buffers(guide)
    mine = (ids.cpu(), {k: b[ids.cpu()].clone() for k, b in bufs})
    gathered: list = [None] * dist.get_world_size()
    dist.all_gather_object(gathered, mine)
    with torch.no_grad():
        for r_ids, rows in gathered:
            if len(r_ids):
                for k, b in bufs:
                    b[r_ids] = rows[k].to(b.device)


def _all_reduce_grads(params: list[torch.nn.Parameter], device: torch.device) -> None:
    """Sum the θ gradients over ranks; a parameter without a gradient on every rank keeps ``grad = None``."""
    has = torch.tensor([p.grad is not None for p in params], dtype=torch.float64, device=device)
    dist.all_reduce(has)
    used = [p for p, h in zip(params, has.tolist(), strict=True) if h > 0]
    for p in used:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    if used:
        flat = torch.cat([p.grad.reshape(-1) for p in used])
        dist.all_reduce(flat)
        off = 0
        for p in used:
            n = p.numel()
            p.grad.copy_(flat[off : off + n].view_as(p))
            off += n


def distributed_theta_step(
    model: LTSGNS,
    guide: GMMGuide,
    optimizer: torch.optim.Optimizer,
    spec: BatchSpec,
    tasks: TaskSet,
    cfg: TrainConfig,
    seed: int,
    step: int,
    device: str,
) -> StepStats:
    """One data-parallel θ step on the global batch ``spec`` (this rank's share only is assembled); see the module
    docstring. The returned loss, ELBO and acceptance are global-batch means; raises :class:`DivergenceError`
    on every rank alike."""
    if cfg.theta_step != "manual":
        raise ValueError(f"theta_step: distributed training needs 'manual' (same gradient), got {cfg.theta_step!r}")
    t0 = time.perf_counter()
    rank, world = dist.get_rank(), dist.get_world_size()
    B = len(spec.traj_index)
    pos = rank_positions(B, rank, world)
    local = shard_spec(spec, rank, world)
    p0 = next(model.parameters())
    batch = local.build(tasks).to(device) if local is not None else None
    ids = batch.task_ids.cpu() if batch is not None else torch.zeros(0, dtype=torch.long)
    encoding = model.encode(batch) if batch is not None else None
    elbo = accept = 0.0
    if batch is not None:
        res = guide.update(num_iters=cfg.semtrux_iters, task_ids=ids,
                           target=fast_target(model, batch, cfg.sigma_infer, encoding))
        elbo = batch_elbo(guide, ids, res.infos[-1].reward) * len(pos) / B
        accept = res.accept_rate * len(pos) / B
    sync_rows(guide, ids)
    t1 = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    global_ids = tasks.task_ids(spec.traj_index, spec.anchors, spec.id_space)
    g = torch.Generator().manual_seed(step_seed(seed, step))
    z_all = guide.sample_latent(cfg.z_samples, global_ids, g)  # the single process's draw for the whole batch
    if batch is not None:
        z = z_all[:, pos].to(device=p0.device, dtype=p0.dtype)
        loss = -model.log_likelihood(batch, z, encoding, cfg.sigma_train).sum() / (cfg.z_samples * B)
        loss.backward()
        loss_v = loss.detach().double()
    else:
        loss_v = torch.zeros((), dtype=torch.float64, device=p0.device)
    stats = torch.stack([loss_v.to(p0.device), torch.tensor(elbo, dtype=torch.float64, device=p0.device),
                         torch.tensor(accept, dtype=torch.float64, device=p0.device)])
    dist.all_reduce(stats)
    loss_g, elbo_g, accept_g = (float(v) for v in stats.tolist())
    if not torch.isfinite(torch.tensor(loss_g)):
        raise DivergenceError(f"step {step}: θ loss is {loss_g} (NaN/Inf); parameters not updated")
    _all_reduce_grads(list(model.parameters()), p0.device)
    grad_norm = clip_and_step(model, optimizer, cfg, step)
    return StepStats(
        loss=loss_g, elbo=elbo_g, accept=accept_g, grad_norm=grad_norm, semtrux_s=t1 - t0,
        step_s=time.perf_counter() - t0, batch_size=B, context_size=int(spec.context_steps.shape[1]),
    )


def broadcast_float(ctx: DistContext, value: float) -> float:
    """Rank 0's ``value`` on every rank (e.g. the validation MSE that only rank 0 computes)."""
    if not ctx.active:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return float(box[0])
