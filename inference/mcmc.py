r"""NUTS reference posterior for the latent site (``pyro.infer.MCMC``), docs/spec.md §6.

The gold standard on small budgets: run NUTS on the model as given (pass only a few tasks' arguments
to keep it cheap). The model's parameters are held fixed (``poutine.block(hide_types=["param"])``).
``num_evals`` counts potential-energy evaluations (model calls) times the number of tasks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pyro
import pyro.poutine as poutine
from pyro.infer import MCMC, NUTS
from torch import Tensor

from .target import inspect_site

__all__ = ["NUTSResult", "nuts_posterior"]


@dataclass
class NUTSResult:
    """``samples [n, B, d]`` (float64, chains concatenated), cost and wall time."""

    samples: Tensor
    num_evals: int
    wall_s: float


def nuts_posterior(
    model: Callable[..., Any],
    args: tuple = (),
    kwargs: dict | None = None,
    site: str = "z",
    num_samples: int = 500,
    warmup_steps: int | None = None,
    num_chains: int = 1,
    seed: int = 0,
    target_accept_prob: float = 0.8,
    max_tree_depth: int = 10,
) -> NUTSResult:
    """Sample the posterior of ``site`` with NUTS; ``warmup_steps`` defaults to ``num_samples``.

    Prefer ``num_chains=1`` (several chains make Pyro spawn worker processes).
    """
    kwargs = dict(kwargs or {})
    info = inspect_site(model, tuple(args), kwargs, site)
    blocked = poutine.block(model, hide_types=["param"])
    calls = [0]

    def counted(*a: Any, **k: Any) -> Any:
        calls[0] += 1
        return blocked(*a, **k)

    pyro.set_rng_seed(seed)
    kernel = NUTS(counted, target_accept_prob=target_accept_prob, max_tree_depth=max_tree_depth)
    mcmc = MCMC(
        kernel,
        num_samples=num_samples,
        warmup_steps=num_samples if warmup_steps is None else warmup_steps,
        num_chains=num_chains,
        disable_progbar=True,
    )
    t0 = time.perf_counter()
    mcmc.run(*args, **kwargs)
    wall = time.perf_counter() - t0
    z = mcmc.get_samples()[site].double().reshape(-1, info.num_tasks, info.dim)
    return NUTSResult(z, calls[0] * info.num_tasks, wall)
