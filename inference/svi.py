r"""Gradient-based comparisons through Pyro: ``SVI`` + ``Trace_ELBO`` on the same latent site (docs/spec.md §6).

Guides that respect the task plate (one parameter set per task): ``AutoNormal`` (a diagonal Gaussian per
task), ``TaskMVN`` (:class:`~inference.task_guides.TaskMVNGuide`, a full-covariance Gaussian per task),
``TaskFlow`` (:class:`~inference.task_guides.TaskFlowGuide`, a planar normalising flow per task) and
:class:`GradientGMMGuide`; for reference also ``AutoMultivariateNormal`` (one full-covariance Gaussian over
all tasks' latents jointly) and ``AutoIAFNormal`` (an inverse autoregressive flow over the same joint
vector), which ignore the factorisation. :class:`GradientGMMGuide` is the same family as ``GMMGuide``
(K full-covariance components per task) trained by the reparameterised gradient of the stratified mixture ELBO

.. math::

    \mathcal L = \sum_b \sum_k w_{bk}\ \mathbb E_{\epsilon}\big[\log\tilde p(z_{bk}) - \log q_b(z_{bk})\big],
    \qquad z_{bk} = \mu_{bk} + L_{bk}\epsilon,

i.e. one ``rsample`` per component and task (a plate over components at dim -2, the per-component
weight applied with ``poutine.scale`` to model and guide alike) and the **mixture** :math:`\log q` in the
ELBO. The model's own parameters are held fixed: it runs under ``poutine.block(hide_types=["param"])``,
so SVI optimises only the guide. Each guide instance gets a fresh set of names in the param store.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pyro
import pyro.distributions as dist
import pyro.poutine as poutine
import torch
from pyro.distributions import constraints
from pyro.distributions.torch_distribution import TorchDistribution
from pyro.infer import Trace_ELBO
from pyro.infer.autoguide import AutoIAFNormal, AutoMultivariateNormal, AutoNormal
from pyro.nn import PyroModule, PyroParam
from pyro.poutine.messenger import Messenger
from torch import Tensor

from .guide import INIT_STREAM
from .rng import task_normal
from .target import SiteInfo, inspect_site
from .task_guides import TaskFlowGuide, TaskMVNGuide

__all__ = ["SVI_GUIDES", "GradientGMMGuide", "SVIRunner", "StratifiedMixture", "sample_guide_site"]

SVI_GUIDES = ("AutoNormal", "AutoMultivariateNormal", "AutoIAFNormal", "GMMGradient", "TaskMVN", "TaskFlow")
COMPONENT_PLATE = "_gmm_components"


class StratifiedMixture(TorchDistribution):
    """One reparameterised sample per component, scored by the mixture density.

    ``batch_shape [K, B]``, ``event_shape [d]``: ``rsample()[k, b] ~ N(μ_bk, Σ_bk)`` and
    ``log_prob(z)[k, b] = log Σ_j w_bj N(z_kb; μ_bj, Σ_bj)``.
    """

    arg_constraints: dict = {}
    has_rsample = True

    def __init__(self, logits: Tensor, loc: Tensor, scale_tril: Tensor, validate_args: bool | None = None):
        self.logits, self.loc, self.scale_tril = logits, loc, scale_tril
        B, K, d = loc.shape
        self._extra = torch.Size()
        super().__init__(torch.Size([K, B]), torch.Size([d]), validate_args=False)

    def rsample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:  # noqa: B008
        eps = torch.randn(*sample_shape, *self._extra, *self.loc.shape, dtype=self.loc.dtype)
        z = self.loc + (self.scale_tril @ eps.unsqueeze(-1)).squeeze(-1)  # [..., B, K, d]
        return z.transpose(-2, -3)

    def log_prob(self, value: Tensor) -> Tensor:
        comps = dist.MultivariateNormal(self.loc, scale_tril=self.scale_tril)
        comp_lp = comps.log_prob(value.unsqueeze(-2))  # [..., K, B, K']
        return torch.logsumexp(torch.log_softmax(self.logits, -1) + comp_lp, dim=-1)

    def expand(self, batch_shape: torch.Size, _instance: Any = None) -> TorchDistribution:
        """Extra leading batch dims (e.g. vectorised ELBO particles) give independent draws."""
        batch_shape = torch.Size(batch_shape)
        if batch_shape[-2:] != self.batch_shape[-2:]:
            raise ValueError(f"cannot expand StratifiedMixture{list(self.batch_shape)} to {list(batch_shape)}")
        new = StratifiedMixture(self.logits, self.loc, self.scale_tril)
        new._extra = batch_shape[:-2]
        TorchDistribution.__init__(new, batch_shape, self.event_shape, validate_args=False)
        return new


class GradientGMMGuide(PyroModule):
    """K full-covariance Gaussians per task, trained by gradient of the stratified mixture ELBO."""

    def __init__(self, info: SiteInfo, num_components: int = 3, seed: int = 0, name: str = "GradientGMMGuide"):
        super().__init__(name=name)
        self.info = info
        B, K, d = info.num_tasks, num_components, info.dim
        means = task_normal(seed, torch.arange(B), torch.zeros(B, dtype=torch.long), INIT_STREAM, (K, d))
        self.logits = PyroParam(torch.zeros(B, K, dtype=info.dtype))
        self.loc = PyroParam(means.to(info.dtype))
        self.scale_tril = PyroParam(
            torch.eye(d, dtype=info.dtype).expand(B, K, d, d).clone(), constraint=constraints.lower_cholesky
        )

    def weights_kb(self) -> Tensor:
        """Component weights arranged ``[K, B]`` (the ``poutine.scale`` of the stratified ELBO)."""
        return torch.softmax(self.logits, -1).T

    def forward(self, *args: Any, **kwargs: Any) -> Tensor:
        info = self.info
        K = self.logits.shape[-1]
        with poutine.scale(scale=self.weights_kb()), pyro.plate(COMPONENT_PLATE, K, dim=-2):
            with pyro.plate(info.plate_name, info.num_tasks, dim=-1):
                return pyro.sample(info.site, StratifiedMixture(self.logits, self.loc, self.scale_tril))

    def mixture(self) -> dist.Distribution:
        """The fitted mixture, ``batch_shape [B]``, ``event_shape [d]`` (detached)."""
        return dist.MixtureSameFamily(
            dist.Categorical(logits=self.logits.detach().double()),
            dist.MultivariateNormal(self.loc.detach().double(), scale_tril=self.scale_tril.detach().double()),
        )


def _clear_param_store(prefix: str) -> None:
    store = pyro.get_param_store()
    for key in [k for k in store.keys() if k.startswith(prefix)]:
        try:
            del store[key]
        except KeyError:  # a PyroModule may have swapped the tensor behind the store's reverse map
            store._params.pop(key, None)
            store._constraints.pop(key, None)


def sample_guide_site(guide: Callable[..., Any], args: tuple, kwargs: dict, info: SiteInfo, n: int) -> Tensor:
    """``n`` vectorised draws of the site from a guide, as ``[n, B, d]`` float64."""
    with torch.no_grad(), poutine.block():
        with pyro.plate("_eval_particles", n, dim=-(info.max_plate_nesting + 1)):
            tr = poutine.trace(guide).get_trace(*args, **kwargs)
    return tr.nodes[info.site]["value"].reshape(n, info.num_tasks, info.dim).double()


class _FloorNegInf(Messenger):
    """Replace a log-density of exactly ``-inf`` at observed / factor sites by ``floor`` (a finite penalty),
    so a forbidden region gives a finite ELBO and a gradient that pushes weight away from it."""

    def __init__(self, floor: float) -> None:
        super().__init__()
        self.floor = floor

    def _pyro_sample(self, msg: dict) -> None:
        if msg["is_observed"] and not isinstance(msg["fn"], _Floored):
            msg["fn"] = _Floored(msg["fn"], self.floor)


class _Floored(TorchDistribution):
    arg_constraints: dict = {}

    def __init__(self, base: Any, floor: float) -> None:
        self.base, self.floor = base, floor
        super().__init__(base.batch_shape, base.event_shape, validate_args=False)

    @property
    def support(self) -> Any:
        return self.base.support

    def sample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:  # noqa: B008
        return self.base.sample(sample_shape)

    def log_prob(self, value: Tensor) -> Tensor:
        lp = self.base.log_prob(value)
        return torch.where(torch.isneginf(lp), torch.full_like(lp, self.floor), lp)

    def expand(self, batch_shape: torch.Size, _instance: Any = None) -> TorchDistribution:
        return _Floored(self.base.expand(batch_shape), self.floor)


class SVIRunner:
    """One SVI fit of the site, stepped from outside (the comparison times every ``step``).

    Optimiser: ``ClippedAdam(lr, lrd=lr_decay, clip_norm)`` (``lr_decay`` is the per-step factor on the
    learning rate). A log-density of ``-inf`` at an observed or factor site (a forbidden region) counts as
    ``neg_inf_floor``; any gradient entry that is still not finite is zeroed before the step and counted
    in ``num_nonfinite_steps``, so no parameter ever becomes NaN.
    """

    _count = 0

    def __init__(
        self,
        model: Callable[..., Any],
        args: tuple,
        kwargs: dict | None = None,
        site: str = "z",
        guide: str = "AutoMultivariateNormal",
        lr: float = 0.02,
        num_particles: int = 1,
        num_components: int = 3,
        seed: int = 0,
        guide_kwargs: dict | None = None,
        lr_decay: float = 1.0,
        clip_norm: float = 10.0,
        neg_inf_floor: float = -1e6,
    ) -> None:
        if guide not in SVI_GUIDES:
            raise ValueError(f"unknown SVI guide {guide!r}; choose from {SVI_GUIDES}")
        if not (lr > 0 and 0 < lr_decay <= 1):
            raise ValueError(f"need lr > 0 and 0 < lr_decay <= 1, got lr={lr}, lr_decay={lr_decay}")
        self.name, self.args, self.kwargs = guide, tuple(args), dict(kwargs or {})
        self.info = inspect_site(model, self.args, self.kwargs, site)
        self.model = poutine.block(model, hide_types=["param"])
        floored = _FloorNegInf(neg_inf_floor)(self.model)
        pyro.set_rng_seed(seed)
        SVIRunner._count += 1
        gk = dict(guide_kwargs or {})
        name = f"{guide}_{SVIRunner._count}"
        if guide == "GMMGradient":
            _clear_param_store(name)
            self.guide: Any = GradientGMMGuide(self.info, num_components, seed, name=name)
            K = num_components

            def stratified_model(*a: Any, **k: Any) -> Any:
                with poutine.scale(scale=self.guide.weights_kb()), pyro.plate(COMPONENT_PLATE, K, dim=-2):
                    return floored(*a, **k)

            train_model, self.evals_per_step = stratified_model, K * num_particles * self.info.num_tasks
        elif guide in ("TaskMVN", "TaskFlow"):
            _clear_param_store(name)
            cls_task = TaskMVNGuide if guide == "TaskMVN" else TaskFlowGuide
            self.guide = cls_task(self.info, name=name, **gk)
            train_model, self.evals_per_step = floored, num_particles * self.info.num_tasks
        else:
            cls = {"AutoNormal": AutoNormal, "AutoMultivariateNormal": AutoMultivariateNormal}.get(guide, AutoIAFNormal)
            _clear_param_store(cls.__name__ + ".")
            self.guide = cls(self.model, **gk)
            previous = torch.get_default_dtype()
            torch.set_default_dtype(self.info.dtype)  # lazily built networks (IAF) in the model's dtype
            try:
                with torch.no_grad(), poutine.block():
                    self.guide(*self.args, **self.kwargs)
            finally:
                torch.set_default_dtype(previous)
            train_model, self.evals_per_step = floored, num_particles * self.info.num_tasks
        self.train_model = train_model
        self.loss_fn = Trace_ELBO(num_particles=num_particles, vectorize_particles=num_particles > 1,
                                  max_plate_nesting=self.info.max_plate_nesting + (guide == "GMMGradient"))
        self.optim = pyro.optim.ClippedAdam({"lr": lr, "lrd": lr_decay, "clip_norm": clip_norm})
        self.num_evals = 0
        self.iterations = 0
        self.num_nonfinite_steps = 0
        self.last_loss = math.nan

    def step(self) -> None:
        """One ELBO gradient step (as ``pyro.infer.SVI.step``, with non-finite gradient entries zeroed)."""
        with poutine.trace(param_only=True) as capture:
            loss = self.loss_fn.loss_and_grads(self.train_model, self.guide, *self.args, **self.kwargs)
        params = {site["value"].unconstrained() for site in capture.trace.nodes.values()}
        bad = False
        for p in params:
            if p.grad is not None and not bool(torch.isfinite(p.grad).all()):
                bad = True
                p.grad = torch.nan_to_num(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
        self.num_nonfinite_steps += int(bad)
        self.optim(params)
        pyro.infer.util.zero_grads(params)
        self.last_loss = float(loss)
        self.num_evals += self.evals_per_step
        self.iterations += 1

    def samples(self, n: int) -> Tensor:
        if self.name == "GMMGradient":
            with torch.no_grad():
                return self.guide.mixture().sample((n,))
        return sample_guide_site(self.guide, self.args, self.kwargs, self.info, n)

    def elbo(self, n: int = 64) -> float:
        """Per-task ELBO estimate with ``n`` particles (mixture log q for the GMM guide)."""
        with torch.no_grad():
            if self.name == "GMMGradient":
                from .target import PyroModelTarget

                z = self.samples(n)
                logp = PyroModelTarget(self.model, self.args, self.kwargs, self.info.site, info=self.info)
                value = logp.log_density(z.to(self.info.dtype)).double() - self.guide.mixture().log_prob(z)
                return float(value.mean(0).mean())
            loss = Trace_ELBO(num_particles=n, vectorize_particles=True,
                              max_plate_nesting=self.info.max_plate_nesting).loss(
                self.model, self.guide, *self.args, **self.kwargs)
            return -loss / self.info.num_tasks
