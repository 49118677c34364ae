"""The user-facing calls that compose the layers below: load a trained run, infer a task's latent z from its
context, predict trajectories with their spread (docs/training.md, docs/inference.md).

Each call is a thin composition of the functions the CLI uses, so what it returns is what ``ltsgns evaluate``
computes: :func:`infer_latent` runs the same test-time SEMTRUX as :class:`~ltsgns_pyro.evaluate.LTSGNSPredictor`
(fresh mixtures from the prior, the model's fast target, docs/spec.md §6–7), :func:`predict` draws the same
posterior-predictive trajectories (z ~ q, the boundary condition of the prescribed nodes, observation noise σ).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from inference import GMMGuide
from ltsgns_pyro.evaluate import LTSGNSPredictor
from ltsgns_pyro.model import LTSGNS
from ltsgns_pyro.seeding import Stream, stream_seed
from ltsgns_pyro.tasks import TaskBatch, TaskSet, apply_prescribed
from ltsgns_pyro.train.components import load_tasks
from ltsgns_pyro.train.config import RunConfig
from ltsgns_pyro.train.evaluation import model_from_checkpoint
from ltsgns_pyro.train.loop import load_run as load_checkpoint_and_config
from ltsgns_pyro.train.loop import make_predictor

__all__ = ["LatentPosterior", "LoadedRun", "PredictiveTrajectories", "infer_latent", "load_run", "predict"]


@dataclass
class LoadedRun:
    """A trained LTS-GNS run: the model (gradients off), its config and the tasks of one split.

    Unpacks as ``model, config, tasks = load_run(...)``; ``step`` is the checkpoint's θ step.
    """

    model: LTSGNS
    config: RunConfig
    tasks: TaskSet
    step: int
    run_dir: Path

    def __iter__(self) -> Iterator[object]:
        return iter((self.model, self.config, self.tasks))


def load_run(
    run_dir: str | os.PathLike,
    data_dir: str | os.PathLike,
    split: str = "test",
    context: str = "mesh",
    which: str = "best",
    device: str = "cpu",
    max_trajectories: int = 0,
) -> LoadedRun:
    """Model, config and tasks of the run in ``run_dir`` in one call.

    Args:
        run_dir: the folder ``ltsgns train`` wrote (``best.pt``, else ``last.pt``).
        data_dir: the folder with ``{task}_{split}.h5``.
        split: the split whose tasks are returned (``"test"``, ``"val"`` or ``"train"``).
        context: context type of the tasks, ``"mesh"`` or ``"pointcloud"``.
        which: ``"best"`` or ``"last"`` checkpoint.
        device: where the model is put.
        max_trajectories: keep only the split's first trajectories (0: all).
    """
    cfg, ck = load_checkpoint_and_config(run_dir, which)
    tasks = load_tasks(data_dir, cfg, split, context=context, max_trajectories=max_trajectories)
    model = model_from_checkpoint(tasks, cfg, ck, device)
    return LoadedRun(model, cfg, tasks, int(ck["step"]), Path(run_dir))


@dataclass
class LatentPosterior:
    """The fitted per-task posterior q_b(z) ≈ p(z | context_b) of a batch: a Gaussian mixture per task.

    Attributes:
        guide: the :class:`inference.GMMGuide` holding the mixtures (a Pyro guide for ``Predictive``); its table
            has a row per task of the batch's id space, the batch's rows are ``task_ids``.
        batch: the tasks the posterior was fitted on (their context frames, anchor graphs, prescribed path).
        model: the model whose latent site ``"z"`` the guide approximates.
        iters: SEMTRUX iterations run; ``sigma``: the likelihood σ used; ``seed``: the guide's seed.
        inference_s: wall time of the fit.
    """

    guide: GMMGuide
    batch: TaskBatch
    model: LTSGNS
    iters: int
    sigma: float
    seed: int
    inference_s: float

    @property
    def task_ids(self) -> torch.Tensor:
        return self.batch.task_ids.cpu()

    def mixtures(self):
        """The mixtures of the batch's tasks (``log_weights [B, K]``, ``means [B, K, d]``, ``chol [B, K, d, d]``)."""
        return self.guide.gmm(self.task_ids)

    def mean(self) -> torch.Tensor:
        """Mixture mean per task ``[B, d]`` (float64)."""
        return self.guide.moments(self.task_ids)[0]

    def covariance(self) -> torch.Tensor:
        """Mixture covariance per task ``[B, d, d]`` (float64)."""
        return self.guide.moments(self.task_ids)[1]

    def sample(self, num_samples: int, seed: int = 0) -> torch.Tensor:
        """``num_samples`` draws ``z [n, B, d]`` per task (float64)."""
        return self.guide.sample_latent(num_samples, self.task_ids, torch.Generator().manual_seed(seed))

    def log_prob(self, z: torch.Tensor) -> torch.Tensor:
        """``log q_b(z)`` for ``z [..., B, d]`` -> ``[..., B]``."""
        return self.guide.log_q(z, self.task_ids)


