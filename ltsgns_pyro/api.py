"""The user-facing calls that compose the layers below: load a trained run (or the model shipped with the
package), infer a task's latent z from its context, predict trajectories with their spread (docs/training.md,
docs/inference.md).

Each call is a thin composition of the functions the CLI uses, so what it returns is what ``ltsgns evaluate``
computes: :func:`infer_latent` runs the same test-time SEMTRUX as :class:`~ltsgns_pyro.evaluate.LTSGNSPredictor`
(fresh mixtures from the prior, the model's fast target, docs/spec.md §6–7), :func:`predict` draws the same
posterior-predictive trajectories (z ~ q, the boundary condition of the prescribed nodes, observation noise σ).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from inference import GMMGuide
from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.evaluate import LTSGNSPredictor
from ltsgns_pyro.graph import GraphSpec
from ltsgns_pyro.model import LTSGNS
from ltsgns_pyro.seeding import Stream, stream_seed
from ltsgns_pyro.tasks import TaskBatch, TaskSet, apply_prescribed
from ltsgns_pyro.train.components import DTYPES, load_tasks
from ltsgns_pyro.train.config import RunConfig, config_from_dict
from ltsgns_pyro.train.evaluation import model_from_checkpoint
from ltsgns_pyro.train.loop import load_run as load_checkpoint_and_config
from ltsgns_pyro.train.loop import make_predictor, validate

__all__ = [
    "LatentPosterior", "LoadedRun", "Pretrained", "PredictiveTrajectories", "infer_latent", "load_run", "predict",
    "pretrained", "save_pretrained",
]

#: where the models shipped with the package live: ``pretrained/NAME/{model.pt, info.json}``
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"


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
    With ``observation_noise`` the draws are the full predictive ŷ(z) + σ·ε (σ the posterior's likelihood σ);
    without, the latent predictive ŷ(z), the evaluation's ``Prediction.draws``.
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


@dataclass
class Pretrained:
    """A model shipped with the package, with what is needed to reproduce its data.

    Unpacks as ``model, config, info = pretrained("plate")``. ``info`` records the task, the data set's split
    sizes and seed (``ltsgns generate TASK --sizes ... --seed ...`` regenerates it bit for bit), the training
    seed and θ steps, and the validation rollout MSE the model reached (``val_rollout_mse`` at C =
    ``val_context`` with ``val_iters`` test-time SEMTRUX iterations and seed ``val_seed``).
    """

    model: LTSGNS
    config: RunConfig
    info: dict
    path: Path

    def __iter__(self) -> Iterator[object]:
        return iter((self.model, self.config, self.info))

    def generate_data(self, out_dir: str | os.PathLike, workers: int = 1, progress: bool = False) -> Path:
        """Regenerate the data set the model was trained on into ``out_dir`` (all three splits)."""
        i = self.info
        generate_dataset(i["task"], out_dir, sizes=tuple(i["sizes"]), seed=i["data_seed"], workers=workers,
                         progress=progress)
        return Path(out_dir)

    def tasks(self, data_dir: str | os.PathLike, split: str = "test", context: str = "mesh",
              max_trajectories: int = 0) -> TaskSet:
        """The tasks of a split of ``data_dir`` in the model's dtype and anchors."""
        return load_tasks(data_dir, self.config, split, context=context, max_trajectories=max_trajectories)

    def validation_mse(self, data_dir: str | os.PathLike) -> float:
        """The validation rollout MSE as training measured it (``train.loop.validate``) on ``data_dir``."""
        cfg = self.config
        val = load_tasks(data_dir, cfg, "val", context="mesh", max_trajectories=cfg.data.max_val_trajectories)
        return validate(self.model, val, cfg, int(self.info["val_seed"]))


def pretrained(name: str = "plate", device: str = "cpu") -> Pretrained:
    """The model ``name`` shipped with the package (``ltsgns_pyro/pretrained/NAME/``), gradients off.

    No data is needed to build it: its graph spec is the task family's (:meth:`GraphSpec.for_task`).
    """
    path = PRETRAINED_DIR / name
    if not (path / "model.pt").is_file():
        known = sorted(p.name for p in PRETRAINED_DIR.glob("*") if (p / "model.pt").is_file())
        raise ValueError(f"pretrained: no model {name!r}; shipped: {known}")
    return pretrained_from(path, device)


def save_pretrained(
    run_dir: str | os.PathLike, data_dir: str | os.PathLike, out_dir: str | os.PathLike, data_seed: int,
    sizes: tuple[int, int, int], train_seed: int = 0, val_seed: int = 0,
) -> dict:
    """Write the best checkpoint of ``run_dir`` as a shipped model into ``out_dir`` (``model.pt``: parameters and
    config only, no optimiser state or guide table; ``info.json``: data seed, sizes, validation MSE)."""
    loaded = load_run(run_dir, data_dir, split="val")
    cfg = loaded.config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().clone() for k, v in loaded.model.state_dict().items()}
    tmp = out / "model.pt.tmp"
    torch.save({"model": state, "config": cfg.to_dict(), "step": loaded.step}, tmp)
    os.replace(tmp, out / "model.pt")
    shipped = pretrained_from(out)
    info = {
        "task": cfg.data.task, "sizes": list(sizes), "data_seed": int(data_seed), "train_seed": int(train_seed),
        "step": loaded.step, "val_context": cfg.train.val_context, "val_iters": cfg.train.val_iters,
        "val_seed": int(val_seed), "val_trajectories": cfg.data.max_val_trajectories,
    }
    shipped.info = info
    info["val_rollout_mse"] = shipped.validation_mse(data_dir)
    (out / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def pretrained_from(path: str | os.PathLike, device: str = "cpu") -> Pretrained:
    """A shipped-model folder anywhere (``model.pt``, optional ``info.json``), loaded like :func:`pretrained`."""
    path = Path(path)
    ck = torch.load(path / "model.pt", map_location=device, weights_only=True)
    cfg = config_from_dict(ck["config"], str(path / "model.pt"))
    info = json.loads((path / "info.json").read_text()) if (path / "info.json").is_file() else {}
    model = LTSGNS(GraphSpec.for_task(cfg.data.task), cfg.model).to(device=device, dtype=DTYPES[cfg.data.dtype])
    model.load_state_dict(ck["model"])
    for p in model.parameters():
        p.requires_grad_(False)
    return Pretrained(model, cfg, info, path)
