"""The meta-training loop (docs/spec.md §7): epochs of θ steps, metrics, validation, checkpoints, resume.

Output folder ``RUN``:

* ``config.toml`` — the run's config (``ltsgns train --config RUN/config.toml`` reproduces it).
* ``metrics.csv`` — one row per θ step: epoch, step, C, batch size, θ loss, mean ELBO of the batch's
  posteriors (σ_infer), SEMTRUX acceptance, gradient norm, SEMTRUX seconds, step seconds, wall time.
* ``validation.csv`` — rollout MSE on the validation split at C = ``val_context`` after fresh test-time
  inference, every ``validate_every`` epochs and at the last epoch.
* ``last.pt`` — the latest checkpoint (every epoch end, and every ``checkpoint_every_steps`` steps);
  ``best.pt`` — the checkpoint with the lowest validation MSE.

Determinism: every draw is keyed by (seed, epoch) (batches, context sets), (seed, task, SEMTRUX step)
(SEMTRUX samples) or (seed, step) (θ-step z samples), so a run killed at any point and resumed from its last
checkpoint repeats exactly the same computation and ends bit-identical to an uninterrupted run (same torch
thread count; CPU kernels are deterministic).

Wall-time budget (``train.max_wall_s``, the equal-budget comparison of the experiment grids): the θ-step time is summed
into the checkpoint, and training stops after the step that exhausts it (then validates once and checkpoints).
Where a budget ends a run depends on the machine's speed, so only the steps are reproducible, not their
number; a finished budget run resumed does nothing more.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import torch
from tqdm.auto import tqdm

from ltsgns_pyro.baselines.train import CHECKPOINT_NAME as BASELINE_CHECKPOINT
from ltsgns_pyro.evaluate import LTSGNSPredictor, evaluate
from ltsgns_pyro.tasks import BatchSpec
from ltsgns_pyro.train.checkpoint import check_compatible, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from ltsgns_pyro.train.components import (
    LTSGNS,
    GMMGuide,
    TaskBatch,
    TaskSet,
    build_model,
    data_fingerprint,
    load_tasks,
    semtrux_config,
)
from ltsgns_pyro.train.config import RunConfig
from ltsgns_pyro.train.distributed import DistContext, broadcast_float, distributed_theta_step, setup, teardown
from ltsgns_pyro.train.step import DivergenceError, theta_step

METRICS = ("epoch", "step", "context_size", "batch_size", "loss", "elbo", "accept", "grad_norm", "semtrux_s",
           "step_s", "wall_s")
VALIDATION = ("epoch", "step", "val_rollout_mse", "val_s", "wall_s")


@dataclass
class TrainResult:
    """Outcome of :func:`train`: steps done, last/best validation MSE, wall time (all of it, and the θ-step time
    that ``max_wall_s`` budgets), divergence message, and whether the budget ended the run."""

    out_dir: Path
    epochs: int
    steps: int
    best_val: float
    last_val: float
    wall_s: float
    diverged: str | None = None
    train_s: float = 0.0
    budget_stop: bool = False
    cpu_s: float = 0.0


def epoch_specs(tasks: TaskSet, cfg: RunConfig, epoch: int, seed: int) -> Iterator[BatchSpec]:
    """The epoch's batches as specs: one pass over all auxiliary tasks, or ``batches_per_epoch`` batches from
    consecutive passes (each pass shuffled by (seed, epoch, pass))."""
    d = cfg.data
    kw = dict(batch_cost=d.batch_cost, context_range=(d.context_min, d.context_max), resample=d.resample, seed=seed)
    n = cfg.train.batches_per_epoch
    if n == 0:
        yield from tasks.train_plan(epoch, **kw)
        return

    def passes() -> Iterator[BatchSpec]:
        p = 0
        while True:
            yield from tasks.train_plan(epoch * 10_000 + p, **kw)
            p += 1

    yield from islice(passes(), n)


def epoch_batches(tasks: TaskSet, cfg: RunConfig, epoch: int, seed: int) -> Iterator[TaskBatch]:
    """The epoch's batches (:func:`epoch_specs`, assembled)."""
    return (spec.build(tasks) for spec in epoch_specs(tasks, cfg, epoch, seed))


