"""Generic inference for Pyro models: GMM guide with SEMTRUX updates, SVI and NUTS comparisons (docs/spec.md §6).

Never imports ``ltsgns_pyro``: any Pyro model with a latent vector site per task works.
"""

from .compare import compare, time_to_threshold
from .gmm import GMM, GMMTable
from .guide import GMMGuide, UpdateResult
from .mcmc import NUTSResult, nuts_posterior
from .metrics import posterior_accuracy
from .semtrux import VARIANTS, NonFiniteTargetError, SemtruxConfig
from .svi import SVI_GUIDES, GradientGMMGuide, SVIRunner
from .target import CallableTarget, GradientTarget, PyroModelTarget, TargetDensity
from .task_guides import TaskFlowGuide, TaskMVNGuide

__all__ = [
    "GMM",
    "SVI_GUIDES",
    "VARIANTS",
    "CallableTarget",
    "GMMGuide",
    "GMMTable",
    "GradientTarget",
    "GradientGMMGuide",
    "NUTSResult",
    "NonFiniteTargetError",
    "PyroModelTarget",
    "SVIRunner",
    "SemtruxConfig",
    "TargetDensity",
    "TaskFlowGuide",
    "TaskMVNGuide",
    "UpdateResult",
    "compare",
    "nuts_posterior",
    "posterior_accuracy",
    "time_to_threshold",
]
