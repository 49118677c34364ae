r"""Unnormalised target densities :math:`\log\tilde p(z)` for S samples per task, with gradients.

SEMTRUX needs, for points ``z [S, B, d]``, the per-sample-per-task values
:math:`\log\tilde p(z_{sb}) = \log p(x_b \mid z_{sb}) + \log p(z_{sb})` and :math:`\nabla_z\log\tilde p`.
Three sources are supported:

* :class:`CallableTarget` wraps ``fn(z [S, B, d]) -> log p̃ [S, B]`` (a model's fast path that, for
  example, reuses an encoder output across calls); the gradient comes from autograd.
* :class:`GradientTarget` wraps ``fn(z) -> (log p̃, ∇ log p̃)`` for a model that offers a vectorised
  log-density with a closed-form gradient (the toy problems' ``ToyProblem.target()``): no trace, no autograd.
* :class:`PyroModelTarget` evaluates a Pyro model through effect handlers: the latent site is
  conditioned on ``z`` inside an outer ``pyro.plate`` of size S at ``sample_dim`` (default -2; the model's
  task plate must be at dim -1), the model runs **once** vectorised over all S samples, and the trace's
  log-probabilities are reduced to ``[S, B]``.

Reduction of site log-probabilities (:func:`reduce_to_samples_tasks`): a site's ``log_prob`` (already
scaled and masked by Pyro; the task plate's own subsample factor ``N / B`` is divided out again, since
:math:`\log\tilde p` is per task) is broadcast to have the sample dim and the task dim, every other dim (nested
plates, or ``to_event`` leftovers) is summed, and the result is broadcast to ``[S, B]``. Consequently a
site inside the task plate that does not depend on ``z`` (shape ``[B]``) counts once per sample and task;
a global site outside the task plate (shape ``[]`` or ``[S, 1]``) is added to **every** task. Such
constants do not change :math:`\nabla_z` and cancel in the per-task weight softmax, so SEMTRUX is
unaffected; they do shift the reported per-task ELBO. Latent sites other than the target site are drawn
from their priors by the trace and are *excluded* from :math:`\log\tilde p` (they are not part of the
density over ``z``); observed sites, ``pyro.factor`` sites and ``pyro.deterministic`` sites are included.

Gradients are taken with ``torch.autograd.grad(log_p.sum(), z)`` only: no model parameter accumulates
``.grad``. ``z`` is cast to the model's dtype at the boundary; results are returned in float64.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import pyro
import pyro.poutine as poutine
import torch
from pyro.poutine.messenger import Messenger
from pyro.poutine.runtime import _PYRO_STACK
from pyro.poutine.subsample_messenger import SubsampleMessenger
from pyro.poutine.util import is_validation_enabled, site_is_subsample
from torch import Tensor

__all__ = [
    "CallableTarget",
    "GradientTarget",
    "PyroModelTarget",
    "SiteInfo",
    "TargetDensity",
    "TaskPlate",
    "inspect_site",
    "read_task_plate",
    "reduce_to_samples_tasks",
]


@runtime_checkable
class TargetDensity(Protocol):
    """Anything that maps ``z [S, B, d]`` (float64) to ``(log p̃ [S, B], ∇ log p̃ [S, B, d])`` (float64)."""

    num_evals: int

    def log_density_and_grad(self, z: Tensor) -> tuple[Tensor, Tensor]: ...


@dataclass(frozen=True)
class SiteInfo:
    """What a prototype trace says about the latent site: task plate, sizes and dtype.

    ``num_tasks`` is the number of tasks in the traced batch (the plate's subsample size); ``full_size`` the
    plate's full size (all tasks, the rows a guide's table needs), equal to ``num_tasks`` without subsampling.
    """

    site: str
    plate_name: str
    plate_dim: int
    num_tasks: int
    dim: int
    dtype: torch.dtype
    max_plate_nesting: int
    full_size: int | None = None


def inspect_site(model: Callable[..., Any], args: tuple, kwargs: dict, site: str) -> SiteInfo:
    """Run the model once (blocked, no gradient) and check that ``site`` is a vector per task.

    Raises:
        KeyError: the model has no sample site called ``site``.
        ValueError: the site is observed, is not ``event_shape [d]`` with ``batch_shape [B]``, or is not
            inside a plate at dim -1.
    """
    with torch.no_grad(), poutine.block():
        tr = poutine.trace(model).get_trace(*args, **kwargs)
    samples = [n for n, s in tr.nodes.items() if s["type"] == "sample"]
    if site not in tr.nodes or tr.nodes[site]["type"] != "sample":
        raise KeyError(f"the model has no sample site named {site!r}; its sample sites are {samples}")
    node = tr.nodes[site]
    if node["is_observed"]:
        raise ValueError(f"site {site!r} is observed in the model; the guide needs a latent site")
    fn = node["fn"]
    event, batch = tuple(fn.event_shape), tuple(fn.batch_shape)
    plates = [f for f in node["cond_indep_stack"] if f.vectorized and f.dim == -1]
    if not plates:
        raise ValueError(f"site {site!r} must lie inside a task plate at dim -1 (pyro.plate(..., dim=-1))")
    if len(event) != 1 or len(batch) != 1:
        raise ValueError(
            f"site {site!r} must be a vector per task: event_shape [d] under a task plate with batch_shape "
            f"[B] (e.g. Normal(0, 1).expand([d]).to_event(1) inside pyro.plate('tasks', B)); got "
            f"event_shape {list(event)}, batch_shape {list(batch)}"
        )
    plate = plates[0]
    if plate.size != batch[0]:
        raise ValueError(f"site {site!r} has batch size {batch[0]} but its plate {plate.name!r} has {plate.size}")
    nesting = max(
        [-f.dim for s in tr.nodes.values() if s["type"] == "sample" for f in s["cond_indep_stack"] if f.vectorized]
        + [1]
    )
    full = plate.full_size if plate.full_size is not None else plate.size
    return SiteInfo(site, plate.name, plate.dim, plate.size, event[0], node["value"].dtype, nesting, full)


@dataclass(frozen=True)
class TaskPlate:
    """The task plate around a model's latent site, as the model opens it for the given arguments.

    Attributes:
        name, dim: the plate's name and dim.
        full_size: the plate's ``size`` (all tasks).
        indices: ``LongTensor [B]``, the subsample (``arange(full_size)`` without subsampling).
        drawn: True if the plate draws its subsample itself (``subsample_size=`` without ``subsample=``): a
            guide must then open the plate with ``subsample_size`` so Pyro replays its draw into the model.
        dtype: the dtype of the site's distribution for these arguments (it follows e.g. ``model.double()``).
    """

    name: str
    dim: int
    full_size: int
    indices: Tensor
    drawn: bool
    dtype: torch.dtype | None = None

    @property
    def subsample_size(self) -> int:
        return int(self.indices.shape[0])


class _StopAtSite(Exception):
    pass


class _PlateReader(Messenger):
    """Reads the plate frame and subsample of ``site`` when the model reaches it, then stops the model."""

    def __init__(self, site: str) -> None:
        super().__init__()
        self.site = site
        self.drawn: set[str] = set()
        self.seen: list[str] = []  # sample sites before ``site`` (all of them if the model has no such site)
        self.plate: TaskPlate | None = None

    def _process_message(self, msg: Any) -> None:
        if site_is_subsample(msg):
            fn = msg["fn"]
            if msg["value"] is None and fn.subsample_size is not None and fn.subsample_size < fn.size:
                self.drawn.add(msg["name"])
            return
        if msg["type"] != "sample" or msg["name"] != self.site:
            if msg["type"] == "sample":
                self.seen.append(msg["name"])
            return
        frames = [f for f in msg["cond_indep_stack"] if f.vectorized and f.dim == -1]
        if not frames:
            raise ValueError(f"site {self.site!r} must lie inside a task plate at dim -1 (pyro.plate(..., dim=-1))")
        frame = frames[0]
        plates = [m for m in _PYRO_STACK if isinstance(m, SubsampleMessenger) and m.name == frame.name]
        indices = plates[-1].indices if plates else torch.arange(frame.size)
        full = frame.full_size if frame.full_size is not None else frame.size
        drawn = frame.name in self.drawn
        self.plate = TaskPlate(frame.name, frame.dim, int(full), indices.long(), drawn, _dtype_of(msg["fn"]))
        raise _StopAtSite


def _dtype_of(fn: Any) -> torch.dtype:
    """The dtype of a draw of ``fn`` without drawing: its mean's, else one draw with the RNG state restored."""
    try:
        return fn.mean.dtype
    except (NotImplementedError, AttributeError):
        with torch.random.fork_rng(devices=[]):
            return fn.sample().dtype


