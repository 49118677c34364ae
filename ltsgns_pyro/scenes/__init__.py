"""Ground-truth FEM simulator: scenes made of declared effects (docs/spec.md §1).

Public API: :class:`Scene` + :class:`EffectSpec` (a scene as data), :func:`simulate` /
:class:`Simulator` (linearly implicit backward Euler over the declared effects only), the effect
registry :data:`EFFECTS`, and the two seeded task generators :func:`generate_plate` and
:func:`generate_tissue`. Which generator belongs to which task family (and the default split sizes) is
recorded one layer up, in ``ltsgns_pyro.families``.
"""

from .contact import DiskContact, SphereContact
from .effects import (
    Effect,
    Elasticity,
    FixedNodes,
    Gravity,
    KinematicNodes,
    LumpedMass,
    RayleighDamping,
)
from .elasticity import CorotationalP1, lame_parameters
from .integrator import SimulationResult, Simulator, simulate
from .plate import build_plate_scene, generate_plate, plate_prescribed, plate_prescribed_for_seed
from .registry import EFFECTS, effect_class
from .scene import EffectSpec, Scene, SimulationError
from .tissue import (
    build_tissue_scene,
    generate_tissue,
    tissue_prescribed,
    tissue_prescribed_for_seed,
    tissue_youngs_modulus,
)
from .trajectory import Trajectory

__all__ = [
    "plate_prescribed",
    "plate_prescribed_for_seed",
    "tissue_prescribed",
    "tissue_prescribed_for_seed",
    "EFFECTS",
    "CorotationalP1", "DiskContact", "Effect", "EffectSpec", "Elasticity", "FixedNodes", "Gravity",
    "KinematicNodes", "LumpedMass", "RayleighDamping", "Scene", "SimulationError", "SimulationResult",
    "Simulator", "SphereContact", "Trajectory",
    "build_plate_scene", "build_tissue_scene", "effect_class", "generate_plate", "generate_tissue",
    "lame_parameters", "simulate", "tissue_youngs_modulus",
]