def infer_latent(
    model: LTSGNS,
    batch: TaskBatch,
    config: RunConfig | None = None,
    iters: int | None = None,
    sigma: float | None = None,
    seed: int = 0,
) -> LatentPosterior:
    """Fit the posterior over z of every task in ``batch`` from its context frames (docs/spec.md §6).

    Test-time inference as the evaluation runs it: mixtures reset to the prior's draw, then ``iters`` SEMTRUX
    iterations on log p(context | z) + log p(z) with likelihood σ ``sigma``. Defaults come from ``config.eval``
    (the run's test-time settings) or, without a config, from :class:`~ltsgns_pyro.train.EvalConfig`.

    Args:
        model: a trained model (its parameters are not changed).
        batch: test tasks with context (``TaskSet.test_batches(C)``); mesh or point-cloud context.
        config: the run's config (``load_run(...).config``), for the SEMTRUX variant, K and samples.
        iters: SEMTRUX iterations (default ``config.eval.iters``).
        sigma: likelihood σ at test time (default ``config.eval.sigma``, 0.01).
        seed: seed of the guide's sample streams.
    """
    cfg = config or RunConfig()
    cfg = replace(cfg, model=model.config)
    e = replace(cfg.eval, iters=cfg.eval.iters if iters is None else int(iters),
                sigma=cfg.eval.sigma if sigma is None else float(sigma))
    cfg = replace(cfg, eval=e)
    p = next(model.parameters())
    batch = batch.to(p.device)
    predictor: LTSGNSPredictor = make_predictor(model, batch.num_tasks_total, cfg, seed)
    t0 = time.perf_counter()
    predictor.infer(batch)
    return LatentPosterior(predictor.guide, batch, model, e.iters, e.sigma, seed, time.perf_counter() - t0)


@dataclass
class PredictiveTrajectories:
    """Posterior-predictive mesh trajectories of a batch.

    Attributes:
        draws: ``[S, B, Q, N, D]``: ŷ(z_s) + σ·ε for z_s ~ q (without noise if ``observation_noise=False``),
            prescribed nodes on their recorded path.
        mean: ``[B, Q, N, D]`` mean over the draws; ``std``: their standard deviation (the spread).
        steps: ``[Q]`` absolute frames predicted.
    """

    draws: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor
    steps: torch.Tensor

    def interval(self, level: float = 0.9) -> tuple[torch.Tensor, torch.Tensor]:
        """Central ``level`` interval of the draws per coordinate (lower, upper), each ``[B, Q, N, D]``."""
        lo = (1 - level) / 2
        q = torch.quantile(self.draws, torch.tensor([lo, 1 - lo], dtype=self.draws.dtype), dim=0)
        return q[0], q[1]


def predict(
    posterior: LatentPosterior,
    num_samples: int = 32,
    steps: torch.Tensor | None = None,
    observation_noise: bool = True,
    seed: int | None = None,
) -> PredictiveTrajectories:
    """Whole trajectories from ``num_samples`` draws of the posterior (docs/spec.md §5, §7).

    One encoder pass per batch, one decoder + ProDMP pass for all draws; the prescribed nodes follow their
    recorded path (``apply_prescribed``). ``steps``: absolute frames (default the batch's ``target_steps``).
    With ``observation_noise`` the draws include the likelihood noise σ, as the evaluation's calibration does.
    """
    model, batch = posterior.model, posterior.batch
    seed = posterior.seed if seed is None else seed
    p = next(model.parameters())
    ids = posterior.task_ids
    g = torch.Generator().manual_seed(stream_seed(seed, Stream.PREDICT, 2, batch.context_size, int(ids[0])))
    z = posterior.guide.sample_latent(num_samples, ids, g).to(device=p.device, dtype=p.dtype)
    with torch.no_grad():
        draws = model.predict(batch, z, steps=steps)
        if observation_noise:
            gn = torch.Generator().manual_seed(stream_seed(seed, Stream.PREDICT, 3, batch.context_size))
            noise = torch.randn(draws.shape, generator=gn, dtype=draws.dtype).to(draws.device)
            draws = draws + posterior.sigma * noise
        if steps is None or (batch.target_steps is not None and torch.equal(steps.cpu(), batch.target_steps.cpu())):
            draws = apply_prescribed(draws, batch)
    used = steps if steps is not None else batch.target_steps
    if used is None:
        used = torch.arange(draws.shape[-3])
    return PredictiveTrajectories(draws, draws.mean(0), draws.std(0), used)
