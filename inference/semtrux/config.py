"""Typed SEMTRUX configuration with the paper's defaults and named gmmvi-style variants (docs/spec.md §6)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

__all__ = ["VARIANTS", "SemtruxConfig"]


@dataclass(frozen=True)
class SemtruxConfig:
    r"""Settings of one SEMTRUX iteration (Arenz et al. 2023; LTS-GNS reference values).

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
        nonfinite: what to do with samples at which the target (or its gradient) is not finite. A ``-inf``
            value is a hard constraint of the model, a forbidden region such as
            ``pyro.factor("c", torch.where(ok, 0., -inf))``. "penalize" (default) keeps such samples with
            log p̃ lowered by ``nonfinite_penalty`` (see ``stein_estimate``), so the mixture moves out of the
            forbidden region (on a half-space constraint about 0.3 % of its mass stays there, see the tests);
            samples with a NaN or ``+inf`` value, or a non-finite gradient at a finite value, are not a
            constraint but a fault of the target: one ``RuntimeWarning`` per ``update`` call counts them
            (NaN and ``+inf`` values are penalised like a forbidden region, a sample with a finite value but
            a non-finite gradient is dropped). "warn" drops every non-finite sample from the estimates and warns
            once per call with the counts: the mixture then ignores a forbidden region (it fits the
            unconstrained density, leaving e.g. half its mass in a forbidden half-space). "raise" raises
            :class:`NonFiniteTargetError` at the first non-finite sample. The counts per task are in every
            :class:`IterationInfo` whatever the mode.
        nonfinite_penalty: the penalty P (nats) of "penalize": the mixture fits
            :math:`\tilde p(z)\,e^{-P[z \text{ forbidden}]}`, whose exact normalised form leaves a mass
            :math:`e^{-P}/(1+e^{-P})` in a forbidden half (2e-22 at P = 50); a Gaussian mixture's best fit
            leaves more (on a half-normal, K = 2: 0.29 % at P = 20, 0.10 % at P = 50, 0.04 % at P = 100) and
            the Monte-Carlo estimates add to it. A larger P also makes the estimates noisier.
        penalty_memory: m, past iterations (within one ``update`` call) whose forbidden samples the
            penalty of "penalize" keeps importance-weighted (:mod:`.penalty`): without it the mixture settles
            where a forbidden sample turns up about once per iteration.
        stop_rule: when a run of ``num_iters`` iterations may stop early (:mod:`.stopping`): "none" (run
            them all), "elbo" (the ELBO estimate gained at most ``stop_tol + stop_rel_tol·|ELBO|`` over the
            last half of a ``stop_window``) or "mixture" (the component steps' weighted KL averaged over a
            ``stop_window`` is at most ``stop_tol``); a batch stops when all its tasks meet the rule.
        stop_window: iterations the rule looks back over.
        stop_tol: the rule's tolerance (None: 0.05 nats for "elbo", 1e-3 for "mixture").
        stop_rel_tol: "elbo" only: the tolerance relative to |ELBO|.
        stop_min_iters: no stop before this many iterations of the run.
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
    nonfinite: Literal["raise", "warn", "penalize"] = "penalize"
    nonfinite_penalty: float = 50.0
    penalty_memory: int = 8
    stop_rule: Literal["none", "elbo", "mixture"] = "none"
    stop_window: int = 20
    stop_tol: float | None = None
    stop_rel_tol: float = 0.0
    stop_min_iters: int = 0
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
            "penalty_memory >= 0": self.penalty_memory >= 0,
            "stop_rule in {'none', 'elbo', 'mixture'}": self.stop_rule in ("none", "elbo", "mixture"),
            "stop_window >= 2": self.stop_window >= 2,
            "stop_tol >= 0 (or None)": self.stop_tol is None or self.stop_tol >= 0,
            "stop_rel_tol >= 0": self.stop_rel_tol >= 0,
            "stop_min_iters >= 0": self.stop_min_iters >= 0,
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
