"""Typed SEMTRUX configuration with the paper's defaults and named gmmvi-style variants (SPEC §6)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

__all__ = ["VARIANTS", "SemtruxConfig"]


@dataclass(frozen=True)
class SemtruxConfig:
    """Settings of one SEMTRUX iteration (Arenz et al. 2023; LTS-GNS reference values).

    Attributes:
        num_components: K, components per task (paper: 3).
        dim: d, dimension of the latent site (paper: 8).
        samples_per_component: N_c fresh samples drawn from every component per iteration (paper 20–40).
        reuse_iterations: 0 = fresh samples only; m > 0 also reuses the samples of the previous m
            iterations, importance-weighted against the count-weighted mixture of the Gaussians that
            generated them. The buffer is kept per task row in the guide's state (and ``state_dict``), so
            it carries over between ``update`` calls; if the target changes between calls (θ trained),
            call ``GMMGuide.clear_sample_history()`` first.
        stepsize_mode: "adaptive" (ε ×``stepsize_increase`` if the component's reward improved, else
            ×``stepsize_decrease``, clipped to [``min_stepsize``, ``max_stepsize``]) or "fixed".
        initial_stepsize: ε at initialisation (the reference meta-learning runs use a fixed 0.01).
        weight_stepsize: β_w in log w ← log_softmax(log w + β_w · E_k[δ]).
        min_weight: floor on every component weight (then renormalised); 0 disables the floor.
        update_weights: whether to run the weight update at all (K = 1 ignores it).
        eta_search: how the trust-region multiplier is found: "newton" (closed-form KL, Newton on log η,
            see :mod:`.eta_search`) or "bisection" (the original search, ``bisection_steps`` candidates).
        newton_steps: safeguarded Newton iterations on log η.
        bisection_steps: iterations of the bisection on log η (also the fallback of "newton").
        max_log_eta: upper end of the bracket, log η_max (η ≥ 1 always: η = 1 is the full natural step).
        nonfinite: what to do with samples at which the target (or its gradient) is not finite, e.g. a
            forbidden region ``pyro.factor("c", torch.where(ok, 0., -inf))``: "warn" (default) drops them
            from the estimates and warns once per ``update`` call with the counts (also in every
            :class:`IterationInfo`); "raise" raises :class:`NonFiniteTargetError`; "penalize" keeps them
            with log p̃ lowered by ``nonfinite_penalty`` (see ``stein_estimate``), so the mixture moves out
            of the forbidden region.
        nonfinite_penalty: the penalty P (nats) of "penalize".
        algebra_threads: torch intra-op threads for the GMM algebra of an iteration (not for the target
            evaluation); the many tiny batched 8×8 operations run fastest, and immune to CPU
            oversubscription, on one thread. ``None`` leaves torch's setting alone.
    """

    num_components: int = 3
    dim: int = 8
    samples_per_component: int = 40
    reuse_iterations: int = 0
    stepsize_mode: Literal["adaptive", "fixed"] = "adaptive"
    initial_stepsize: float = 0.05
    min_stepsize: float = 1e-3
    max_stepsize: float = 1.0
    stepsize_increase: float = 1.15
    stepsize_decrease: float = 0.85
    weight_stepsize: float = 1.0
    min_weight: float = 1e-8
    update_weights: bool = True
    eta_search: Literal["newton", "bisection"] = "newton"
    newton_steps: int = 12
    bisection_steps: int = 30
    max_log_eta: float = 35.0
    nonfinite: Literal["raise", "warn", "penalize"] = "warn"
    nonfinite_penalty: float = 20.0
    algebra_threads: int | None = 1

    def __post_init__(self) -> None:
        checks = {
            "num_components >= 1": self.num_components >= 1,
            "dim >= 1": self.dim >= 1,
            "samples_per_component >= 2": self.samples_per_component >= 2,
            "reuse_iterations >= 0": self.reuse_iterations >= 0,
            "stepsize_mode in {'adaptive', 'fixed'}": self.stepsize_mode in ("adaptive", "fixed"),
            "initial_stepsize > 0": self.initial_stepsize > 0,
            "0 < min_stepsize <= max_stepsize": 0 < self.min_stepsize <= self.max_stepsize,
            "0 <= min_weight < 1 / num_components": 0 <= self.min_weight < 1.0 / self.num_components,
            "bisection_steps >= 1": self.bisection_steps >= 1,
            "eta_search in {'newton', 'bisection'}": self.eta_search in ("newton", "bisection"),
            "newton_steps >= 1": self.newton_steps >= 1,
            "max_log_eta > 0": self.max_log_eta > 0,
            "nonfinite in {'raise', 'warn', 'penalize'}": self.nonfinite in ("raise", "warn", "penalize"),
            "nonfinite_penalty > 0": self.nonfinite_penalty > 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid SemtruxConfig: need {', '.join(bad)}")

    @classmethod
    def variant(cls, name: str, **overrides: object) -> SemtruxConfig:
        """A named variant (see :data:`VARIANTS`), optionally with field overrides."""
        key = name.upper()
        if key not in VARIANTS:
            raise KeyError(f"unknown SEMTRUX variant {name!r}; known: {sorted(VARIANTS)}")
        return replace(cls(**VARIANTS[key]), **overrides)  # type: ignore[arg-type]


#: Named variants in gmmvi's spirit (the codenames are this project's own, not gmmvi's exact table):
#: SEMTRUX        fresh samples, Stein NG, KL trust region with improvement-based ε, weight update.
#: SEMTRUX_FIXED  as SEMTRUX with a fixed ε = 0.01 (the LTS-GNS reference meta-training setting).
#: SAMTRUX        as SEMTRUX but reusing the last 2 iterations' samples with importance weights.
#: SEMTRUX_STATIC as SEMTRUX with the weights frozen (components only).
VARIANTS: dict[str, dict[str, object]] = {
    "SEMTRUX": {},
    "SEMTRUX_FIXED": {"stepsize_mode": "fixed", "initial_stepsize": 0.01},
    "SAMTRUX": {"reuse_iterations": 2},
    "SEMTRUX_STATIC": {"update_weights": False},
}
