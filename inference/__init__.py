"""Generic inference for Pyro models: GMM guide with SEMTRUX updates, SVI and NUTS comparisons (SPEC §6).

Never imports ``ltsgns_pyro``: any Pyro model with a latent vector site per task works.
"""

from .compare import compare, time_to_threshold
from .gmm import GMM, GMMTable
from .guide import GMMGuide, UpdateResult
from .mcmc import NUTSResult, nuts_posterior
from .metrics import posterior_accuracy
from .semtrux import VARIANTS, SemtruxConfig
from .svi import SVI_GUIDES, GradientGMMGuide, SVIRunner
from .target import CallableTarget, PyroModelTarget, TargetDensity

__all__ = [
    "GMM",
    "SVI_GUIDES",
    "VARIANTS",
    "CallableTarget",
    "GMMGuide",
    "GMMTable",
    "GradientGMMGuide",
    "NUTSResult",
    "PyroModelTarget",
    "SVIRunner",
    "SemtruxConfig",
    "TargetDensity",
    "UpdateResult",
    "compare",
    "nuts_posterior",
    "posterior_accuracy",
    "time_to_threshold",
]