def read_task_plate(model: Callable[..., Any], args: tuple, kwargs: dict, site: str) -> TaskPlate:
    """Run ``model`` up to its site ``site`` (hidden from outer handlers, nothing sampled) and return its plate.

    This is how a guide follows the model's subsample (``pyro.plate(name, size=N, subsample=ids)``) without
    being told the ids: the model runs only until the site is reached, so the cost is whatever the model does
    before sampling the site.
    """
    reader = _PlateReader(site)
    try:
        with torch.no_grad(), poutine.block(), reader:
            model(*args, **kwargs)
    except _StopAtSite:
        pass
    if reader.plate is None:
        raise KeyError(f"the model has no sample site named {site!r}; its sample sites are {reader.seen}")
    return reader.plate


def reduce_to_samples_tasks(log_prob: Tensor, S: int, B: int, sample_dim: int = -2) -> Tensor:
    """Reduce a site's log-probability to ``[S, B]`` (see the module docstring for the rule)."""
    lp = log_prob
    while lp.dim() < -sample_dim:
        lp = lp.unsqueeze(0)
    if lp.shape[-1] not in (1, B) or lp.shape[sample_dim] not in (1, S):
        raise ValueError(
            f"cannot reduce a log_prob of shape {list(log_prob.shape)} to [samples={S}, tasks={B}]: the task "
            f"plate must be at dim -1 and the sample plate at dim {sample_dim}"
        )
    lp = lp.movedim(sample_dim, -2)
    lp = lp.sum(dim=tuple(range(lp.dim() - 2))) if lp.dim() > 2 else lp
    return lp.expand(S, B)


