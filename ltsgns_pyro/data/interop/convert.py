"""Conversion between the reference code's pickles and this project's HDF5 files (``docs/interop.md``).

The reference format (the paper's code and GGNS, on whose data sets the paper is built): one pickle per split,
``{name}_{train,val,test}.pkl`` (GGNS names the validation split ``eval``), each a list of per-trajectory dicts
of per-step position lists, index arrays (edges in both directions), the point clouds and ``poisson_ratio``.
:data:`LAYOUTS` lists the keys per task family.
"""

from __future__ import annotations

import json
import os
import pickle
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ltsgns_pyro.data.hdf5 import (
    IMPORTED_VERSION,
    DatasetError,
    Normalization,
    TrajectoryFile,
    chunk_shape,
    write_trajectories,
)
from ltsgns_pyro.data.interop.safe_pickle import safe_load
from ltsgns_pyro.data.pointcloud import sample_point_cloud
from ltsgns_pyro.families import family
from ltsgns_pyro.scenes.mesh import edges_from_cells
from ltsgns_pyro.scenes.plate import PLATE_E
from ltsgns_pyro.scenes.tissue import tissue_youngs_modulus
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.seeding import Stream, stream_seed

SPLITS = ("train", "val", "test")
#: file suffixes accepted per split, in order of preference
SPLIT_SUFFIXES = {"train": ("train",), "val": ("val", "eval"), "test": ("test",)}
NU_KEY = "poisson_ratio"
#: per-trajectory key of this project's exports: what the reference format has no place for (seed, E, scene
#: parameters, file attributes), so that a round trip restores it; the reference loaders ignore the key
META_KEY = "ltsgns"
SOURCE_FORMAT = "reference-pickle"


class InteropError(ValueError):
    """A reference-format file is missing, malformed or inconsistent; the message names file, trajectory, key."""


@dataclass(frozen=True)
class ReferenceLayout:
    """The keys of one task family's trajectory dicts in the reference format.

    Attributes:
        name: the data set's file prefix (``{name}_{split}.pkl``).
        mesh, edges, faces: per-step mesh positions ``T+1 × [N, D]``, edges ``[E, 2]`` (both directions),
            triangles ``[F, 3]``.
        kinematic: per-step collider / gripper positions (``T+1 × [M, D]``; a gripper may give ``[D]``).
        collider_edges, collider_faces: the collider's edges and triangles (plate), or None.
        points, colors: per-step point clouds ``T+1 × [P_t, D]`` and their colours (plate), or None.
        visual_prefixes, visual_keys: known keys this project does not store (visual-only meshes of the test
            split, the grasping position); reported and ignored like unknown keys.
    """

    name: str
    mesh: str
    edges: str
    faces: str
    kinematic: str
    collider_edges: str | None
    collider_faces: str | None
    points: str
    colors: str | None
    visual_prefixes: tuple[str, ...] = ()
    visual_keys: tuple[str, ...] = ()

    @property
    def required(self) -> tuple[str, ...]:
        """Keys every trajectory dict must have."""
        return tuple(k for k in (self.mesh, self.edges, self.faces, self.kinematic, self.collider_faces, NU_KEY)
                     if k is not None)

    @property
    def known(self) -> set[str]:
        """Keys this code reads (point clouds and the collider edges are optional)."""
        return {*self.required, self.points, META_KEY} | {k for k in (self.collider_edges, self.colors) if k}

    def is_visual(self, key: str) -> bool:
        """A known key of the reference format that is not stored here."""
        return key in self.visual_keys or key.startswith(self.visual_prefixes)


LAYOUTS: dict[str, ReferenceLayout] = {
    "plate": ReferenceLayout(
        name="deformable_plate", mesh="nodes_grid", edges="edge_index_grid", faces="triangles_grid",
        kinematic="nodes_collider", collider_edges="edge_index_collider", collider_faces="triangles_collider",
        points="pcd_points", colors="pcd_colors",
    ),
    "tissue": ReferenceLayout(
        name="tissue_manipulation", mesh="tissue_mesh_positions", edges="tissue_mesh_edges",
        faces="tissue_mesh_triangles", kinematic="gripper_position", collider_edges=None, collider_faces=None,
        points="tissue_pcd_points", colors=None, visual_prefixes=("gripper_mesh_", "liver_mesh_"),
        visual_keys=("grasping_position",),
    ),
}