def make_guide(model: LTSGNS, num_tasks: int, cfg: RunConfig, seed: int) -> GMMGuide:
    """The training guide table over all auxiliary tasks (SEMTRUX variant, K, samples, KL bound from the config)."""
    t = cfg.train
    sc = semtrux_config(t.semtrux_variant, t.num_components, cfg.model.z_dim, t.samples_per_component, t.kl_bound)
    return GMMGuide(model, num_tasks=num_tasks, config=sc, seed=seed)


def make_predictor(model: LTSGNS, num_tasks: int, cfg: RunConfig, seed: int, iters: int | None = None,
                   guide_state: dict | None = None):
    """The test-time LTS-GNS predictor of the config's eval section (its start and stopping rule;
    ``start = "library"`` needs the training guide's state, ``checkpoint["guide"]``)."""
    from dataclasses import replace as _replace

    from ltsgns_pyro.evaluate.predictor import training_library

    e = cfg.eval
    sc = semtrux_config(e.semtrux_variant, cfg.train.num_components, cfg.model.z_dim, e.samples_per_component, None)
    if e.stop_rule != "none":
        sc = _replace(sc, stop_rule=e.stop_rule, stop_window=e.stop_window, stop_rel_tol=e.stop_rel_tol)
    library = None
    if e.start == "library":
        if guide_state is None:
            raise ValueError("eval.start = 'library' needs the run's training guide (checkpoint['guide'])")
        library = training_library(guide_state)
    return LTSGNSPredictor(
        model, num_tasks, sc, iters=e.iters if iters is None else iters, sigma=e.sigma,
        calibration_samples=e.calibration_samples, seed=seed, start=e.start, library=library,
    )


def validate(model: LTSGNS, val: TaskSet, cfg: RunConfig, seed: int) -> float:
    """Rollout MSE at C = ``val_context`` on the validation tasks after fresh test-time inference."""
    pred = make_predictor(model, len(val), cfg, seed, iters=cfg.train.val_iters)
    c = min(cfg.train.val_context, val.num_steps)
    res = evaluate([pred], val, [c], samples=1, batch_size=cfg.eval.batch_size, seed=seed)
    return float(res.rows[0]["rollout_mse"])


class _NoCSV:
    """The logs of ranks other than 0: nothing is written."""

    def write(self, **values: float) -> None:
        pass

    def close(self) -> None:
        pass