def _is_invalid_value_error(err: Exception) -> bool:
    """Pyro/torch argument validation found NaN or out-of-support values (not a shape problem)."""
    msg = str(err)
    return "invalid values" in msg or "nan" in msg.split("\n")[0].lower().split()


class CallableTarget:
    """Wrap ``fn(z [S, B, d]) -> log p̃ [S, B]``; ``dtype`` is the dtype ``fn`` computes in.

    ``sample_chunk``: evaluate at most this many samples per call of ``fn`` (each chunk its own forward and
    backward pass), so that a model whose activations for all ``S · B`` points would not fit in the cache
    runs on cache-sized pieces; the samples are independent, so the result is the same function (up to float
    rounding). ``None``: all S samples in one call.
    """

    def __init__(
        self, fn: Callable[[Tensor], Tensor], dtype: torch.dtype = torch.float64, sample_chunk: int | None = None
    ) -> None:
        if sample_chunk is not None and sample_chunk < 1:
            raise ValueError(f"CallableTarget.sample_chunk: must be at least 1 (or None), got {sample_chunk}")
        self.fn = fn
        self.dtype = dtype
        self.sample_chunk = sample_chunk
        self.num_evals = 0

    def log_density(self, z: Tensor) -> Tensor:
        return self.fn(z)

    def log_density_and_grad(self, z: Tensor) -> tuple[Tensor, Tensor]:
        S, B, _ = z.shape
        chunk = S if self.sample_chunk is None else self.sample_chunk
        values, grads = [], []
        for zc in z.detach().split(max(chunk, 1), dim=0):
            zm = zc.to(self.dtype).requires_grad_(True)
            with torch.enable_grad():
                logp = self.log_density(zm)
                if tuple(logp.shape) != (zc.shape[0], B):
                    raise ValueError(
                        f"target must return log p̃ of shape [S={zc.shape[0]}, B={B}], got {list(logp.shape)}"
                    )
                (grad,) = torch.autograd.grad(logp.sum(), zm)
            values.append(logp.detach().to(torch.float64))
            grads.append(grad.to(torch.float64))
        self.num_evals += S * B
        if len(values) == 1:
            return values[0], grads[0]
        return torch.cat(values), torch.cat(grads)


