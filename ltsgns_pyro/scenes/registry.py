"""Effect registry: scenes name their effects, the simulator looks them up here (docs/spec.md §1)."""

from __future__ import annotations

from .contact import DiskContact, SphereContact
from .effects import Effect, Elasticity, FixedNodes, Gravity, KinematicNodes, LumpedMass, RayleighDamping

EFFECTS: dict[str, type[Effect]] = {
    cls.name: cls
    for cls in (Elasticity, LumpedMass, RayleighDamping, Gravity, FixedNodes, KinematicNodes, DiskContact,
                SphereContact)
}


def effect_class(name: str) -> type[Effect]:
    """Look an effect up by name; ``ValueError`` naming it and the known names if it is unknown."""
    try:
        return EFFECTS[name]
    except KeyError:
        raise ValueError(f"unknown effect {name!r}; known effects: {', '.join(sorted(EFFECTS))}") from None
