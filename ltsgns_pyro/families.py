"""One typed registry of task families: everything task-specific lives here (docs/spec.md §0–3).

A :class:`TaskFamily` says how a family's data are generated and stored, how its graphs are connected,
what its point clouds look like and which model settings it uses. Every other module reads these
entries (HDF5 dataset names, graph spec, tasks and point clouds, the model's surface nodes, the CLI), so a
third task family is one new entry in :data:`FAMILIES` (plus its scene generator in ``ltsgns_pyro.scenes``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

from ltsgns_pyro.scenes import generate_plate, generate_tissue, plate_prescribed_for_seed, tissue_prescribed_for_seed
from ltsgns_pyro.scenes.plate import NU_DISCRETE, NU_RANGE
from ltsgns_pyro.scenes.trajectory import Trajectory


@dataclass(frozen=True)
class GraphSettings:
    """How a family's anchor graphs are connected (docs/spec.md §3; read by ``ltsgns_pyro.graph.GraphSpec``).

    Attributes:
        has_collider: the scene has a kinematic object (collider or gripper) that becomes graph nodes.
        collider_edges: connect the kinematic nodes along their own triangles (plate disk).
        radius: kinematic–mesh edges for pairs closer than this (normalised coordinates).
        max_neighbors: at most this many (nearest) mesh nodes per kinematic node.
    """

    has_collider: bool = True
    collider_edges: bool = False
    radius: float = 0.3
    max_neighbors: int = 100


@dataclass(frozen=True)
class TaskFamily:
    """One task family (docs/spec.md §1–5).

    Attributes:
        name: the family's name (``Trajectory.task``, the HDF5 ``task`` attribute, the CLI argument).
        dim: world dimension D.
        generator: ``generator(seed, nu=...) -> Trajectory``, one seeded ground-truth trajectory.
        default_splits: trajectories per split (train, val, test), the paper's sizes.
        kinematic_name: HDF5 dataset name of the kinematic object's positions.
        stores_collider_faces: the kinematic object has triangles worth storing (``collider_faces``).
        graph: graph connectivity, see :class:`GraphSettings`.
        points_per_cloud: points in one point-cloud context frame.
        collider_occludes: in point clouds, the kinematic object (a disk: centre plus rim) hides the outline
            behind it.
        surface: mesh nodes compared with point clouds: ``"outline"`` (boundary nodes of a 2D mesh) or
            ``"all"`` (every recorded node, e.g. a recorded 3D surface).
        sigma: observation noise of the likelihood used for inference.
        nu_range: the range of Poisson's ratio ν in the family's data (``nu="uniform"`` draws from it);
            MGN(M) maps ν from it to [-1, 1].
        model_preset: overrides of ``ltsgns_pyro.model.ModelConfig`` fields for this family.
        prescribed_for_seed: ``seed -> [N] bool`` prescribed-node mask of the scene of ``seed`` (the reader
            derives the mask of data files written before it was stored), or None.
        generator_version: the version of the family's generated data, stored in its files; a change of the
            family's scene or solver that changes its trajectories changes it, and files of another version are
            refused with a message to regenerate (``data.hdf5``).
        accepted_versions: older generator versions whose (schema 2) files are still read, or None for any
            (the plate: its scenes have not changed since its files store their prescribed-node mask).
        nu_discrete: the discrete materials ν of ``nu="discrete"`` (the material-blind reference averages them).
    """

    name: str
    dim: int
    generator: Callable[..., Trajectory]
    default_splits: tuple[int, int, int]
    kinematic_name: str
    stores_collider_faces: bool
    graph: GraphSettings
    points_per_cloud: int
    collider_occludes: bool
    surface: Literal["outline", "all"]
    sigma: float = 0.01
    nu_range: tuple[float, float] = NU_RANGE
    model_preset: Mapping[str, Any] = field(default_factory=dict)
    prescribed_for_seed: Callable[[int], Any] | None = None
    generator_version: str = "1"
    accepted_versions: tuple[str, ...] | None = ()
    nu_discrete: tuple[float, ...] = NU_DISCRETE

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ValueError(f"TaskFamily.dim: expected 2 or 3, got {self.dim}")
        if self.surface not in ("outline", "all"):
            raise ValueError(f"TaskFamily.surface: expected 'outline' or 'all', got {self.surface!r}")
        if len(self.default_splits) != 3 or min(self.default_splits) < 0:
            raise ValueError(f"TaskFamily.default_splits: expected three sizes >= 0, got {self.default_splits}")
        if len(self.nu_range) != 2 or not self.nu_range[0] < self.nu_range[1]:
            raise ValueError(f"TaskFamily.nu_range: expected (low, high) with low < high, got {self.nu_range}")
        if self.points_per_cloud < 1 or self.sigma <= 0:
            raise ValueError(f"TaskFamily {self.name!r}: points_per_cloud and sigma must be positive")
        object.__setattr__(self, "model_preset", MappingProxyType(dict(self.model_preset)))


FAMILIES: dict[str, TaskFamily] = {
    f.name: f
    for f in (
        TaskFamily(
            name="plate",
            dim=2,
            generator=generate_plate,
            default_splits=(675, 135, 135),
            kinematic_name="collider_pos",
            stores_collider_faces=True,
            graph=GraphSettings(has_collider=True, collider_edges=True, radius=0.3),
            points_per_cloud=600,
            collider_occludes=True,
            surface="outline",
            prescribed_for_seed=plate_prescribed_for_seed,
            # 2: seeds from inference.rng.derive_seed; 3: converged contact; 4-6: tissue solver changes (one
            # version for both families then; the plate's scene is that of version 3)
            generator_version="6",
            accepted_versions=None,
        ),
        TaskFamily(
            name="tissue",
            dim=3,
            generator=generate_tissue,
            default_splits=(600, 120, 120),
            kinematic_name="gripper_pos",
            stores_collider_faces=False,
            graph=GraphSettings(has_collider=True, collider_edges=False, radius=0.2),
            points_per_cloud=850,
            collider_occludes=False,
            surface="all",
            model_preset={"decoder_hidden": 256},  # paper App. table / docs/spec.md §4: decoder width 256 for tissue
            prescribed_for_seed=tissue_prescribed_for_seed,
            # 3: P2 tissue; 4-6: faster solvers, positions within the CG tolerance; 7: the well-posed flap
            # (10 mm thick, twice the paper's E, a 1 mm designed bow, settle to a tolerance; scenes/tissue.py)
            generator_version="7",
        ),
    )
}


def family(name: str) -> TaskFamily:
    """The registry entry ``name``; ``ValueError`` naming the known families otherwise."""
    try:
        return FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown task family {name!r}; known families: {', '.join(sorted(FAMILIES))}") from None