class GradientTarget:
    """A target that computes its own gradient: ``fn(z [S, B, d]) -> (log p̃ [S, B], ∇ log p̃ [S, B, d])``.

    For a model that offers a vectorised log-density with a closed-form gradient (no Pyro trace, no autograd
    graph): the cheapest target SEMTRUX can be given. ``z`` is cast to ``dtype``; results come back in float64.
    """

    def __init__(self, fn: Callable[[Tensor], tuple[Tensor, Tensor]], dtype: torch.dtype = torch.float64) -> None:
        self.fn = fn
        self.dtype = dtype
        self.num_evals = 0

    def log_density(self, z: Tensor) -> Tensor:
        return self.fn(z.to(self.dtype))[0]

    def log_density_and_grad(self, z: Tensor) -> tuple[Tensor, Tensor]:
        S, B, d = z.shape
        logp, grad = self.fn(z.detach().to(self.dtype))
        if tuple(logp.shape) != (S, B) or tuple(grad.shape) != (S, B, d):
            raise ValueError(f"target must return log p̃ [S={S}, B={B}] and its gradient [S, B, d={d}], got "
                             f"{list(logp.shape)} and {list(grad.shape)}")
        self.num_evals += S * B
        return logp.detach().to(torch.float64), grad.detach().to(torch.float64)


class PyroModelTarget(CallableTarget):
    """``log p̃`` of a Pyro model's site, evaluated with ``condition`` + ``trace`` under a sample plate."""

    def __init__(
        self,
        model: Callable[..., Any],
        args: tuple = (),
        kwargs: dict | None = None,
        site: str = "z",
        sample_dim: int = -2,
        info: SiteInfo | None = None,
    ) -> None:
        self.model = model
        self.args = tuple(args)
        self.kwargs = dict(kwargs or {})
        self.site = site
        self.sample_dim = sample_dim
        self.info = info if info is not None else inspect_site(model, self.args, self.kwargs, site)
        self._validated = False  # a first validated evaluation happened (see log_density)
        super().__init__(self.log_density, self.info.dtype)

    def log_density(self, z: Tensor) -> Tensor:  # type: ignore[override]
        """``log p̃ [S, B]`` at ``z [S, B, d]``.

        Pyro's argument and support validation (when enabled) runs on the first call; later calls run the
        model with validation off (it checks every distribution's parameters and values, about 15 % of the
        evaluation) and repeat the call validated whenever the result is not finite, so an invalid value
        still raises the validation error (see below) and a valid ``-inf`` is returned as before.
        """
        if self._validated or not is_validation_enabled():
            with pyro.validation_enabled(False):
                total = self._evaluate(z)
            if bool(torch.isfinite(total).all()) or not is_validation_enabled():
                return total
        total = self._evaluate(z)
        self._validated = True
        return total

    def _evaluate(self, z: Tensor) -> Tensor:
        S, B, _ = z.shape
        try:
            with poutine.block(), pyro.plate("_semtrux_samples", S, dim=self.sample_dim):
                conditioned = poutine.condition(self.model, data={self.site: z})
                tr = poutine.trace(conditioned).get_trace(*self.args, **self.kwargs)
            tr.compute_log_prob()
        except (ValueError, RuntimeError) as err:
            if _is_invalid_value_error(err):
                raise ValueError(
                    f"the model returned NaN (or another invalid value) while site {self.site!r} was conditioned "
                    f"on z of shape {list(z.shape)} [samples, tasks, d]: {str(err).splitlines()[0]} -- this is the "
                    "model's own output at these z (e.g. pyro.factor of NaN, log of a negative number), not a "
                    "task-plate mismatch; return -inf for a forbidden region instead (SemtruxConfig.nonfinite "
                    "decides how SEMTRUX treats it)"
                ) from err
            raise ValueError(
                f"evaluating the model with site {self.site!r} conditioned on z of shape {list(z.shape)} "
                f"[samples, tasks, d] failed; check that task_ids match the model's task plate: {err}"
            ) from err
        frames = [f for f in tr.nodes[self.site]["cond_indep_stack"] if f.name == self.info.plate_name]
        if frames and frames[0].size != B:
            raise ValueError(
                f"{B} task rows (task_ids) given but the model's plate {self.info.plate_name!r} has size "
                f"{frames[0].size}"
            )
        total = z.new_zeros(S, B)
        for name, node in tr.nodes.items():
            if node["type"] != "sample" or (name != self.site and not node["is_observed"]):
                continue
            lp = node["log_prob"]
            for f in node["cond_indep_stack"]:  # undo the task plate's subsample scale N / B: log p̃ is per task
                if f.name == self.info.plate_name and f.full_size is not None and f.full_size != f.size:
                    lp = lp * (f.size / f.full_size)
            total = total + reduce_to_samples_tasks(lp, S, B, self.sample_dim)
        return total
