"""Evaluate a trained run (``ltsgns evaluate``): rebuild the model from its checkpoint, build the predictors
(the method under test and the "nothing moves" reference), run :func:`ltsgns_pyro.evaluate.evaluate` and
write ``eval.csv``, ``eval.json`` and the figures.

Methods are looked up in :data:`METHODS` (name -> builder ``(model, tasks, cfg, args) -> Predictor``), so a
baseline adds one entry.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from ltsgns_pyro.evaluate import EvalResult, NothingMovesPredictor, Predictor, evaluate, write_results
from ltsgns_pyro.evaluate.figures import write_figures
from ltsgns_pyro.train.components import LTSGNS, TaskSet, build_model, load_tasks
from ltsgns_pyro.train.config import RunConfig
from ltsgns_pyro.train.loop import load_run, make_predictor


def _ltsgns(model: LTSGNS, tasks: TaskSet, cfg: RunConfig, seed: int) -> Predictor:
    return make_predictor(model, len(tasks), cfg, seed)


METHODS: dict[str, Callable[[LTSGNS, TaskSet, RunConfig, int], Predictor]] = {"ltsgns": _ltsgns}


def model_from_checkpoint(tasks: TaskSet, cfg: RunConfig, ck: dict[str, Any], device: str = "cpu") -> LTSGNS:
    """The trained model with the checkpoint's parameters (gradients off)."""
    model = build_model(tasks, cfg, device)
    model.load_state_dict(ck["model"])
    for p in model.parameters():
        p.requires_grad_(False)
    return model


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
    method: str = "ltsgns",
    seed: int = 0,
    device: str = "cpu",
) -> EvalResult:
    """Evaluate ``run_dir``'s best checkpoint on ``DIR/{task}_{split}.h5``; outputs in ``out_dir``."""
    if method not in METHODS:
        raise ValueError(f"--method: unknown method {method!r}; known: {sorted(METHODS)}")
    cfg, ck = load_run(run_dir)
    e = cfg.eval
    e = replace(
        e,
        contexts=tuple(contexts) if contexts is not None else e.contexts,
        iters=e.iters if iters is None else iters,
        samples=e.samples if samples is None else samples,
    )
    cfg = replace(cfg, eval=e)
    tasks = load_tasks(data_dir, cfg, split, context=context_type)
    model = model_from_checkpoint(tasks, cfg, ck, device)
    predictors = [METHODS[method](model, tasks, cfg, seed), NothingMovesPredictor()]
    n_batches = -(-len(tasks) // e.batch_size) * len(e.contexts) * len(predictors)
    with tqdm(total=n_batches, desc=f"evaluate {split}", disable=not progress) as bar:
        result = evaluate(predictors, tasks, e.contexts, samples=e.samples, batch_size=e.batch_size, seed=seed,
                          progress=bar)
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / f"eval_{split}_{context_type}"
    meta = {"run": str(run_dir), "data": str(data_dir), "split": split, "context_type": context_type,
            "iters": e.iters, "samples": e.samples, "checkpoint_step": ck["step"], "method": method}
    write_results(result, out, meta)
    write_figures(result, out, method=method)
    return result
