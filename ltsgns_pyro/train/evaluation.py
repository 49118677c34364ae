"""Evaluate a trained run (``ltsgns evaluate``): rebuild the model from its checkpoint, build the predictors
(the method under test and the "nothing moves" reference), run :func:`ltsgns_pyro.evaluate.evaluate` and
write ``eval.csv``, ``eval.json`` and the figures.

Methods are looked up in :data:`METHODS` (name -> builder ``(model, tasks, cfg, seed) -> Predictor``). A baseline
run (``RUN/checkpoint.pt``, ``ltsgns train --method mgn|mgn-m|mgn-mp``) goes through the same path: its
``model`` is the loaded :class:`~ltsgns_pyro.baselines.TrainResult`, its builder a
:class:`~ltsgns_pyro.evaluate.BaselineTaskPredictor`, and its ``cfg`` a :class:`RunConfig` with the baseline's
task and the default eval section (context sizes only choose the test batches; the baselines ignore the context).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ltsgns_pyro.baselines import TrainResult as BaselineTrainResult
from ltsgns_pyro.baselines import load_baseline
from ltsgns_pyro.baselines.train import CHECKPOINT_NAME
from ltsgns_pyro.evaluate import (
    BaselineTaskPredictor,
    EvalResult,
    LTSGNSPredictor,
    NothingMovesPredictor,
    Predictor,
    evaluate,
    write_results,
)
from ltsgns_pyro.evaluate.figures import write_figures
from ltsgns_pyro.nn import dense, fused
from ltsgns_pyro.train.baseline_run import is_baseline_run
from ltsgns_pyro.train.components import LTSGNS, TaskSet, build_model, load_tasks
from ltsgns_pyro.train.config import DataConfig, RunConfig
from ltsgns_pyro.train.loop import load_run, make_predictor


def _ltsgns(model: LTSGNS, tasks: TaskSet, cfg: RunConfig, seed: int, guide_state: dict | None = None) -> Predictor:
    return make_predictor(model, len(tasks), cfg, seed, guide_state=guide_state)


def _baseline(trained: BaselineTrainResult, tasks: TaskSet, cfg: RunConfig, seed: int) -> Predictor:
    return BaselineTaskPredictor(trained, tasks, device=next(trained.model.parameters()).device)


METHODS: dict[str, Callable[[Any, TaskSet, RunConfig, int], Predictor]] = {
    "ltsgns": _ltsgns, "mgn": _baseline, "mgn-m": _baseline, "mgn-mp": _baseline,
}


def model_from_checkpoint(tasks: TaskSet, cfg: RunConfig, ck: dict[str, Any], device: str = "cpu") -> LTSGNS:
    """The trained model with the checkpoint's parameters (gradients off)."""
    model = build_model(tasks, cfg, device)
    model.load_state_dict(ck["model"])
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def _dtype_and_device(model: object) -> str:
    """``"torch.float32 on cpu"`` for the module (or a trained baseline's ``.model``) the evaluation ran."""
    module = model if isinstance(model, torch.nn.Module) else getattr(model, "model", None)
    p = next(module.parameters(), None) if isinstance(module, torch.nn.Module) else None
    return "unknown" if p is None else f"{p.dtype} on {p.device}"


def evaluate_run(
    run_dir: str | os.PathLike,
    data_dir: str | os.PathLike,
    split: str = "test",
    contexts: Sequence[int] | None = None,
    context_type: str = "mesh",
    iters: int | None = None,
    samples: int | None = None,
    out_dir: str | os.PathLike | None = None,
    progress: bool = True,
    method: str | None = None,
    seed: int = 0,
    device: str = "cpu",
    prediction_dtype: str = "float32",
    start: str | None = None,
    stop_rule: str | None = None,
) -> EvalResult:
    """Evaluate ``run_dir``'s best checkpoint (a baseline run: its ``checkpoint.pt``) on ``DIR/{task}_{split}.h5``;
    outputs in ``out_dir``. ``method`` defaults to the run's (``ltsgns`` or the baseline's); another is refused.
    ``start`` / ``stop_rule`` override the config's test-time start and stopping rule (LTS-GNS only)."""
    if method is not None and method not in METHODS:
        raise ValueError(f"--method: unknown method {method!r}; known: {sorted(METHODS)}")
    if prediction_dtype not in LTSGNSPredictor.PREDICTION_DTYPES:
        raise ValueError(f"--prediction-dtype: expected one of {LTSGNSPredictor.PREDICTION_DTYPES}, got "
                         f"{prediction_dtype!r}")
    if is_baseline_run(run_dir):
        trained = load_baseline(run_dir, device=device)
        if method is not None and method != trained.config.method:
            raise ValueError(f"--method {method}: {run_dir} is a {trained.config.method!r} run")
        method = trained.config.method
        if prediction_dtype != "float32":  # before loading any data
            raise ValueError(f"--prediction-dtype {prediction_dtype}: only for LTS-GNS runs, not {method!r}")
        cfg = RunConfig(data=DataConfig(task=trained.config.task))
        model, step = trained, trained.step
    else:
        if method is not None and method != "ltsgns":
            raise ValueError(f"--method {method}: {run_dir} is an LTS-GNS run (no {CHECKPOINT_NAME})")
        method = "ltsgns"
        cfg, ck = load_run(run_dir)
        model, step = None, ck["step"]
    e = cfg.eval
    e = replace(
        e,
        contexts=tuple(contexts) if contexts is not None else e.contexts,
        iters=e.iters if iters is None else iters,
        samples=e.samples if samples is None else samples,
        start=e.start if start is None else start,
        stop_rule=e.stop_rule if stop_rule is None else stop_rule,
    )
    cfg = replace(cfg, eval=e)
    tasks = load_tasks(data_dir, cfg, split, context=context_type)
    if model is None:
        model = model_from_checkpoint(tasks, cfg, ck, device)
    first = (_ltsgns(model, tasks, cfg, seed, guide_state=ck.get("guide")) if method == "ltsgns"
             else METHODS[method](model, tasks, cfg, seed))
    predictors = [first, NothingMovesPredictor()]
    if isinstance(predictors[0], LTSGNSPredictor):
        predictors[0].prediction_dtype = prediction_dtype
    n_batches = -(-len(tasks) // e.batch_size) * len(e.contexts) * len(predictors)
    with tqdm(total=n_batches, desc=f"evaluate {split}", disable=not progress) as bar:
        result = evaluate(predictors, tasks, e.contexts, samples=e.samples, batch_size=e.batch_size, seed=seed,
                          progress=bar)
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / f"eval_{split}_{context_type}"
    meta = {"run": str(run_dir), "data": str(data_dir), "split": split, "context_type": context_type,
            "iters": e.iters, "samples": e.samples, "checkpoint_step": step, "method": method,
            "start": e.start, "stop_rule": e.stop_rule,
            "prediction_dtype": prediction_dtype,
            "kernels": {"linear": dense.effective_linear_backend(), "fused": fused.effective_fused_backend(),
                        "applies_to": "float32 CPU layers; other dtypes and devices use torch's own",
                        "model": _dtype_and_device(model)}}
    write_results(result, out, meta)
    write_figures(result, out, method=method)
    return result
