"""SEMTRUX (Arenz et al. 2023) as small swappable modules, batched over [tasks, components] (SPEC §6)."""

from .algorithm import IterationInfo, SemtruxState, run_semtrux, semtrux_step
from .component_update import TrustRegionResult, trust_region_update
from .config import VARIANTS, SemtruxConfig
from .ng_estimation import NGEstimate, stein_estimate
from .sample_selection import SampleBuffer, SampleSet, draw_fresh
from .stepsize import adapt_stepsize
from .weight_update import update_weights

__all__ = [
    "VARIANTS",
    "IterationInfo",
    "NGEstimate",
    "SampleBuffer",
    "SampleSet",
    "SemtruxConfig",
    "SemtruxState",
    "TrustRegionResult",
    "adapt_stepsize",
    "draw_fresh",
    "run_semtrux",
    "semtrux_step",
    "stein_estimate",
    "trust_region_update",
    "update_weights",
]
