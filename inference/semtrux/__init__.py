"""SEMTRUX (Arenz et al. 2023) as small swappable modules, batched over [tasks, components] (docs/spec.md §6)."""

from .algorithm import IterationInfo, NonFiniteTargetError, SemtruxState, nonfinite_summary, run_semtrux, semtrux_step
from .component_update import TrustRegionResult, trust_region_update
from .config import VARIANTS, SemtruxConfig
from .eta_search import closed_form_kl, newton_log_eta
from .ng_estimation import NGEstimate, stein_estimate
from .penalty import PenaltyMemory, PenaltySamples
from .sample_selection import SampleBuffer, SampleHistory, SampleSet, draw_fresh
from .stepsize import adapt_stepsize
from .stopping import STOPPING_RULES, ElboPlateau, FixedCount, MixtureSteps, StoppingRule, stopping_rule
from .weight_update import update_weights

__all__ = [
    "STOPPING_RULES",
    "VARIANTS",
    "ElboPlateau",
    "FixedCount",
    "IterationInfo",
    "MixtureSteps",
    "NGEstimate",
    "NonFiniteTargetError",
    "PenaltyMemory",
    "PenaltySamples",
    "SampleBuffer",
    "SampleHistory",
    "SampleSet",
    "SemtruxConfig",
    "SemtruxState",
    "StoppingRule",
    "TrustRegionResult",
    "adapt_stepsize",
    "closed_form_kl",
    "draw_fresh",
    "newton_log_eta",
    "nonfinite_summary",
    "run_semtrux",
    "semtrux_step",
    "stein_estimate",
    "stopping_rule",
    "trust_region_update",
    "update_weights",
]
