r"""``GMMGuide``: a per-task Gaussian-mixture guide for one latent site, updated by SEMTRUX (docs/spec.md §6).

For a Pyro model whose latent site (default ``"z"``) is a vector per task,

.. code-block:: python

    with pyro.plate("tasks", size=N, subsample=task_ids):          # dim -1; B = len(task_ids) of N tasks
        z = pyro.sample("z", dist.Normal(0, 1).expand([d]).to_event(1))
        ...likelihood sites (obs=...) and/or pyro.factor...

the guide holds one mixture per task (a table of ``num_tasks = N`` rows),

.. math::

    q_b(z) = \sum_{k=1}^{K} w_{bk}\,\mathcal N(z;\ \mu_{bk},\ L_{bk}L_{bk}^\top),

and samples the site from ``MixtureSameFamily(Categorical, MultivariateNormal)``, whose ``log_prob`` is
the mixture :math:`\log q`, so it is a proper guide for ``Predictive``, ``Importance``, ``Trace_ELBO``,
``TraceGraph_ELBO`` and ``RenyiELBO``. ``TraceMeanField_ELBO`` needs a fully reparameterised guide and
refuses a mixture (Pyro raises ``NotImplementedError``); use ``Trace_ELBO`` for the ELBO value.

**Following the model's plate.** Calling the guide runs the model up to the site (see
:func:`~inference.target.read_task_plate`) and opens the same plate with the same subsample, so it samples
exactly the rows ``task_ids`` of the model's batch and Pyro scales model and guide alike by ``N / B``. A
model plate that draws its own subsample (``subsample_size=``) is opened with ``subsample_size`` in the guide
and Pyro replays the guide's draw into the model. A plate whose ``size`` is not the table's ``num_tasks``
raises a ``ValueError`` saying which sizes disagree. :meth:`update` reads the rows the same way when it is
given the model's arguments; the fast path ``update(target=fn, task_ids=ids)`` takes them explicitly.
It has no learnable parameters: :meth:`GMMGuide.update` runs SEMTRUX iterations (natural-gradient trust-region
steps), evaluating :math:`\log\tilde p(z) = \log p(x\mid z)+\log p(z)` for ``S = K·N_c`` samples per task
in **one** vectorised model call per iteration (see :class:`~inference.target.PyroModelTarget`), or
through any callable ``target(z [S, B, d]) -> log p̃ [S, B]`` (a model's fast path).

Example::

    guide = GMMGuide(model, num_tasks=N)
    guide.update(A, y, ids, num_iters=100)            # the batch's rows, read from the model's plate
    z = Predictive(model, guide=guide, num_samples=500)(A, y, ids)["z"]
    guide.update(num_iters=1, target=fast_logp, task_ids=ids)   # fast path, explicit rows

The mixture algebra runs in float64; samples are cast to the model's dtype.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import pyro
import pyro.distributions as dist
import torch
from pyro.nn import PyroModule
from torch import Tensor

from .gmm import GMM, GMMTable, log_prob, mixture_moments, sample
from .rng import task_normal
from .semtrux import IterationInfo, SampleBuffer, SampleHistory, SemtruxConfig, SemtruxState, run_semtrux
from .semtrux.stopping import StoppingRule
from .target import (
    CallableTarget,
    PyroModelTarget,
    SiteInfo,
    TargetDensity,
    TaskPlate,
    inspect_site,
    read_task_plate,
)

__all__ = ["GMMGuide", "UpdateResult"]

INIT_STREAM = 0


@dataclass
class UpdateResult:
    """What :meth:`GMMGuide.update` did: per-iteration diagnostics and the number of target evaluations."""

    infos: list[IterationInfo]
    num_evals: int

    @property
    def num_iters(self) -> int:
        """Iterations run (fewer than asked when a stopping rule ended the call)."""
        return len(self.infos)

    @property
    def accept_rate(self) -> float:
        """Fraction of (iteration, task, component) updates that passed the trust region."""
        if not self.infos:
            return float("nan")
        return float(torch.stack([i.accepted for i in self.infos]).double().mean())

    @property
    def num_nonfinite(self) -> Tensor | None:
        """Per task ``[B]``: fresh samples over all iterations whose target value or gradient was not finite."""
        counts = [i.num_nonfinite for i in self.infos if i.num_nonfinite is not None]
        return torch.stack(counts).sum(0) if counts else None


class GMMGuide(PyroModule):
    """Per-task full-covariance GMM guide for the site ``site`` of ``model``, updated by SEMTRUX.

    Args:
        model: the Pyro model (its signature is the guide's signature).
        num_tasks: rows of the mixture table (all tasks the guide will ever see, e.g. tens of thousands).
        site: name of the latent vector site inside the task plate.
        config: :class:`SemtruxConfig` (``num_components`` K and ``dim`` d are taken from it).
        seed: seed of the per-task random streams (initialisation and SEMTRUX samples).
        sample_dim: plate dim used for the S samples per task during updates (the task plate is -1).
        init_mean_std: initial means ~ N(0, init_mean_std² I) (docs/spec.md: 1, the standard-normal prior).
        init_cov_scale: initial covariances init_cov_scale · I (docs/spec.md: 1).
    """

    def __init__(
        self,
        model: Callable[..., Any],
        num_tasks: int,
        site: str = "z",
        config: SemtruxConfig | None = None,
        seed: int = 0,
        sample_dim: int = -2,
        init_mean_std: float = 1.0,
        init_cov_scale: float = 1.0,
    ) -> None:
        super().__init__(name=f"GMMGuide.{site}")
        self.config = config if config is not None else SemtruxConfig()
        object.__setattr__(self, "_model", model)  # not a submodule: its parameters stay out of state_dict
        self.site = site
        self.sample_dim = sample_dim
        self.init_mean_std = float(init_mean_std)
        self.init_cov_scale = float(init_cov_scale)
        self._table = GMMTable(num_tasks, self.config.num_components, self.config.dim)
        for name in GMMTable.FIELDS:
            self.register_buffer(name, getattr(self._table, name))
        self.register_buffer("seed", torch.tensor(int(seed), dtype=torch.long))
        if self.config.reuse_iterations > 0:  # the per-row sample-reuse buffer (SampleHistory), only when used
            S = self.config.num_components * self.config.samples_per_component
            empty = SampleHistory.empty(num_tasks, self.config.reuse_iterations, self.config.num_components, S,
                                        self.config.dim)
            for name in SampleHistory.FIELDS:
                self.register_buffer("history_" + name, getattr(empty, name))
        self._info: SiteInfo | None = None
        self._info_key: tuple | None = None
        self.reset_from_prior()

    # ------------------------------------------------------------------ table access
    @property
    def model(self) -> Callable[..., Any]:
        return self._model

    @property
    def num_tasks(self) -> int:
        return self._table.num_tasks

    def _ids(self, task_ids: Tensor | None) -> Tensor:
        if task_ids is None:
            return torch.arange(self.num_tasks)
        return self._table.check_ids(task_ids.cpu())

    def gmm(self, task_ids: Tensor | None = None) -> GMM:
        """A copy of the mixtures of ``task_ids`` (default: all tasks)."""
        return self._table.gather(self._ids(task_ids))

    def _sync_table(self) -> None:
        # load_state_dict copies in place, but keep the table bound to the buffers whatever happens
        for name in GMMTable.FIELDS:
            setattr(self._table, name, getattr(self, name))

    def reset_from_prior(self, task_ids: Tensor | None = None) -> None:
        """Fresh mixtures: means ~ N(0, I) (seeded per task), covariances I, uniform weights, ε reset."""
        self._sync_table()
        ids = torch.arange(self.num_tasks) if task_ids is None else self._table.check_ids(task_ids)
        K, d = self.config.num_components, self.config.dim
        zeros = torch.zeros_like(ids)
        means = self.init_mean_std * task_normal(int(self.seed), ids, zeros, INIT_STREAM, (K, d))
        chol = math.sqrt(self.init_cov_scale) * torch.eye(d, dtype=torch.float64).expand(len(ids), K, d, d)
        self._table.scatter(ids, GMM(torch.full((len(ids), K), -math.log(K), dtype=torch.float64), means, chol))
        self._reset_state(ids)

    def _reset_state(self, ids: Tensor) -> None:
        self.stepsize[ids] = self.config.initial_stepsize
        self.last_reward[ids] = float("nan")
        self.step[ids] = 0
        self.clear_sample_history(ids)

    def set_mixtures(
        self,
        log_weights: Tensor | None = None,
        means: Tensor | None = None,
        covariances: Tensor | None = None,
        *,
        chol: Tensor | None = None,
        gmm: GMM | None = None,
        task_ids: Tensor | None = None,
        reset_state: bool = True,
    ) -> None:
        """Start the rows ``task_ids`` (default: all) from given mixtures.

        Give either ``gmm`` (a :class:`GMM` batch) or ``means [B, K, d]`` with ``covariances [B, K, d, d]``
        or their Cholesky factors ``chol``, and optionally ``log_weights [B, K]`` (normalised here; default
        uniform). A leading batch dim of 1 is broadcast to all rows. ``reset_state`` resets ε, the previous
        rewards, the iteration counter and the sample-reuse buffer of those rows as for a fresh guide.

        Raises:
            ValueError: a shape does not match ``[B, K, d]`` of the guide, a covariance is not positive
                definite, a weight is negative/not finite, or both or neither of ``covariances``/``chol``.
        """
        self._sync_table()
        ids = torch.arange(self.num_tasks) if task_ids is None else self._table.check_ids(task_ids)
        B, K, d = len(ids), self.config.num_components, self.config.dim
        if gmm is not None:
            if means is not None or covariances is not None or chol is not None or log_weights is not None:
                raise ValueError("set_mixtures: give either gmm or log_weights/means/covariances (or chol), not both")
            log_weights, means, chol = gmm.log_weights, gmm.means, gmm.chol
        if means is None or (covariances is None) == (chol is None):
            raise ValueError("set_mixtures needs means and exactly one of covariances or chol")
        means = torch.as_tensor(means, dtype=torch.float64)
        if means.dim() != 3 or means.shape[1:] != (K, d) or means.shape[0] not in (1, B):
            raise ValueError(f"means must have shape [B={B}, K={K}, d={d}] (or [1, K, d]), got {list(means.shape)}")
        means = means.expand(B, K, d)
        square = covariances if covariances is not None else chol
        square = torch.as_tensor(square, dtype=torch.float64)
        name = "covariances" if covariances is not None else "chol"
        if square.dim() != 4 or square.shape[1:] != (K, d, d) or square.shape[0] not in (1, B):
            raise ValueError(f"{name} must have shape [B={B}, K={K}, d={d}, d={d}], got {list(square.shape)}")
        square = square.expand(B, K, d, d)
        if covariances is not None:
            L, info = torch.linalg.cholesky_ex(0.5 * (square + square.transpose(-1, -2)))
            if bool((info != 0).any()):
                raise ValueError("set_mixtures: covariances must be symmetric positive definite")
        else:
            L = torch.tril(square)
            if not bool((L.diagonal(dim1=-2, dim2=-1) > 0).all()):
                raise ValueError("set_mixtures: chol must be lower triangular with a positive diagonal")
        if log_weights is None:
            log_w = torch.full((B, K), -math.log(K), dtype=torch.float64)
        else:
            log_w = torch.as_tensor(log_weights, dtype=torch.float64)
            if log_w.dim() != 2 or log_w.shape[1] != K or log_w.shape[0] not in (1, B):
                raise ValueError(f"log_weights must have shape [B={B}, K={K}], got {list(log_w.shape)}")
            if torch.isnan(log_w).any() or torch.isposinf(log_w).any():
                raise ValueError("set_mixtures: log_weights must not be NaN or +inf")
            log_w = torch.log_softmax(log_w.expand(B, K), dim=-1)
        if not (torch.isfinite(means).all() and torch.isfinite(L).all()):
            raise ValueError("set_mixtures: means and covariances must be finite")
        self._table.scatter(ids, GMM(log_w, means, L))
        if reset_state:
            self._reset_state(ids)

    def clear_sample_history(self, task_ids: Tensor | None = None) -> None:
        """Forget the buffered samples of the rows ``task_ids`` (default: all), e.g. after the target changed
        (θ trained): with ``reuse_iterations > 0`` the buffer otherwise carries over between ``update`` calls."""
        if self.config.reuse_iterations == 0:
            return
        ids = torch.arange(self.num_tasks) if task_ids is None else self._table.check_ids(task_ids)
        self.history_count[ids] = 0

    # ------------------------------------------------------------------ the Pyro guide
    def site_info(self, *args: Any, **kwargs: Any) -> SiteInfo:
        """The site's :class:`SiteInfo` for these arguments, validated against the config.

        The full prototype trace (site dimension, plate nesting) is cached per plate and dtype; the dtype and
        the batch's sizes come from the cheap run of the model up to the site (:meth:`task_plate`) on every
        call, so ``model.double()`` or a batch of another size is seen.
        """
        return self._site_info(read_task_plate(self.model, args, kwargs, self.site), args, kwargs)

    def _site_info(self, plate: TaskPlate, args: tuple, kwargs: dict) -> SiteInfo:
        key = (plate.name, plate.dim, plate.dtype)
        if self._info is None or self._info_key != key:
            info = inspect_site(self.model, args, kwargs, self.site)
            if info.dim != self.config.dim:
                raise ValueError(
                    f"site {self.site!r} has dimension {info.dim} but the guide was built for dim="
                    f"{self.config.dim} (set SemtruxConfig(dim={info.dim}))"
                )
            self._info, self._info_key = info, key
        return replace(self._info, num_tasks=plate.subsample_size, full_size=plate.full_size)

    def distribution(self, task_ids: Tensor | None = None, dtype: torch.dtype = torch.float64) -> dist.Distribution:
        """The mixture as a Pyro distribution with ``batch_shape [B]``, ``event_shape [d]``."""
        g = self.gmm(task_ids)
        return dist.MixtureSameFamily(
            dist.Categorical(logits=g.log_weights.to(dtype)),
            dist.MultivariateNormal(g.means.to(dtype), scale_tril=g.chol.to(dtype)),
        )

    def task_plate(self, *args: Any, **kwargs: Any) -> TaskPlate:
        """The model's task plate for these arguments, checked against the table (see the module docstring)."""
        plate = read_task_plate(self.model, args, kwargs, self.site)
        if plate.full_size != self.num_tasks:
            raise ValueError(
                f"the model's plate {plate.name!r} has size {plate.full_size} but this GMMGuide's table has "
                f"{self.num_tasks} rows: build the guide with num_tasks={plate.full_size}, or give the model's plate "
                f"size={self.num_tasks} and the batch's rows as subsample= (pyro.plate(name, size=N, subsample=ids))"
            )
        return plate

    def forward(self, *args: Any, **kwargs: Any) -> Tensor:
        """Sample the site inside the model's task plate, for the rows the plate subsamples."""
        plate = self.task_plate(*args, **kwargs)
        info = self._site_info(plate, args, kwargs)
        if plate.drawn:  # the model draws its subsample: draw it here, Pyro replays it into the model
            with pyro.plate(plate.name, plate.full_size, subsample_size=plate.subsample_size, dim=plate.dim) as ids:
                return pyro.sample(self.site, self.distribution(ids, info.dtype))
        with pyro.plate(plate.name, plate.full_size, subsample=plate.indices, dim=plate.dim):
            return pyro.sample(self.site, self.distribution(plate.indices, info.dtype))

    # ------------------------------------------------------------------ SEMTRUX
    def update(
        self,
        *args: Any,
        num_iters: int = 1,
        task_ids: Tensor | None = None,
        target: TargetDensity | Callable[[Tensor], Tensor] | None = None,
        stopping: StoppingRule | None = None,
        **kwargs: Any,
    ) -> UpdateResult:
        """Run ``num_iters`` SEMTRUX iterations (at most, with a stopping rule) on the rows ``task_ids`` and
        write them back.

        Args:
            *args, **kwargs: the model's arguments for this batch (ignored when ``target`` is given).
            num_iters: SEMTRUX iterations (reference: 1 per θ step in meta-training, 100–200 at test time).
            task_ids: ``LongTensor [B]`` rows of the table, in the order of the model's task plate (default:
                the model's plate subsample when the model is given, all rows with ``target``).
            target: instead of the model, a :class:`TargetDensity` or ``fn(z [S, B, d]) -> log p̃ [S, B]``.
            stopping: a :class:`~inference.semtrux.stopping.StoppingRule` ending the call early (default:
                ``config.stop_rule``; "none" runs all ``num_iters``); ``len(result.infos)`` iterations ran.

        With ``reuse_iterations > 0`` the samples of the last iterations are kept per task row in the
        guide's state (and ``state_dict``), so ``update(num_iters=1)`` in a loop equals one
        ``update(num_iters=n)`` call; call :meth:`clear_sample_history` when the target changed.
        Non-finite target values follow ``config.nonfinite`` (counts per task in ``UpdateResult.infos``); the
        memory of forbidden samples of ``"penalize"`` (``config.penalty_memory``) lives within one call, so on a
        target with forbidden regions a loop of short calls differs from one long call.
        """
        self._sync_table()
        if target is None:
            plate = self.task_plate(*args, **kwargs) if task_ids is None else None
            info = self.site_info(*args, **kwargs) if plate is None else self._site_info(plate, args, kwargs)
            if task_ids is None:
                if plate.drawn:
                    raise ValueError(
                        f"update: the model's plate {plate.name!r} draws a new subsample on every call; give it the "
                        "batch's rows (subsample=ids) or pass task_ids"
                    )
                task_ids = plate.indices
            target = self._pyro_target(args, kwargs, info)
        elif not isinstance(target, TargetDensity):
            if not callable(target):
                raise TypeError(f"target must be a TargetDensity or a callable, got {type(target).__name__}")
            target = CallableTarget(target)
        ids = self._ids(task_ids)
        evals0 = target.num_evals
        gmm = self._table.gather(ids)
        state = SemtruxState(self.stepsize[ids].clone(), self.last_reward[ids].clone(), self.step[ids].clone())
        reuse = self.config.reuse_iterations
        history = None
        if reuse > 0:
            history = SampleHistory(*(getattr(self, "history_" + n)[ids].clone() for n in SampleHistory.FIELDS))
        buffer = SampleBuffer(reuse, history)
        gmm, state, infos = run_semtrux(gmm, state, target, self.config, num_iters, int(self.seed), ids, buffer,
                                        stopping)
        if reuse > 0 and buffer.history is not None:
            for n in SampleHistory.FIELDS:
                getattr(self, "history_" + n)[ids] = getattr(buffer.history, n)
        self._table.scatter(ids, gmm)
        self.stepsize[ids] = state.stepsize
        self.last_reward[ids] = state.last_reward
        self.step[ids] = state.step
        return UpdateResult(infos, target.num_evals - evals0)

    def update_from_starts(
        self,
        candidates: list[GMM],
        target: TargetDensity | Callable[[Tensor], Tensor],
        task_ids: Tensor,
        num_iters: int,
        probe_iters: int = 10,
        stopping: StoppingRule | None = None,
    ) -> tuple[UpdateResult, Tensor]:
        """Fresh SEMTRUX runs of the rows ``task_ids`` from the best of several starts, written back.

        ``candidates``: mixtures ``[B, K, d]`` to start from, the fall-back first (e.g. ``self.gmm(ids)``
        after :meth:`reset_from_prior`, then a library start, :mod:`inference.warm_start`); each task runs
        them side by side for ``probe_iters`` iterations and continues the one with the highest ELBO
        estimate (:func:`~inference.warm_start.run_from_starts`). The rows' SEMTRUX state starts fresh and
        their sample-reuse buffer is cleared. Returns the result (diagnostics of the chosen runs) and the
        choice ``[B]`` (index into ``candidates``).
        """
        from .warm_start import run_from_starts  # warm_start builds on this module's SEMTRUX pieces

        self._sync_table()
        if not isinstance(target, TargetDensity):
            target = CallableTarget(target)
        ids = self._ids(task_ids)
        evals0 = target.num_evals
        gmm, state, infos, choice = run_from_starts(candidates, target, self.config, num_iters, int(self.seed), ids,
                                                    probe_iters, stopping=stopping)
        self.clear_sample_history(ids)
        self._table.scatter(ids, gmm)
        self.stepsize[ids] = state.stepsize
        self.last_reward[ids] = state.last_reward
        self.step[ids] = state.step
        return UpdateResult(infos, target.num_evals - evals0), choice

    def _pyro_target(self, args: tuple, kwargs: dict, info: SiteInfo) -> PyroModelTarget:
        """The model-path target for these arguments; the previous call's is reused when the arguments are the
        same objects (its argument validation ran once already, see :meth:`PyroModelTarget.log_density`)."""
        last: PyroModelTarget | None = getattr(self, "_last_target", None)
        same = (last is not None and last.info == info and len(last.args) == len(args)
                and all(a is b for a, b in zip(last.args, args, strict=True)) and last.kwargs.keys() == kwargs.keys()
                and all(last.kwargs[k] is v for k, v in kwargs.items()))
        if not same:
            last = PyroModelTarget(self.model, args, kwargs, self.site, self.sample_dim, info)
            object.__setattr__(self, "_last_target", last)  # a cache, not a module attribute or state
        return last  # type: ignore[return-value]

    # ------------------------------------------------------------------ conveniences
    def sample_latent(
        self, num_samples: int, task_ids: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """Ancestral samples ``[n, B, d]`` (float64) from the mixtures, outside Pyro."""
        return sample(self.gmm(task_ids), num_samples, generator)[0]

    def log_q(self, z: Tensor, task_ids: Tensor | None = None) -> Tensor:
        """Mixture log-density ``z [..., B, d] -> [..., B]`` (float64)."""
        return log_prob(self.gmm(task_ids), z.double())

    def moments(self, task_ids: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Mixture mean ``[B, d]`` and covariance ``[B, d, d]``."""
        return mixture_moments(self.gmm(task_ids))

    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self._sync_table()
        return out
