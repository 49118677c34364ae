"""Pick the element formulation from the cell width (docs/spec.md §1): P1 triangles/tets or P2 (10-node) tets.

:func:`shared_element_model` returns one model per (mesh, material) from a small cache: a simulator builds
the same reference model three times (geometry checks, lumped mass, and elasticity when ``E = 1, ν = 0``),
and every tissue trajectory of a data set has the same mesh, so a generation worker builds the P2 reference
data (``K₀``, gradients) once per material instead of three times per trajectory.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from .elasticity import CorotationalP1
from .quadratic import CorotationalP2


def element_model(nodes: np.ndarray, cells: np.ndarray, youngs_modulus: float,
                  poisson_ratio: float) -> CorotationalP1 | CorotationalP2:
    """:class:`CorotationalP2` for ``[*, 10]`` cells in 3D, else :class:`CorotationalP1` (validates both)."""
    if np.asarray(cells).ndim == 2 and np.asarray(cells).shape[1] == 10:
        return CorotationalP2.build(nodes, cells, youngs_modulus, poisson_ratio)
    return CorotationalP1.build(nodes, cells, youngs_modulus, poisson_ratio)


_CACHE_SIZE = 4  # a tissue P2 model holds ~17 MB (K₀ and its Kronecker form): at most ~70 MB per worker
_models: OrderedDict[tuple, CorotationalP1 | CorotationalP2] = OrderedDict()


def mesh_key(nodes: np.ndarray, cells: np.ndarray) -> tuple:
    """Hashable identity of a mesh (the exact bytes of nodes and cells, with shapes and dtypes)."""
    nodes, cells = np.ascontiguousarray(nodes, dtype=np.float64), np.ascontiguousarray(cells)
    return nodes.shape, cells.shape, str(cells.dtype), nodes.tobytes(), cells.tobytes()


def shared_element_model(nodes: np.ndarray, cells: np.ndarray, youngs_modulus: float,
                         poisson_ratio: float) -> CorotationalP1 | CorotationalP2:
    """:func:`element_model`, cached for the last few (mesh, material) pairs. The model is shared between its
    users and must not be modified (its lazily built products, e.g. the ``K₀`` groups, are shared too)."""
    key = (mesh_key(nodes, cells), float(youngs_modulus), float(poisson_ratio))
    model = _models.get(key)
    if model is None:
        model = element_model(nodes, cells, youngs_modulus, poisson_ratio)
        _models[key] = model
        while len(_models) > _CACHE_SIZE:
            _models.popitem(last=False)
    else:
        _models.move_to_end(key)
    return model
