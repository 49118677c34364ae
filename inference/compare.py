r"""One call that compares inference methods on the same tasks: accuracy against cost (docs/spec.md §6).

.. code-block:: python

    rows = compare(model, model_args, methods=["SEMTRUX", "AutoMultivariateNormal", "NUTS"],
                   budgets=[10, 30, 100, 300], budget_kind="iterations", reference=problem,
                   out_dir="runs/compare")

Every method is trained once and evaluated whenever its cumulative budget crosses the next entry of
``budgets`` (iterations: SEMTRUX iterations / SVI steps; seconds: training wall time). Only training
time counts towards ``wall_s``; evaluation (drawing ``num_eval_samples`` per task, the ELBO) is excluded.
NUTS cannot be resumed: for each budget ``b`` it runs from scratch with ``b`` warm-up and ``b`` kept
samples (in "seconds" mode set ``method_options={"NUTS": {"budgets": [...]}}``, numbers of samples).

Methods: a SEMTRUX variant name (:data:`~inference.semtrux.VARIANTS`, e.g. "SEMTRUX",
"SEMTRUX_FIXED"), one of :data:`~inference.svi.SVI_GUIDES`, or "NUTS"; a label ``"NAME@tag"`` runs
``NAME`` with ``method_options["NAME@tag"]`` (e.g. two learning rates). Options:
SEMTRUX — any :class:`SemtruxConfig` field plus ``seed``; SVI — ``lr``,
``lr_decay``, ``clip_norm``, ``num_particles``, ``num_components``, ``seed``, ``guide_kwargs``
(see :class:`~inference.svi.SVIRunner`); NUTS — ``budgets``, ``num_chains``, ``seed``.

Reference: a :class:`~inference.toy_models.ToyProblem` (exact moments and sampler), a dict with
``mean``/``cov`` and optionally ``samples``, a tensor of reference samples ``[n, B, d]``, or ``"nuts"``
(``method_options["reference"]`` are passed to :func:`~inference.mcmc.nuts_posterior`), or None (no
posterior accuracy: the accuracy fields are NaN; e.g. tuning by an ``extra_metrics`` column).
``reference_tasks`` (indices into the task dimension) says that the reference describes only those
tasks (an expensive reference, such as a long NUTS run, on a few of them): accuracy is measured on
those columns of each method's samples, while every method still runs on all tasks.
Each row: method, budget, iterations, wall_s, num_evals (target evaluations: (sample, task) pairs at
which log p̃ and its gradient were computed), elbo (per task, NaN for NUTS), the
:func:`~inference.metrics.posterior_accuracy` fields and ``error`` (empty; for a method that raised, one
row with the exception and NaN metrics, unless ``record_failures=False``). With ``warmup=True`` every
method first runs two steps (NUTS: a 5-sample chain) on a throwaway instance, so the timed run does not
pay for one-off set-up. ``stop_when(row)`` ends a stepped method's run at the first row it accepts (e.g.
an accuracy threshold reached), so later budgets are not spent. Saved as ``compare.csv`` and ``compare.png``
(``accuracy_key`` against wall time, log-log) in ``out_dir``. ``extra_metrics(samples [n, B, d])``
adds columns (e.g. the mass of each mode of a bimodal posterior).
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor

from .guide import GMMGuide
from .mcmc import nuts_posterior
from .metrics import posterior_accuracy, sample_moments
from .semtrux import VARIANTS, SemtruxConfig
from .svi import SVI_GUIDES, SVIRunner
from .target import inspect_site

__all__ = ["ROW_FIELDS", "SemtruxRunner", "compare", "plot_rows", "time_to_threshold", "write_csv"]

ROW_FIELDS = (
    "method", "budget", "iterations", "wall_s", "num_evals", "elbo", "mean_err", "cov_err", "moment_err", "swd",
    "error",
)


class SemtruxRunner:
    """``GMMGuide`` on all tasks, one SEMTRUX iteration per ``step``."""

    def __init__(self, model: Callable[..., Any], args: tuple, kwargs: dict, site: str, variant: str,
                 options: dict) -> None:
        info = inspect_site(model, args, kwargs, site)
        names = {f.name for f in fields(SemtruxConfig)}
        overrides = {k: v for k, v in options.items() if k in names}
        config = SemtruxConfig.variant(variant, dim=info.dim, **overrides)
        self.guide = GMMGuide(model, info.num_tasks, site=site, config=config, seed=options.get("seed", 0))
        self.args, self.kwargs = args, kwargs
        self.iterations = 0
        self.num_evals = 0

    def step(self) -> None:
        self.num_evals += self.guide.update(*self.args, num_iters=1, **self.kwargs).num_evals
        self.iterations += 1

    def samples(self, n: int) -> Tensor:
        return self.guide.sample_latent(n, generator=torch.Generator().manual_seed(12345))

    def elbo(self, n: int = 64) -> float:
        from pyro.infer import Trace_ELBO

        info = self.guide.site_info(*self.args, **self.kwargs)
        with torch.no_grad():
            loss = Trace_ELBO(num_particles=n, vectorize_particles=True, max_plate_nesting=info.max_plate_nesting)
            return -loss.loss(self.guide.model, self.guide, *self.args, **self.kwargs) / info.num_tasks


def _reference(reference: Any, model: Callable[..., Any], args: tuple, kwargs: dict, site: str,
               options: dict, n: int) -> tuple[Tensor, Tensor, Tensor | None]:
    if isinstance(reference, str):
        if reference.lower() != "nuts":
            raise ValueError(f"reference must be samples, moments, a ToyProblem or 'nuts', got {reference!r}")
        samples = nuts_posterior(model, args, kwargs, site, **options).samples
        return (*sample_moments(samples), samples)
    if isinstance(reference, Tensor):
        return (*sample_moments(reference), reference.double())
    if isinstance(reference, dict):
        s = reference.get("samples")
        return reference["mean"].double(), reference["cov"].double(), None if s is None else s.double()
    if hasattr(reference, "mean") and hasattr(reference, "exact_samples"):
        return reference.mean, reference.cov, reference.exact_samples(n, seed=999)
    raise TypeError(f"unsupported reference of type {type(reference).__name__}")


_EXTRA: list[Callable[[Tensor], dict[str, float]] | None] = [None]


def _evaluate(samples: Tensor, ref: tuple[Tensor, Tensor, Tensor | None, Tensor | None] | None) -> dict[str, float]:
    if ref is None:
        out = {"mean_err": math.nan, "cov_err": math.nan, "moment_err": math.nan}
    else:
        mean, cov, ref_samples, tasks = ref
        out = posterior_accuracy(samples if tasks is None else samples[:, tasks], mean, cov, ref_samples)
    out.setdefault("swd", math.nan)
    if _EXTRA[0] is not None:
        out.update(_EXTRA[0](samples))
    return out


def compare(
    model: Callable[..., Any],
    model_args: tuple,
    model_kwargs: dict | None = None,
    methods: Sequence[str] = ("SEMTRUX", "AutoNormal", "AutoMultivariateNormal", "AutoIAFNormal", "GMMGradient"),
    budgets: Sequence[float] = (10, 30, 100),
    budget_kind: Literal["iterations", "seconds"] = "iterations",
    reference: Any = "nuts",
    site: str = "z",
    out_dir: str | Path | None = None,
    num_eval_samples: int = 1000,
    elbo_particles: int = 32,
    method_options: dict[str, dict] | None = None,
    accuracy_key: str = "moment_err",
    extra_metrics: Callable[[Tensor], dict[str, float]] | None = None,
    verbose: bool = False,
    warmup: bool = True,
    record_failures: bool = True,
    stop_when: Callable[[dict[str, Any]], bool] | None = None,
    reference_tasks: Sequence[int] | None = None,
) -> list[dict[str, Any]]:
    """Run every method with the budgets and return (and save) the table of rows; see the module docstring."""
    if budget_kind not in ("iterations", "seconds"):
        raise ValueError(f"budget_kind must be 'iterations' or 'seconds', got {budget_kind!r}")
    if not budgets or any(b <= 0 for b in budgets):
        raise ValueError(f"budgets must be a non-empty list of positive numbers, got {list(budgets)}")
    args, kwargs = tuple(model_args), dict(model_kwargs or {})
    opts = dict(method_options or {})
    ref = None
    if reference is not None:
        ref = _reference(reference, model, args, kwargs, site, opts.get("reference", {}), num_eval_samples)
        tasks = None if reference_tasks is None else torch.as_tensor(list(reference_tasks), dtype=torch.long)
        if tasks is not None and tasks.numel() != ref[0].shape[0]:
            raise ValueError(f"reference_tasks: {tasks.numel()} tasks given, the reference describes {ref[0].shape[0]}")
        ref = (*ref, tasks)
    budgets = sorted(budgets)
    rows: list[dict[str, Any]] = []
    _EXTRA[0] = extra_metrics
    for label in methods:  # a bad method name is an argument error, raised before anything runs
        name = label.split("@")[0]
        if not (name.upper() in VARIANTS or name in SVI_GUIDES or name.upper() == "NUTS"):
            raise ValueError(f"unknown method {name!r}: use a SEMTRUX variant {sorted(VARIANTS)}, "
                             f"one of {SVI_GUIDES} or 'NUTS'")
    for label in methods:
        name, options = label.split("@")[0], dict(opts.get(label, {}))
        try:
            if name.upper() == "NUTS":
                new_rows = _run_nuts(label, model, args, kwargs, site, budgets, budget_kind, options, ref, warmup)
            else:

                def make(name: str = name, options: dict = options) -> Any:
                    if name.upper() in VARIANTS:
                        return SemtruxRunner(model, args, kwargs, site, name, options)
                    return SVIRunner(model, args, kwargs, site, guide=name, **options)

                if warmup:  # first calls pay for lazy set-up (autograd graphs, allocator): not part of the timing
                    throwaway = make()
                    for _ in range(2):
                        throwaway.step()
                new_rows = _run_stepped(label, make(), budgets, budget_kind, ref, num_eval_samples, elbo_particles,
                                        stop_when)
        except Exception as err:  # noqa: BLE001 -- a failing method is a result (a failed row), not an abort
            if not record_failures:
                raise
            new_rows = [_failed_row(label, err)]
        rows += new_rows
        if verbose:
            for r in new_rows:
                if r.get("error"):
                    print(f"  {label:>26s} FAILED: {r['error']}", flush=True)
                else:
                    print(f"  {label:>26s} budget={r['budget']:<8g} wall={r['wall_s']:8.3f}s "
                          f"evals={r['num_evals']:<10d} {accuracy_key}={r[accuracy_key]:.4f}", flush=True)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_csv(rows, out / "compare.csv")
        plot_rows(rows, out / "compare.png", accuracy_key)
    return rows


def _failed_row(label: str, err: Exception) -> dict[str, Any]:
    nan = math.nan
    return {"method": label, "budget": nan, "iterations": 0, "wall_s": nan, "num_evals": 0, "elbo": nan,
            "mean_err": nan, "cov_err": nan, "moment_err": nan, "swd": nan,
            "error": f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"[:300]}


def _run_stepped(label: str, runner: Any, budgets: Sequence[float], kind: str, ref: tuple | None,
                 n_eval: int, elbo_particles: int,
                 stop_when: Callable[[dict[str, Any]], bool] | None = None) -> list[dict[str, Any]]:
    rows, wall = [], 0.0
    for b in budgets:
        while (runner.iterations < b) if kind == "iterations" else (wall < b):
            t0 = time.perf_counter()
            runner.step()
            wall += time.perf_counter() - t0
        acc = _evaluate(runner.samples(n_eval), ref)
        elbo = runner.elbo(elbo_particles) if elbo_particles > 0 else math.nan
        rows.append({"method": label, "budget": b, "iterations": runner.iterations, "wall_s": wall,
                     "num_evals": runner.num_evals, "elbo": float(elbo), **acc, "error": ""})
        if stop_when is not None and stop_when(rows[-1]):
            break
    return rows


def _run_nuts(label: str, model: Callable[..., Any], args: tuple, kwargs: dict, site: str,
              budgets: Sequence[float], kind: str, options: dict, ref: tuple | None,
              warmup: bool = True) -> list[dict[str, Any]]:
    sizes = options.pop("budgets", None)
    if sizes is None:
        if kind == "seconds":
            raise ValueError("NUTS in 'seconds' mode needs method_options={'NUTS': {'budgets': [num_samples...]}}")
        sizes = budgets
    rows = []
    if warmup:
        nuts_posterior(model, args, kwargs, site, num_samples=5, warmup_steps=5, **options)
    for b in sizes:
        res = nuts_posterior(model, args, kwargs, site, num_samples=int(b), **options)
        rows.append({"method": label, "budget": b, "iterations": int(b), "wall_s": res.wall_s,
                     "num_evals": res.num_evals, "elbo": math.nan, **_evaluate(res.samples, ref), "error": ""})
    return rows


def write_csv(rows: Sequence[dict[str, Any]], path: str | Path) -> None:
    """Write rows with the columns :data:`ROW_FIELDS` plus any extra metrics."""
    names = list(ROW_FIELDS) + [k for k in dict.fromkeys(k for r in rows for k in r) if k not in ROW_FIELDS]
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=names, restval="")
        writer.writeheader()
        writer.writerows(rows)


def plot_rows(rows: Sequence[dict[str, Any]], path: str | Path, accuracy_key: str = "moment_err",
              threshold: float | None = None, title: str | None = None) -> None:
    """Accuracy against training wall time, log-log, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.2, 4.8))
    labels = list(dict.fromkeys(r["method"] for r in rows))
    colors = plt.get_cmap("tab20")
    for i, label in enumerate(labels):
        pts = [(r["wall_s"], r[accuracy_key]) for r in rows if r["method"] == label
               and math.isfinite(r[accuracy_key]) and r["wall_s"] > 0]
        if pts:
            ax.plot(*zip(*pts, strict=True), marker="os^D"[i % 4], ms=3, color=colors(i % 20),
                    ls=("-", "--", ":")[(i // 20) % 3], label=label)
    if threshold is not None:
        ax.axhline(threshold, color="k", ls="--", lw=0.8, label=f"threshold {threshold:g}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training wall time [s]")
    ax.set_ylabel(accuracy_key + " (whitened, vs reference)")
    ax.set_title(title or "posterior accuracy against time")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def time_to_threshold(rows: Sequence[dict[str, Any]], threshold: float,
                      key: str = "moment_err") -> dict[str, tuple[float, int] | None]:
    """Per method, ``(wall_s, num_evals)`` of the first row with ``key <= threshold`` (None if never)."""
    out: dict[str, tuple[float, int] | None] = {}
    for label in dict.fromkeys(r["method"] for r in rows):
        hits = [r for r in rows if r["method"] == label and not r.get("error") and r[key] <= threshold]
        out[label] = (hits[0]["wall_s"], hits[0]["num_evals"]) if hits else None
    return out
