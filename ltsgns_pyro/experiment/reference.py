"""The paper's reference numbers (docs/spec.md §8; SOFA data, so compare orderings and ratios, not absolute values).

Keys: ``(task, method, context_type, C, metric)``; baselines have context type ``"none"`` and ``C = 0``.
"""

from __future__ import annotations

PAPER: dict[tuple[str, str, str, int, str], float] = {}


def _put(task: str, method: str, ctx: str, metric: str, by_c: dict[int, float]) -> None:
    for c, v in by_c.items():
        PAPER[(task, method, ctx, c, metric)] = v


_put("plate", "ltsgns", "mesh", "rollout_mse", {1: 9.96e-4, 5: 2.02e-4, 10: 1.82e-4, 20: 1.74e-4, 30: 1.69e-4})
_put("plate", "ltsgns", "pointcloud", "rollout_mse", {1: 2.59e-3, 5: 1.03e-3, 10: 9.84e-4})
_put("plate", "mgn", "none", "rollout_mse", {0: 6.99e-3})
_put("plate", "mgn-m", "none", "rollout_mse", {0: 1.94e-4})
_put("plate", "mgn-mp", "none", "rollout_mse", {0: 6.20e-3})
_put("plate", "ltsgns", "mesh", "last_step_mse", {1: 1.89e-3, 5: 3.27e-4, 10: 2.69e-4})
_put("plate", "mgn", "none", "last_step_mse", {0: 2.02e-2})
_put("plate", "mgn-m", "none", "last_step_mse", {0: 6.12e-4})
_put("plate", "mgn-mp", "none", "last_step_mse", {0: 1.99e-2})
_put("tissue", "ltsgns", "mesh", "rollout_mse", {1: 4.07e-4, 5: 4.36e-5, 10: 3.33e-5, 20: 2.67e-5, 30: 2.56e-5})
_put("tissue", "mgn", "none", "rollout_mse", {0: 4.69e-4})
_put("tissue", "mgn-m", "none", "rollout_mse", {0: 3.33e-4})
_put("tissue", "mgn-mp", "none", "rollout_mse", {0: 4.12e-4})
_put("tissue", "ltsgns", "mesh", "last_step_mse", {1: 1.47e-3, 5: 8.76e-5, 10: 6.10e-5})
_put("tissue", "mgn", "none", "last_step_mse", {0: 1.32e-3})
