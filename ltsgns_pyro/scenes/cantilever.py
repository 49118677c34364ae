"""Cantilever bending check of the 3D elements against Euler–Bernoulli beam theory (docs/spec.md §1, locking).

A strip of the tissue's discretisation (length ``L = 0.1`` along y, thickness ``t`` along z: 5 mm by default, width
one in-plane cell) is clamped at ``y = 0`` (all nodes there fixed) and loaded by its own weight along
−z with the lumped mass of the scene. The small-strain static tip deflection (mean over the tip nodes)
is divided by the beam value ``q L⁴ / (8 E I)`` with ``q`` the load per length and ``I = b t³ / 12``:
1 is exact, values well below 1 mean locking. A narrow strip (``b ≈ 2 t``) bends nearly with ``E`` (little
anticlastic stiffening) for ν ≥ 0; at ν = −0.9 it is still partly plate-like (ratio about 0.3, towards the
``1 − ν² = 0.19`` of a wide plate), so the check uses ν = 0 and 0.49.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.linalg import spsolve

from .elements import element_model
from .mesh import tet_slab, tet_slab_p2
from .system import Pattern

LENGTH, THICK, CELLS_LONG = 0.1, 0.005, 9


def cantilever_ratio(nu: float, refine: int = 1, cells_thick: int = 2, element: str = "p2",
                     youngs_modulus: float = 1e4, thickness: float = THICK) -> float:
    """Tip deflection / beam theory for the strip with ``refine ×`` the tissue's in-length resolution.

    ``element="p2"``: the tissue's quadratic tets (``CELLS_LONG · refine`` cells along the length,
    ``cells_thick`` through the thickness); ``element="p1"``: linear Kuhn tets with the same node spacing
    (``2 · CELLS_LONG · refine + 1`` nodes along, ``2`` node layers: the earlier tissue slab). ``thickness``:
    the strip's (default the thin 5 mm strip, where locking is strongest; the tissue flap is ``tissue.THICKNESS``).
    """
    cy = CELLS_LONG * refine
    width = LENGTH / cy
    if element == "p2":
        nodes, cells = tet_slab_p2(1, cy, cells_thick, width, LENGTH, thickness)
    elif element == "p1":
        nodes, cells = tet_slab(2, 2 * cy + 1, width / 2, LENGTH, thickness)
    else:
        raise ValueError(f"cantilever_ratio: element must be 'p1' or 'p2', got {element!r}")
    model = element_model(nodes, cells, youngs_modulus, nu)
    n = nodes.shape[0]
    pat = Pattern(model.cells, n, 3)
    K = pat.matrix(pat.assemble(model.stiffness_blocks(None))).tocsc()
    mass = np.bincount(model.cells.ravel(), weights=(model.volume[:, None] * model.lumped_mass_shares()).ravel(),
                       minlength=n)
    f = np.zeros((n, 3))
    f[:, 2] = -mass
    fixed = np.flatnonzero(nodes[:, 1] < 1e-12)
    mask = np.ones(3 * n, dtype=bool)
    mask[(fixed[:, None] * 3 + np.arange(3)).ravel()] = False
    free = np.flatnonzero(mask)
    u = np.zeros(3 * n)
    u[free] = spsolve(K[free][:, free], f.ravel()[free])
    tip = nodes[:, 1] > LENGTH * (1 - 1e-12)
    deflection = -u.reshape(n, 3)[tip, 2].mean()
    b = nodes[:, 0].max() - nodes[:, 0].min()
    q = mass.sum() / LENGTH
    return float(deflection / (q * LENGTH**4 / (8.0 * youngs_modulus * b * thickness**3 / 12.0)))