def layout(task: str) -> ReferenceLayout:
    """The :class:`ReferenceLayout` of ``task``; ``ValueError`` naming the supported tasks otherwise."""
    family(task)
    if task not in LAYOUTS:
        raise ValueError(f"task {task!r} has no reference pickle layout; supported: {', '.join(sorted(LAYOUTS))}")
    return LAYOUTS[task]


@dataclass(frozen=True)
class PointClouds:
    """The per-step point clouds of one trajectory, concatenated: frame ``t`` is
    ``points[offsets[t]:offsets[t + 1]]`` (world units); ``colors`` ``[P, C]`` or None."""

    points: np.ndarray
    offsets: np.ndarray
    colors: np.ndarray | None = None

    @classmethod
    def from_frames(cls, frames: Sequence[np.ndarray], colors: Sequence[np.ndarray] | None = None) -> PointClouds:
        """From per-step arrays ``[P_t, D]`` (and colours ``[P_t, C]``)."""
        offsets = np.concatenate([[0], np.cumsum([len(p) for p in frames])]).astype(np.int64)
        pts = np.concatenate(frames).astype(np.float64)
        cols = None if colors is None else np.concatenate(colors).astype(np.float64)
        return cls(pts, offsets, cols)

    def frames(self) -> list[np.ndarray]:
        """The per-step point arrays."""
        return [self.points[a:b] for a, b in zip(self.offsets[:-1], self.offsets[1:], strict=True)]

    def color_frames(self) -> list[np.ndarray] | None:
        """The per-step colour arrays, or None."""
        if self.colors is None:
            return None
        return [self.colors[a:b] for a, b in zip(self.offsets[:-1], self.offsets[1:], strict=True)]

    def truncated(self, frames: int) -> PointClouds:
        """The first ``frames`` frames."""
        end = int(self.offsets[frames])
        return PointClouds(self.points[:end], self.offsets[: frames + 1],
                           None if self.colors is None else self.colors[:end])


@dataclass
class ImportReport:
    """What :func:`import_pickles` did: written files, sources, keys it ignored, truncation and warnings.

    ``ignored_keys``: per split, every key not stored (``unknown_keys``: those the reference layout does not
    name either; the others are its visual-only keys)."""

    paths: dict[str, Path]
    sources: dict[str, Path]
    counts: dict[str, int]
    ignored_keys: dict[str, list[str]]
    unknown_keys: dict[str, list[str]]
    truncated_to: int | None = None
    warnings: list[str] = field(default_factory=list)


# --- reading and checking one trajectory dict -----------------------------------------------------------

class _Where:
    """The place an error names: file, trajectory index, key."""

    def __init__(self, path: Path, index: int) -> None:
        self.path, self.index = path, index

    def error(self, key: str, message: str) -> InteropError:
        return InteropError(f"{self.path.name}: trajectory {self.index}, key {key!r}: {message}")


