"""Pick the element formulation from the cell width (SPEC §1): P1 triangles/tets or P2 (10-node) tets."""

from __future__ import annotations

import numpy as np

from .elasticity import CorotationalP1
from .quadratic import CorotationalP2


def element_model(nodes: np.ndarray, cells: np.ndarray, youngs_modulus: float,
                  poisson_ratio: float) -> CorotationalP1 | CorotationalP2:
    """:class:`CorotationalP2` for ``[*, 10]`` cells in 3D, else :class:`CorotationalP1` (validates both)."""
    if np.asarray(cells).ndim == 2 and np.asarray(cells).shape[1] == 10:
        return CorotationalP2.build(nodes, cells, youngs_modulus, poisson_ratio)
    return CorotationalP1.build(nodes, cells, youngs_modulus, poisson_ratio)
