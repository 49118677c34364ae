r"""Per-task SVI guides that respect the model's task plate (docs/spec.md §6 comparison baselines).

The task posteriors of a model with a latent vector per task inside ``pyro.plate("tasks", B)`` factorise
over tasks, so a fair gradient-based baseline has independent parameters per task, sampled inside the
same plate (each guide has the model's signature and samples the site ``[B, d]``):

* :class:`TaskMVNGuide` — a full-covariance Gaussian per task,
  :math:`q_b = \mathcal N(\mu_b, L_bL_b^\top)` (``loc [B, d]``, ``scale_tril [B, d, d]``).
* :class:`TaskFlowGuide` — a normalising flow per task: ``num_layers`` planar layers
  (Rezende & Mohamed 2015), :math:`x \leftarrow x + \hat u_b\tanh(w_b^\top x + c_b)` with the
  invertibility reparameterisation :math:`w^\top\hat u \ge -1`, applied to a standard normal and followed
  by the per-task affine map :math:`z = \mu_b + L_b x`; log-density by the change of variables (the
  guide scores its own samples, which the transforms cache, so no inverse is needed).

The per-task diagonal Gaussian is Pyro's ``AutoNormal`` (its ``loc``/``scale`` have the site's shape
``[B, d]`` inside the plate); the per-task K-component mixture is
:class:`~inference.svi.GradientGMMGuide`.
"""

from __future__ import annotations

from typing import Any

import pyro
import pyro.distributions as dist
import torch
import torch.nn.functional as F
from pyro.distributions import constraints
from pyro.nn import PyroModule, PyroParam
from torch import Tensor
from torch.distributions import Transform

from .target import SiteInfo

__all__ = ["BatchedLowerAffine", "BatchedPlanar", "TaskFlowGuide", "TaskMVNGuide"]


class TaskMVNGuide(PyroModule):
    """A full-covariance Gaussian per task, inside the model's task plate.

    Args:
        info: the site (from :func:`~inference.target.inspect_site`).
        init_scale: initial ``scale_tril = init_scale · I`` (Pyro's autoguide default 0.1); ``loc`` starts at 0.
    """

    def __init__(self, info: SiteInfo, init_scale: float = 0.1, name: str = "TaskMVNGuide") -> None:
        super().__init__(name=name)
        self.info = info
        B, d = info.num_tasks, info.dim
        self.loc = PyroParam(torch.zeros(B, d, dtype=info.dtype))
        self.scale_tril = PyroParam(init_scale * torch.eye(d, dtype=info.dtype).expand(B, d, d).clone(),
                                    constraint=constraints.lower_cholesky)

    def forward(self, *args: Any, **kwargs: Any) -> Tensor:
        info = self.info
        with pyro.plate(info.plate_name, info.num_tasks, dim=-1):
            return pyro.sample(info.site, dist.MultivariateNormal(self.loc, scale_tril=self.scale_tril))


class BatchedPlanar(Transform):
    """Planar layers with one parameter set per task: ``u, w [B, d]``, ``bias [B]``; acts on ``x [..., B, d]``."""

    domain = constraints.real_vector
    codomain = constraints.real_vector
    bijective = True

    def __init__(self, u: Tensor, w: Tensor, bias: Tensor) -> None:
        super().__init__(cache_size=1)
        self.u, self.w, self.bias = u, w, bias

    def u_hat(self) -> Tensor:
        """:math:`\\hat u = u + (m(w^\\top u) - w^\\top u)\\, w/\\|w\\|^2`, ``m(a) = -1 + softplus(a)``."""
        wu = (self.w * self.u).sum(-1, keepdim=True)
        return self.u + (F.softplus(wu) - 1.0 - wu) * self.w / (self.w * self.w).sum(-1, keepdim=True)

    def _call(self, x: Tensor) -> Tensor:
        a = (x * self.w).sum(-1, keepdim=True) + self.bias.unsqueeze(-1)
        return x + self.u_hat() * torch.tanh(a)

    def _inverse(self, y: Tensor) -> Tensor:
        raise NotImplementedError("planar layers have no closed-form inverse; score the guide's own samples")

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        a = (x * self.w).sum(-1) + self.bias
        psi_u = (1.0 - torch.tanh(a) ** 2) * (self.w * self.u_hat()).sum(-1)
        return torch.log(torch.abs(1.0 + psi_u))


class BatchedLowerAffine(Transform):
    """``z = loc + L x`` with one ``loc [B, d]`` and lower-triangular ``L [B, d, d]`` per task."""

    domain = constraints.real_vector
    codomain = constraints.real_vector
    bijective = True

    def __init__(self, loc: Tensor, scale_tril: Tensor) -> None:
        super().__init__(cache_size=1)
        self.loc, self.scale_tril = loc, scale_tril

    def _call(self, x: Tensor) -> Tensor:
        return self.loc + (self.scale_tril @ x.unsqueeze(-1)).squeeze(-1)

    def _inverse(self, y: Tensor) -> Tensor:
        diff = (y - self.loc).unsqueeze(-1)
        return torch.linalg.solve_triangular(self.scale_tril.expand(*diff.shape[:-2], -1, -1), diff,
                                             upper=False).squeeze(-1)

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        log_det = torch.log(torch.diagonal(self.scale_tril, dim1=-2, dim2=-1)).sum(-1)  # [B]
        return log_det.expand(x.shape[:-1])


class TaskFlowGuide(PyroModule):
    """A normalising flow per task (planar layers, then a per-task affine map), inside the task plate."""

    def __init__(self, info: SiteInfo, num_layers: int = 4, init_scale: float = 0.1, seed: int = 0,
                 name: str = "TaskFlowGuide") -> None:
        super().__init__(name=name)
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        self.info = info
        B, d = info.num_tasks, info.dim
        g = torch.Generator().manual_seed(seed)
        self.loc = PyroParam(torch.zeros(B, d, dtype=info.dtype))
        self.scale_tril = PyroParam(init_scale * torch.eye(d, dtype=info.dtype).expand(B, d, d).clone(),
                                    constraint=constraints.lower_cholesky)
        # small random planar parameters: the flow starts close to the identity
        self.u = PyroParam(0.01 * torch.randn(num_layers, B, d, generator=g, dtype=torch.float64).to(info.dtype))
        self.w = PyroParam(0.01 * torch.randn(num_layers, B, d, generator=g, dtype=torch.float64).to(info.dtype))
        self.bias = PyroParam(torch.zeros(num_layers, B, dtype=info.dtype))

    def distribution(self) -> dist.TransformedDistribution:
        info = self.info
        base = dist.Normal(torch.zeros(info.num_tasks, info.dim, dtype=info.dtype), 1.0).to_event(1)
        layers: list[Transform] = [BatchedPlanar(self.u[i], self.w[i], self.bias[i]) for i in range(self.u.shape[0])]
        layers.append(BatchedLowerAffine(self.loc, self.scale_tril))
        return dist.TransformedDistribution(base, layers)

    def forward(self, *args: Any, **kwargs: Any) -> Tensor:
        info = self.info
        with pyro.plate(info.plate_name, info.num_tasks, dim=-1):
            return pyro.sample(info.site, self.distribution())