def _numeric(value: Any, where: _Where, key: str, kind: str) -> np.ndarray:
    """``value`` as a numpy array of ``kind`` (``"f"``: real numbers, ``"i"``: integers)."""
    try:
        arr = np.asarray(value)
    except ValueError as e:  # ragged nested sequences
        raise where.error(key, f"not a rectangular array ({e})") from None
    if kind == "i":
        if arr.dtype.kind not in "iu":
            raise where.error(key, f"expected an integer array, got dtype {arr.dtype}")
        return arr.astype(np.int64)
    if arr.dtype.kind not in "fiub":
        raise where.error(key, f"expected real numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise where.error(key, f"contains NaN or Inf (first at index {tuple(int(b) for b in bad)})")
    return arr


def _frames(value: Any, where: _Where, key: str, dim: int, single_point: bool = False) -> np.ndarray:
    """Per-step positions (a list of ``[K, D]`` arrays or one ``[T+1, K, D]`` array) as ``[T+1, K, D]``;
    ``single_point``: steps may also be ``[D]`` (one gripper point)."""
    if isinstance(value, np.ndarray) and value.dtype != object:
        arr = _numeric(value, where, key, "f")
    else:
        if not isinstance(value, (list, tuple, np.ndarray)) or len(value) == 0:
            raise where.error(key, f"expected a non-empty per-step sequence, got {type(value).__name__}")
        steps = [_numeric(v, where, f"{key}[{t}]", "f") for t, v in enumerate(value)]
        for t, s in enumerate(steps):
            if s.shape != steps[0].shape:
                raise where.error(key, f"step {t} has shape {s.shape}, step 0 has {steps[0].shape}")
        arr = np.stack(steps)
    if single_point and arr.ndim == 2:
        arr = arr[:, None, :]
    if arr.ndim != 3 or arr.shape[2] != dim or arr.shape[1] == 0:
        want = f"T+1 × [K, {dim}]" + (f" or T+1 × [{dim}]" if single_point else "")
        raise where.error(key, f"expected {want} positions, got shape {arr.shape}")
    return arr


def _indices(value: Any, where: _Where, key: str, width: int, count: int, of: str) -> np.ndarray:
    arr = _numeric(value, where, key, "i")
    if arr.ndim != 2 or arr.shape[1] != width:
        raise where.error(key, f"expected [*, {width}] indices, got shape {arr.shape}")
    if arr.size and (arr.min() < 0 or arr.max() >= count):
        raise where.error(key, f"indices must lie in [0, {count}) ({of}), got [{arr.min()}, {arr.max()}]")
    return arr


def _poisson(value: Any, where: _Where) -> float:
    arr = np.asarray(value)
    if arr.size != 1 or arr.dtype.kind not in "fiu":
        raise where.error(NU_KEY, f"expected one number, got {type(value).__name__} of shape {arr.shape}")
    nu = float(arr.reshape(()))
    if not np.isfinite(nu) or not -1.0 < nu < 0.5:
        raise where.error(NU_KEY, f"ν = {nu} is not a Poisson's ratio of an isotropic material (-1 < ν < 0.5)")
    return nu


def _clouds(raw: Mapping[str, Any], lay: ReferenceLayout, where: _Where, frames: int, dim: int) -> PointClouds | None:
    if lay.points not in raw:
        return None
    pts = raw[lay.points]
    if not isinstance(pts, (list, tuple, np.ndarray)) or len(pts) != frames:
        n = len(pts) if isinstance(pts, (list, tuple, np.ndarray)) else type(pts).__name__
        raise where.error(lay.points, f"expected one point cloud per step ({frames}), got {n}")
    steps = [_numeric(p, where, f"{lay.points}[{t}]", "f") for t, p in enumerate(pts)]
    for t, p in enumerate(steps):
        if p.ndim != 2 or p.shape[1] != dim:
            raise where.error(lay.points, f"step {t}: expected [P, {dim}] points, got shape {p.shape}")
    colors = None
    if lay.colors is not None and lay.colors in raw:
        cols = raw[lay.colors]
        if not isinstance(cols, (list, tuple, np.ndarray)) or len(cols) != frames:
            raise where.error(lay.colors, f"expected one colour array per step ({frames})")
        colors = [_numeric(c, where, f"{lay.colors}[{t}]", "f") for t, c in enumerate(cols)]
        for t, (c, p) in enumerate(zip(colors, steps, strict=True)):
            if c.ndim != 2 or c.shape[0] != p.shape[0] or c.shape[1] != colors[0].shape[1]:
                raise where.error(lay.colors, f"step {t}: colours of shape {c.shape} for {p.shape[0]} points")
    return PointClouds.from_frames(steps, colors)


def _meta(raw: Mapping[str, Any], where: _Where) -> dict[str, Any] | None:
    meta = raw.get(META_KEY)
    if meta is None:
        return None
    ok = (isinstance(meta, dict) and isinstance(meta.get("seed"), int) and isinstance(meta.get("youngs_modulus"), float)
          and isinstance(meta.get("params"), dict) and isinstance(meta.get("file"), dict)
          and all(isinstance(k, str) and isinstance(v, (int, float, str)) for k, v in meta["params"].items()))
    f = meta.get("file") if ok else None
    ok = ok and isinstance(f.get("base_seed"), int) and isinstance(f.get("nu_mode"), str) and isinstance(
        f.get("generator_version"), str) and isinstance(f.get("rejected_seeds"), list) and all(
        isinstance(x, int) for x in f["rejected_seeds"])
    if not ok:
        raise where.error(META_KEY, "malformed (expected seed, youngs_modulus, params and file entries as "
                          "export-pickles writes them)")
    return meta


@dataclass
class _Record:
    """One imported trajectory before the prescribed mask and the file attributes are settled."""

    traj: Trajectory
    clouds: PointClouds | None
    meta: dict[str, Any] | None


def _read_trajectory(raw: Any, task: str, where: _Where) -> _Record:
    lay, fam = LAYOUTS[task], family(task)
    if not isinstance(raw, dict):
        raise InteropError(f"{where.path.name}: trajectory {where.index}: expected a dict, got {type(raw).__name__}")
    missing = [k for k in lay.required if k not in raw]
    if missing:
        other = [t for t, lo in LAYOUTS.items() if t != task and lo.mesh in raw]
        hint = f"; its keys are those of a {other[0]!r} trajectory: wrong --task?" if other else ""
        raise InteropError(f"{where.path.name}: trajectory {where.index}: missing keys {missing} (a {task} "
                           f"trajectory of the reference format has {list(lay.required)}){hint}")
    mesh = _frames(raw[lay.mesh], where, lay.mesh, fam.dim)
    if len(mesh) < 2:
        raise where.error(lay.mesh, f"a trajectory needs at least two steps, got {len(mesh)}")
    kin = _frames(raw[lay.kinematic], where, lay.kinematic, fam.dim, single_point=True)
    if len(kin) != len(mesh):
        raise where.error(lay.kinematic, f"{len(kin)} steps, but {lay.mesh!r} has {len(mesh)}")
    n, m = mesh.shape[1], kin.shape[1]
    edges = _indices(raw[lay.edges], where, lay.edges, 2, n, f"{n} mesh nodes")
    if (edges[:, 0] == edges[:, 1]).any():
        raise where.error(lay.edges, "contains self-loops")
    faces = _indices(raw[lay.faces], where, lay.faces, 3, n, f"{n} mesh nodes")
    collider_faces = np.zeros((0, 3), np.int64)
    if lay.collider_faces is not None:
        collider_faces = _indices(raw[lay.collider_faces], where, lay.collider_faces, 3, m, f"{m} collider nodes")
    if lay.collider_edges is not None and lay.collider_edges in raw:  # checked, not stored (faces give them)
        _indices(raw[lay.collider_edges], where, lay.collider_edges, 2, m, f"{m} collider nodes")
    nu = _poisson(raw[NU_KEY], where)
    meta = _meta(raw, where)
    youngs = meta["youngs_modulus"] if meta else (PLATE_E if task == "plate" else tissue_youngs_modulus(nu))
    traj = Trajectory(
        task=task, mesh_pos=mesh, faces=faces, edges=np.unique(np.sort(edges, axis=1), axis=0), collider_pos=kin,
        collider_faces=collider_faces, poisson_ratio=nu, youngs_modulus=float(youngs),
        seed=int(meta["seed"]) if meta else -1, params=dict(meta["params"]) if meta else {},
    )
    return _Record(traj, _clouds(raw, lay, where, len(mesh), fam.dim), meta)


# --- the prescribed-node mask -------------------------------------------------------------------------------

def _tolerance(mesh: np.ndarray, rel_tol: float) -> float:
    x0 = mesh[0]
    return rel_tol * max(float(np.abs(x0).max()), float(np.ptp(x0, axis=0).max()), 1e-12)


def prescribed_mask(tr: Trajectory, rel_tol: float = 1e-6) -> tuple[np.ndarray, str | None]:
    """The prescribed-node mask of an imported trajectory, derived from its positions, and a warning or None.

    Plate: the bottom row (frame-0 ``y`` within the tolerance of the lowest). Tissue: the nodes that never move
    plus the nodes that follow the gripper (displacement equal to the gripper's at every step); the tolerance
    is ``rel_tol`` times the size of the frame-0 mesh (its extent or largest coordinate).
    """
    tol = _tolerance(tr.mesh_pos, rel_tol)
    disp = tr.mesh_pos - tr.mesh_pos[:1]  # [T+1, N, D]
    moved = np.linalg.norm(disp, axis=2).max(0)  # [N] largest displacement of each node
    if tr.task == "plate":
        y = tr.mesh_pos[0, :, 1]
        bottom = y <= y.min() + tol
        worst = float(moved[bottom].max())
        return bottom, None if worst <= tol else f"a bottom-row node moves by {worst:.3g} (not fixed?)"
    fixed = moved <= tol
    grip = tr.collider_pos - tr.collider_pos[:1]  # [T+1, M, D]
    if np.linalg.norm(grip, axis=2).max() <= tol:
        return fixed, "the gripper never moves: only the nodes that never move are prescribed"
    error = np.min([np.linalg.norm(disp - grip[:, j : j + 1], axis=2).max(0) for j in range(grip.shape[1])], axis=0)
    follows = error <= tol
    if follows.any():
        return fixed | follows, None
    best = int(np.argmin(error))
    return fixed, (f"no node follows the gripper within {tol:.3g} (closest: node {best}, off by up to "
                   f"{error[best]:.3g}; a larger tolerance would take it): only the nodes that never move are "
                   "prescribed")


# --- import -------------------------------------------------------------------------------------------------

def _check_name(name: str) -> str:
    if not name or os.sep in name or "/" in name or name.startswith("."):
        raise ValueError(f"name: a data-set name is a plain file prefix, got {name!r}")
    return name


def split_files(format_dir: str | os.PathLike, task: str, name: str | None = None) -> dict[str, Path]:
    """The pickles of the three splits in ``format_dir``: ``{name}_{train,val,test}.pkl`` (``eval`` accepted
    for ``val``). ``name`` defaults to the family's data-set name, or the one prefix with a ``_train.pkl``."""
    d = Path(format_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such folder")
    if name is not None:
        _check_name(name)
    else:
        default = layout(task).name
        prefixes = sorted(p.name[: -len("_train.pkl")] for p in d.glob("*_train.pkl"))
        if default in prefixes or not prefixes:
            name = default
        elif len(prefixes) == 1:
            name = prefixes[0]
        else:
            raise InteropError(f"{d}: several data sets ({', '.join(prefixes)}); choose one with --name")
    out: dict[str, Path] = {}
    for split in SPLITS:
        found = [d / f"{name}_{s}.pkl" for s in SPLIT_SUFFIXES[split] if (d / f"{name}_{s}.pkl").is_file()]
        if not found:
            want = " or ".join(f"{name}_{s}.pkl" for s in SPLIT_SUFFIXES[split])
            raise FileNotFoundError(f"{d}: no {split} split ({want})")
        if len(found) > 1:
            raise InteropError(f"{d}: both {found[0].name} and {found[1].name}: which is the {split} split?")
        out[split] = found[0]
    return out


def _read_split(path: Path, task: str) -> tuple[list[_Record], list[str], str]:
    data, sha = safe_load(path)
    if not isinstance(data, (list, tuple)):
        raise InteropError(f"{path.name}: expected a list of trajectory dicts, got {type(data).__name__}")
    records = [_read_trajectory(raw, task, _Where(path, i)) for i, raw in enumerate(data)]
    keys = sorted({k for raw in data for k in raw if isinstance(k, str)})
    bad = sorted({repr(k) for raw in data for k in raw if not isinstance(k, str)})
    if bad:
        raise InteropError(f"{path.name}: non-string keys {bad}")
    return records, keys, sha


def _file_attrs(records: list[_Record], others: list[_Record]) -> dict[str, Any]:
    """``base_seed``, ``nu_mode``, ``generator_version``, ``rejected_seeds`` restored from this project's
    export when every trajectory of the split carries the same file entry (an empty split: when the entries of
    ``others``, all trajectories, agree on all but the rejected draws, of which it has none), else the values
    of imported data."""
    pool = records or others
    files = [r.meta["file"] for r in pool if r.meta]
    if pool and len(files) == len(pool):
        f = files[0]
        shared = ("base_seed", "nu_mode", "generator_version")
        if all(g == f if records else all(g[k] == f[k] for k in shared) for g in files):
            return {**{k: f[k] for k in shared}, "rejected_seeds": list(f["rejected_seeds"]) if records else []}
    return {"base_seed": -1, "nu_mode": "imported", "generator_version": IMPORTED_VERSION, "rejected_seeds": []}


def _make_folder(folder: Path) -> bool:
    """Create ``folder`` (and its parents) if needed; True if this call created it."""
    existed = folder.is_dir()
    folder.mkdir(parents=True, exist_ok=True)
    return not existed


def _remove_partial(paths: Iterable[Path], created: Path | None) -> None:
    """Remove the temporary files a write left (none after a success), and ``created``, the folder the write
    made, if nothing else is in it."""
    for p in paths:
        if p.exists():
            p.unlink()
    if created is not None and not any(created.iterdir()):
        created.rmdir()


def _write_clouds(path: Path, clouds: Sequence[PointClouds | None]) -> None:
    with h5py.File(path, "r+") as f:
        for i, pc in enumerate(clouds):
            if pc is None:
                continue
            g = f[f"traj_{i:05d}"]
            for name, arr in (("point_cloud", pc.points), ("point_cloud_offsets", pc.offsets),
                              ("point_cloud_colors", pc.colors)):
                if arr is not None:
                    g.create_dataset(name, data=arr, chunks=chunk_shape(arr.shape, arr.dtype.itemsize))


def import_pickles(
    format_dir: str | os.PathLike,
    task: str,
    out_dir: str | os.PathLike,
    *,
    name: str | None = None,
    truncate: bool = False,
    rel_tol: float = 1e-6,
) -> ImportReport:
    """Convert reference-format pickles into ``out_dir/{task}_{train,val,test}.h5`` (see ``docs/interop.md``).

    Every file is read with the restricted unpickler (:func:`~ltsgns_pyro.data.interop.safe_pickle.safe_load`)
    and every trajectory checked (shapes, NaN/Inf, ν, index ranges; errors name file, trajectory and key)
    before anything is written; the three files are then written to temporary names and renamed, so a
    refused or failed import leaves no output file. The normalisation is fitted on the training split (on all
    splits if it is empty), the prescribed-node mask derived from the positions (:func:`prescribed_mask`),
    point clouds stored when present (``point_cloud``, ``point_cloud_offsets``, ``point_cloud_colors``), and
    each file records its source (path, SHA-256, the keys it had, the keys ignored). Trajectories of different
    lengths are refused unless ``truncate``, which cuts all of them to the shortest.
    """
    lay = layout(task)
    sources = split_files(format_dir, task, name)
    records: dict[str, list[_Record]] = {}
    keys: dict[str, list[str]] = {}
    shas: dict[str, str] = {}
    for split, path in sources.items():
        records[split], keys[split], shas[split] = _read_split(path, task)
    ignored = {s: [k for k in keys[s] if k not in lay.known] for s in SPLITS}
    report = ImportReport(paths={}, sources=sources, counts={s: len(records[s]) for s in SPLITS},
                          ignored_keys=ignored,
                          unknown_keys={s: [k for k in ignored[s] if not lay.is_visual(k)] for s in SPLITS})
    lengths = sorted({r.traj.num_steps for rs in records.values() for r in rs})
    if len(lengths) > 1:
        if not truncate:
            where = [(r.traj.num_steps, f"{sources[s].name} trajectory {i}")
                     for s in SPLITS for i, r in enumerate(records[s])]
            seen = "; ".join(f"{t} steps: {sum(1 for u, _ in where if u == t)} (first: "
                             f"{next(w for u, w in where if u == t)})" for t in lengths)
            raise InteropError(f"trajectories of different lengths ({', '.join(map(str, lengths))} steps; {seen}): "
                               f"one data set needs one length; pass --truncate (truncate=True) to cut all to "
                               f"{lengths[0]}")
        t = lengths[0]
        report.truncated_to = t
        for rs in records.values():
            for r in rs:
                tr = r.traj
                r.traj = replace(tr, mesh_pos=tr.mesh_pos[: t + 1], collider_pos=tr.collider_pos[: t + 1])
                r.clouds = None if r.clouds is None else r.clouds.truncated(t + 1)
    for s in SPLITS:
        for i, r in enumerate(records[s]):
            mask, warning = prescribed_mask(r.traj, rel_tol)
            r.traj = replace(r.traj, prescribed=mask)
            if warning:
                report.warnings.append(f"{sources[s].name} trajectory {i}: {warning}")
    train = [r.traj for r in records["train"]] or [r.traj for rs in records.values() for r in rs]
    if not train:
        raise InteropError(f"{Path(format_dir)}: all three splits are empty")
    norm = Normalization.fit(train)
    out = Path(out_dir)
    created = _make_folder(out)
    partial: dict[str, Path] = {}
    try:
        for split in SPLITS:
            fattrs = _file_attrs(records[split], [r for rs in records.values() for r in rs])
            provenance = {
                "generator_version": fattrs["generator_version"],  # replaces the one write_trajectories sets
                "source_format": SOURCE_FORMAT,
                "source_file": str(sources[split].resolve()),
                "source_sha256": shas[split],
                "source_keys": json.dumps(keys[split]),
                "source_ignored_keys": json.dumps(ignored[split]),
                "source_truncated_to": -1 if report.truncated_to is None else int(report.truncated_to),
            }
            fd, tmp = tempfile.mkstemp(prefix=f".{task}_{split}.h5.", suffix=".importing", dir=out)
            os.close(fd)
            partial[split] = Path(tmp)
            write_trajectories(
                partial[split], [r.traj for r in records[split]], task=task, split=split, normalization=norm,
                base_seed=fattrs["base_seed"], nu_mode=fattrs["nu_mode"], rejected_seeds=fattrs["rejected_seeds"],
                extra_attrs=provenance,
            )
            _write_clouds(partial[split], [r.clouds for r in records[split]])
        for split in SPLITS:
            report.paths[split] = out / f"{task}_{split}.h5"
            os.replace(partial[split], report.paths[split])
    finally:
        _remove_partial(partial.values(), out if created else None)
    return report


# --- export -------------------------------------------------------------------------------------------------

class _PortablePickler(pickle.Pickler):
    """Writes numpy arrays as ``numpy.ndarray(shape, dtype, bytearray)``, a form that numpy 1.x and 2.x both
    read (numpy 2's own pickles name ``numpy._core``, which numpy 1.x lacks); the arrays are writable."""

    def reducer_override(self, obj: Any) -> Any:
        if type(obj) is np.ndarray and obj.dtype.kind in "biufc":
            a = np.ascontiguousarray(obj)
            return np.ndarray, (a.shape, a.dtype.str, bytearray(a.tobytes()))
        return NotImplemented


def _both_directions(edges: np.ndarray) -> np.ndarray:
    return np.concatenate([edges, edges[:, ::-1]]).astype(np.int64)


def _stored_clouds(g: h5py.Group, frames: int) -> PointClouds | None:
    """The point clouds an import stored in trajectory group ``g`` (``frames`` = T+1), or None."""
    if "point_cloud" not in g:
        return None
    pc = PointClouds(g["point_cloud"][()], g["point_cloud_offsets"][()],
                     g["point_cloud_colors"][()] if "point_cloud_colors" in g else None)
    off = pc.offsets
    if off.shape != (frames + 1,) or off[0] != 0 or off[-1] != len(pc.points) or (np.diff(off) < 0).any() or (
            pc.colors is not None and len(pc.colors) != len(pc.points)):
        raise DatasetError(f"{g.file.filename}: group {g.name}: point_cloud_offsets do not match the "
                           f"{frames} frames or the {len(pc.points)} points")
    return pc


def _sampled_clouds(tr: Trajectory, index: int, seed: int, with_colors: bool) -> PointClouds:
    """Point clouds drawn by the project's sampler in world units (keys ``(seed, CLOUD, -1, index, frame)``);
    the colours, which the sampler has none of, are zeros ``[P, 3]``."""
    fam = family(tr.task)
    frames = []
    for t in range(tr.num_steps + 1):
        kw: dict[str, Any] = {}
        if fam.collider_occludes:
            c = tr.collider_pos[t]
            kw = dict(collider_center=c[0], collider_radius=float(np.linalg.norm(c - c[0], axis=1).max()))
        frames.append(sample_point_cloud(tr.mesh_pos[t], tr.faces, num_points=fam.points_per_cloud,
                                         seed=stream_seed(seed, Stream.CLOUD, -1, index, t), **kw))
    colors = [np.zeros((len(p), 3)) for p in frames] if with_colors else None
    return PointClouds.from_frames(frames, colors)


def _trajectory_dict(tr: Trajectory, clouds: PointClouds | None, file_meta: dict[str, Any] | None) -> dict[str, Any]:
    lay = LAYOUTS[tr.task]
    d: dict[str, Any] = {
        lay.mesh: [np.array(x) for x in tr.mesh_pos],
        lay.edges: _both_directions(tr.edges),
        lay.faces: tr.faces.astype(np.int64),
        lay.kinematic: [np.array(x) for x in tr.collider_pos],
    }
    if lay.collider_faces is not None:
        d[lay.collider_faces] = tr.collider_faces.astype(np.int64)
    if lay.collider_edges is not None:
        d[lay.collider_edges] = _both_directions(edges_from_cells(tr.collider_faces))
    if clouds is not None:
        d[lay.points] = clouds.frames()
        if lay.colors is not None:  # the reference loader reads colours with the points: zeros if none stored
            d[lay.colors] = clouds.color_frames() or [np.zeros((len(p), 3)) for p in clouds.frames()]
    d[NU_KEY] = float(tr.poisson_ratio)
    if file_meta is not None:
        d[META_KEY] = {"seed": int(tr.seed), "youngs_modulus": float(tr.youngs_modulus), "params": dict(tr.params),
                       "file": file_meta}
    return d


def export_pickles(
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    task: str | None = None,
    name: str | None = None,
    val_name: str = "val",
    point_clouds: bool = True,
    seed: int = 0,
    metadata: bool = True,
) -> dict[str, Path]:
    """Write ``data_dir/{task}_{train,val,test}.h5`` as reference-format pickles ``out_dir/{name}_{split}.pkl``.

    Positions in world units, edges in both directions, collider faces and edges (plate), ν as stored, and the
    point clouds: those stored in the file (an imported data set), else drawn by the project's sampler with
    the family's points per cloud (``point_clouds=False``: none). ``val_name="eval"`` names the validation
    file as GGNS does. Each trajectory also carries :data:`META_KEY` (seed, E, scene parameters, file
    attributes), which the reference loaders do not read and :func:`import_pickles` restores
    (``metadata=False``: left out). Files are written to temporary names and renamed once all three are
    complete.
    """
    d = Path(data_dir)
    if task is None:
        tasks = sorted({p.name[: -len("_train.h5")] for p in d.glob("*_train.h5")} & set(LAYOUTS))
        if len(tasks) != 1:
            raise FileNotFoundError(f"{d}: expected the files of one task ({'/'.join(sorted(LAYOUTS))}), found "
                                    f"{tasks or 'none'}; give the task")
        task = tasks[0]
    lay = layout(task)
    if val_name not in SPLIT_SUFFIXES["val"]:
        raise ValueError(f"val_name: expected one of {SPLIT_SUFFIXES['val']}, got {val_name!r}")
    name = _check_name(name or lay.name)
    payload: dict[str, list[dict[str, Any]]] = {}
    for split in SPLITS:
        f = TrajectoryFile(d / f"{task}_{split}.h5", normalized=False)
        if f.task != task:
            raise ValueError(f"{f.path}: a {f.task!r} file where a {task!r} one is expected")
        file_meta = {"base_seed": int(f.attrs["base_seed"]), "nu_mode": str(f.attrs["nu_mode"]),
                     "generator_version": str(f.attrs.get("generator_version", family(task).generator_version)),
                     "rejected_seeds": [int(s) for s in np.asarray(f.attrs.get("rejected_seeds", [])).ravel()]}
        items = []
        with h5py.File(f.path, "r") as h:
            for i in range(len(f)):
                tr = f.read(i, h)
                clouds = _stored_clouds(h[f"traj_{i:05d}"], tr.num_steps + 1)
                if clouds is None and point_clouds:
                    clouds = _sampled_clouds(tr, i, seed, lay.colors is not None)
                items.append(_trajectory_dict(tr, clouds if point_clouds else None, file_meta if metadata else None))
        payload[split] = items
    out = Path(out_dir)
    created = _make_folder(out)
    partial: dict[str, Path] = {}
    paths: dict[str, Path] = {}
    try:
        for split in SPLITS:
            fd, tmp = tempfile.mkstemp(prefix=f".{name}_{split}.pkl.", suffix=".tmp", dir=out)
            partial[split] = Path(tmp)
            with os.fdopen(fd, "wb") as fh:
                _PortablePickler(fh, protocol=4).dump(payload[split])
        for split in SPLITS:
            paths[split] = out / f"{name}_{val_name if split == 'val' else split}.pkl"
            os.replace(partial[split], paths[split])
    finally:
        _remove_partial(partial.values(), out if created else None)
    return paths