class _CSV:
    """An append-only CSV log that, on resume, keeps only the rows up to the checkpoint."""

    def __init__(self, path: Path, columns: tuple[str, ...], keep: Callable[[dict[str, str]], bool] | None) -> None:
        self.path, self.columns = path, columns
        rows = []
        if keep is not None and path.is_file():
            lines = path.read_text().splitlines()
            for line in lines[1:]:
                vals = line.split(",")
                if len(vals) == len(columns) and keep(dict(zip(columns, vals, strict=True))):
                    rows.append(line)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("\n".join([",".join(columns), *rows]) + "\n")
        os.replace(tmp, path)
        self.f = open(path, "a")  # noqa: SIM115 - closed in close()

    def write(self, **values: float) -> None:
        self.f.write(",".join(f"{values[c]:.6g}" if isinstance(values[c], float) else str(values[c])
                              for c in self.columns) + "\n")
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def train(
    cfg: RunConfig,
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    seed: int = 0,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> TrainResult:
    """Meta-train LTS-GNS on ``DIR/{task}_train.h5`` (validation on ``{task}_val.h5``) into ``out_dir``.

    Under torchrun (``WORLD_SIZE`` > 1) the θ steps run data-parallel (:mod:`ltsgns_pyro.train.distributed`);
    rank 0 alone writes ``out_dir`` and validates, every rank reads ``last.pt`` on resume.
    """
    ctx, device = setup(device)
    try:
        return _train(cfg, data_dir, out_dir, seed, device, resume, progress and ctx.is_main,
                      log if ctx.is_main else (lambda s: None), ctx)
    finally:
        teardown(ctx)


def _train(
    cfg: RunConfig,
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    seed: int,
    device: str,
    resume: bool,
    progress: bool,
    log: Callable[[str], None],
    ctx: DistContext,
) -> TrainResult:
    out = Path(out_dir)
    last_path, best_path = out / "last.pt", out / "best.pt"
    if last_path.exists() and not resume:
        raise ValueError(f"{out} already holds a run (last.pt); pass --resume to continue it or choose another --out")
    if (out / BASELINE_CHECKPOINT).exists():
        raise ValueError(f"{out} holds a baseline run ({BASELINE_CHECKPOINT}); choose another --out for LTS-GNS")
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
    tasks = load_tasks(data_dir, cfg, "train", max_trajectories=cfg.data.max_train_trajectories)
    val = load_tasks(data_dir, cfg, "val", context="mesh", max_trajectories=cfg.data.max_val_trajectories)
    fingerprint = data_fingerprint(data_dir, cfg.data.task)
    torch.manual_seed(seed)
    model = build_model(tasks, cfg, device)
    guide = make_guide(model, tasks.num_train_tasks, cfg, seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    epoch = step = step_in_epoch = 0
    best_val = last_val = math.inf
    wall0 = train_s = cpu_s = 0.0
    val_step = -1  # the step the last validation was made at
    ck = None
    if resume and last_path.exists():
        ck = load_checkpoint(last_path)
        check_compatible(ck, cfg.to_dict(), fingerprint, seed, last_path)
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        guide.load_state_dict(ck["guide"])
        set_rng_state(ck["rng"])
        epoch, step, step_in_epoch = ck["epoch"], ck["step"], ck["step_in_epoch"]
        best_val, last_val, wall0 = ck["best_val"], ck["last_val"], ck["wall_s"]
        # a checkpoint from before the budget fields: its whole wall time counts as spent (never a fresh budget)
        train_s, cpu_s = ck.get("train_s", ck["wall_s"]), ck.get("cpu_s", ck["wall_s"])
        val_step = ck.get("val_step", -1)
        log(f"resuming {out} at epoch {epoch}, step {step}")
    if ctx.is_main:
        tmp = out / "config.toml.tmp"
        tmp.write_text(cfg.to_toml())
        os.replace(tmp, out / "config.toml")
        metrics = _CSV(out / "metrics.csv", METRICS, (lambda r: int(r["step"]) <= step) if ck else None)
        # validation rows are written after `epoch` is counted complete: keep those of completed epochs only
        vlog = _CSV(out / "validation.csv", VALIDATION,
                    (lambda r: int(r["epoch"]) <= epoch and int(r["step"]) <= step) if ck else None)
    else:  # other ranks write nothing
        metrics = vlog = _NoCSV()
    t = cfg.train
    total = t.epochs * t.batches_per_epoch if t.batches_per_epoch else None
    bar = tqdm(total=total, initial=step if total else 0, desc="train", unit="step", disable=not progress)
    start = time.perf_counter()

    def checkpoint(path: Path, epoch_: int, in_epoch: int) -> None:
        if not ctx.is_main:  # every rank holds the whole guide table (distributed.sync_rows): rank 0 writes it
            return
        save_checkpoint(
            path,
            {
                "model": model.state_dict(), "optimizer": optimizer.state_dict(), "guide": guide.state_dict(),
                "rng": rng_state(), "epoch": epoch_, "step": step, "step_in_epoch": in_epoch,
                "config": cfg.to_dict(), "data": fingerprint, "seed": seed, "best_val": best_val,
                "last_val": last_val, "wall_s": wall0 + time.perf_counter() - start, "train_s": train_s,
                "cpu_s": cpu_s, "val_step": val_step,
            },
        )

    def run_validation() -> None:
        nonlocal last_val, best_val, val_step
        v0 = time.perf_counter()
        last_val = broadcast_float(ctx, validate(model, val, cfg, seed) if ctx.is_main else math.nan)
        val_step = step
        vlog.write(epoch=epoch, step=step, val_rollout_mse=last_val, val_s=time.perf_counter() - v0,
                   wall_s=wall0 + time.perf_counter() - start)
        if not math.isfinite(last_val):
            log(f"validation MSE at epoch {epoch} is {last_val}")
        elif last_val < best_val:
            best_val = last_val
            checkpoint(best_path, epoch, step_in_epoch)

    def budget_spent() -> bool:
        if t.max_steps and step >= t.max_steps:
            return True
        return bool(t.max_wall_s) and (cpu_s if t.budget_clock == "cpu" else train_s) >= t.max_wall_s

    def validate_at_stop() -> bool:  # a time budget always validates its final θ; a step budget if asked to
        return val_step != step and (bool(t.max_wall_s) and not t.max_steps or t.validate_every > 0)

    diverged = None
    resumed_at = step
    try:
        while epoch < t.epochs and not budget_spent():
            for i, spec in enumerate(epoch_specs(tasks, cfg, epoch, seed)):
                if i < step_in_epoch:
                    continue  # done before the checkpoint we resumed from
                if budget_spent():
                    break
                c0, w0 = time.process_time(), time.perf_counter()
                try:
                    if ctx.active:
                        s = distributed_theta_step(model, guide, optimizer, spec, tasks, t, seed, step, device)
                    else:
                        s = theta_step(model, guide, optimizer, spec.build(tasks).to(device), t, seed, step)
                except DivergenceError as e:
                    diverged = f"training diverged at epoch {epoch}: {e}; kept the last good checkpoint {last_path}"
                    log(diverged)
                    return TrainResult(out, epoch, step, best_val, last_val, wall0 + time.perf_counter() - start,
                                       diverged, train_s=train_s, cpu_s=cpu_s)
                step += 1
                train_s += time.perf_counter() - w0  # batch assembly included, as in the baselines' timed step
                cpu_s += time.process_time() - c0
                if t.max_wall_s and ctx.active:  # every rank stops at the same step: rank 0's clock decides
                    train_s, cpu_s = broadcast_float(ctx, train_s), broadcast_float(ctx, cpu_s)
                wall = wall0 + time.perf_counter() - start
                metrics.write(epoch=epoch, step=step, context_size=s.context_size, batch_size=s.batch_size,
                              loss=s.loss, elbo=s.elbo, accept=s.accept, grad_norm=s.grad_norm,
                              semtrux_s=s.semtrux_s, step_s=s.step_s, wall_s=wall)
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{s.loss:.4g}", val=f"{last_val:.3g}")
                step_in_epoch = i + 1
                if t.checkpoint_every_steps and step % t.checkpoint_every_steps == 0:
                    checkpoint(last_path, epoch, step_in_epoch)
            else:  # the epoch ran to its end
                step_in_epoch = 0
                epoch += 1
                if (t.validate_every and epoch % t.validate_every == 0) or epoch == t.epochs:
                    run_validation()
                checkpoint(last_path, epoch, 0)
                continue
            break  # the budget ran out inside the epoch
        if budget_spent() and (validate_at_stop() or step != resumed_at):  # the budget ended the run here
            if validate_at_stop():
                run_validation()
            checkpoint(last_path, epoch, step_in_epoch)
    finally:
        bar.close()
        metrics.close()
        vlog.close()
    return TrainResult(out, epoch, step, best_val, last_val, wall0 + time.perf_counter() - start,
                       train_s=train_s, budget_stop=budget_spent(), cpu_s=cpu_s)


def load_run(run_dir: str | os.PathLike, which: str = "best") -> tuple[RunConfig, dict]:
    """Config and checkpoint of a run (``best.pt``, falling back to ``last.pt``)."""
    from ltsgns_pyro.train.config import config_from_dict

    run = Path(run_dir)
    path = run / f"{which}.pt"
    if not path.exists():
        path = run / "last.pt"
    ck = load_checkpoint(path)
    doc = {sec: {k: v for k, v in vals.items()} for sec, vals in ck["config"].items()}
    return config_from_dict(doc, str(path)), ck
