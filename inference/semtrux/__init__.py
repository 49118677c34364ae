"""SEMTRUX (Arenz et al. 2023) as small swappable modules, batched over [tasks, components] (SPEC §6)."""

from .algorithm import IterationInfo, NonFiniteTargetError, SemtruxState, nonfinite_summary, run_semtrux, semtrux_step
from .component_update import TrustRegionResult, trust_region_update
from .config import VARIANTS, SemtruxConfig
from .eta_search import closed_form_kl, newton_log_eta
from .ng_estimation import NGEstimate, stein_estimate
from .sample_selection import SampleBuffer, SampleHistory, SampleSet, draw_fresh
from .stepsize import adapt_stepsize
from .weight_update import update_weights

__all__ = [
    "VARIANTS",
    "IterationInfo",
    "NGEstimate",
    "NonFiniteTargetError",
    "SampleBuffer",
    "SampleHistory",
    "SampleSet",
    "SemtruxConfig",
    "SemtruxState",
    "TrustRegionResult",
    "adapt_stepsize",
    "closed_form_kl",
    "draw_fresh",
    "newton_log_eta",
    "nonfinite_summary",
    "run_semtrux",
    "semtrux_step",
    "stein_estimate",
    "trust_region_update",
    "update_weights",
]
