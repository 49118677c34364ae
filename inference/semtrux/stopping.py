r"""When to stop a SEMTRUX run: a fixed count or the progress of the ELBO or of the mixture.

A rule sees the diagnostics of the iterations run so far (:class:`~.algorithm.IterationInfo`, one per
iteration, oldest first) and says whether to stop; ``num_iters`` stays the upper bound. Rules are pure
functions of the diagnostics, which are functions of the seed, so a stopped run is as deterministic as a
fixed one. A batch stops when every task of it meets the rule (the target is evaluated for the whole
batch at once, so a converged task costs as much as a moving one).

* :class:`FixedCount` (``stop_rule="none"``): never stops early.
* :class:`ElboPlateau` (``"elbo"``): over the last ``W`` iterations, the ELBO estimates of the mixture the
  iteration started from, :math:`\hat L_t = \sum_k w_k\,\hat{\mathbb E}_{\mathcal N_k}[\log\tilde p-\log q]`
  (``IterationInfo.elbo``), compare the means of the newer and the older half,

  .. math::

      \Delta = \overline{\hat L}_{t-W/2..t} - \overline{\hat L}_{t-W..t-W/2}
      \;\le\; \tau_{abs} + \tau_{rel}\,\big|\overline{\hat L}_{t-W/2..t}\big| ,

  i.e. the ELBO gained over the last half window is within the tolerance. A posterior that still moves
  gains steadily and does not stop; at a plateau :math:`\Delta` fluctuates around 0 with the Monte-Carlo
  noise of the estimates (sd :math:`2\sigma_L/\sqrt W` for independent estimates of sd :math:`\sigma_L`).
* :class:`MixtureSteps` (``"mixture"``): the mixture has stopped moving: the weighted KL of the accepted
  component steps, :math:`\sum_k w_k\,\mathrm{KL}(\mathcal N_k'\|\mathcal N_k)` (``IterationInfo.kl``),
  averaged over the last ``W`` iterations, is at most :math:`\tau_{abs}` for every task. With the adaptive
  ε this follows the rewards: ε shrinks while they stop improving.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import torch

if TYPE_CHECKING:
    from .algorithm import IterationInfo
    from .config import SemtruxConfig

__all__ = ["STOPPING_RULES", "ElboPlateau", "FixedCount", "MixtureSteps", "StoppingRule", "stopping_rule"]


class StoppingRule(Protocol):
    """``rule(infos) -> bool``: stop after the iterations ``infos`` (oldest first)?"""

    def __call__(self, infos: Sequence[IterationInfo]) -> bool: ...


@dataclass(frozen=True)
class FixedCount:
    """Run all ``num_iters`` iterations."""

    def __call__(self, infos: Sequence[IterationInfo]) -> bool:
        return False


@dataclass(frozen=True)
class ElboPlateau:
    """Stop when the ELBO gained over the last half of a ``window`` is at most ``tol + rel_tol · |ELBO|``
    for every task (module docstring), not before ``min_iters`` iterations."""

    window: int = 20
    tol: float = 0.05
    rel_tol: float = 0.0
    min_iters: int = 0

    def __post_init__(self) -> None:
        if self.window < 2 or self.tol < 0 or self.rel_tol < 0 or self.min_iters < 0:
            raise ValueError(f"ElboPlateau: need window >= 2, tol >= 0, rel_tol >= 0, min_iters >= 0; got {self}")

    def __call__(self, infos: Sequence[IterationInfo]) -> bool:
        if len(infos) < max(self.window, self.min_iters) or any(i.elbo is None for i in infos[-self.window:]):
            return False
        elbo = torch.stack([i.elbo for i in infos[-self.window:]])  # type: ignore[misc]  # [W, B]
        half = self.window // 2
        old, new = elbo[: self.window - half].mean(0), elbo[self.window - half:].mean(0)
        return bool(((new - old) <= self.tol + self.rel_tol * new.abs()).all())  # NaN: not converged


@dataclass(frozen=True)
class MixtureSteps:
    """Stop when the weight-averaged KL of the component steps, averaged over the last ``window`` iterations,
    is at most ``tol`` for every task, not before ``min_iters`` iterations."""

    window: int = 10
    tol: float = 1e-3
    min_iters: int = 0

    def __post_init__(self) -> None:
        if self.window < 1 or self.tol < 0 or self.min_iters < 0:
            raise ValueError(f"MixtureSteps: need window >= 1, tol >= 0, min_iters >= 0; got {self}")

    def __call__(self, infos: Sequence[IterationInfo]) -> bool:
        recent = infos[-self.window:]
        if len(infos) < max(self.window, self.min_iters) or any(i.weights is None for i in recent):
            return False
        steps = torch.stack([(i.weights * i.kl).sum(-1) for i in recent])  # type: ignore[operator]  # [W, B]
        return bool((steps.mean(0) <= self.tol).all())


#: ``SemtruxConfig.stop_rule`` names
STOPPING_RULES = ("none", "elbo", "mixture")


def stopping_rule(config: SemtruxConfig) -> StoppingRule:
    """The rule ``config.stop_rule`` with the config's window, tolerances and minimum count (``stop_tol=None``:
    the rule's own default, 0.05 nats for "elbo", 1e-3 for "mixture")."""
    if config.stop_rule == "none":
        return FixedCount()
    if config.stop_rule == "elbo":
        tol = ElboPlateau.tol if config.stop_tol is None else config.stop_tol
        return ElboPlateau(config.stop_window, tol, config.stop_rel_tol, config.stop_min_iters)
    if config.stop_rule == "mixture":
        tol = MixtureSteps.tol if config.stop_tol is None else config.stop_tol
        return MixtureSteps(config.stop_window, tol, config.stop_min_iters)
    raise ValueError(f"unknown stop_rule {config.stop_rule!r}; known: {STOPPING_RULES}")
