"""HDF5 storage of trajectories (docs/spec.md §2): one file per task and split, atomic writes, strict reads.

File layout (``schema_version`` 2)::

    /                         attrs: format="ltsgns-pyro", schema_version, generator_version, task, split,
                                     base_seed, nu_mode, num_trajectories, norm_center [D], norm_scale,
                                     rejected_seeds (draws the simulator rejected, never stored)
    /traj_00000/mesh_pos      [T+1, N, D] float64, world units
    /traj_00000/faces         [F, 3] int64
    /traj_00000/edges         [E, 2] int64
    /traj_00000/collider_pos  [T+1, M, D] (plate)  or  gripper_pos (tissue): TaskFamily.kinematic_name
    /traj_00000/collider_faces[Fc, 3] int64 (families with TaskFamily.stores_collider_faces: plate)
    /traj_00000/prescribed    [N] uint8: 1 for nodes the simulator prescribes (Trajectory.prescribed)
    /traj_00000/poisson_ratio, youngs_modulus, seed    scalars
    /traj_00000               attrs: the scalar scene parameters

Array datasets are chunked along their first axis (frames for positions) in chunks of about
:data:`CHUNK_BYTES`, so a reader can fetch single frames or whole trajectories without reading the file
(the lazy :class:`ltsgns_pyro.lazy_tasks.LazyTaskSet`). Positions are stored in world units; the per-task
normalisation to [-1, 1] (an isotropic scale around a per-axis centre, computed on the training split and
shared by all splits) is stored in the root attributes and applied by the reader (:class:`TrajectoryFile`).

Each family has its own ``generator_version`` (``TaskFamily.generator_version``), stored in the file; a file of
a version its family no longer accepts (``TaskFamily.accepted_versions``: the tissue accepts only its current
one, the plate any) is refused with a message to regenerate it. Schema 1 files (no ``prescribed``) are still
read: the mask is derived from the stored seed's scene (``TaskFamily.prescribed_for_seed``, no simulation)
when the file's ``generator_version`` is its family's current one; a schema 1 file of another generator
version is refused with a message to regenerate it.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import h5py
import numpy as np

from ltsgns_pyro.families import FAMILIES, family
from ltsgns_pyro.scenes.trajectory import Trajectory

FORMAT = "ltsgns-pyro"
SCHEMA_VERSION = 2  # 2: /traj_*/prescribed (prescribed-node mask)
READABLE_SCHEMAS = (1, 2)
# The generator version is per family (``TaskFamily.generator_version``, ``families.py``); what each version
# changed is listed in CHANGELOG.md.
CHUNK_BYTES = 256 * 1024  # target size of one HDF5 chunk
_REQUIRED = ("mesh_pos", "faces", "edges", "poisson_ratio", "youngs_modulus", "seed")


#: ``generator_version`` of files converted from data this code did not simulate (``ltsgns import``): accepted
#: for every family, since no scene of ours is claimed to have made them
IMPORTED_VERSION = "imported"

class DatasetError(ValueError):
    """A data file is missing, truncated, foreign, of another schema version, or inconsistent."""


def check_family(tr: Trajectory, task: str) -> None:
    """The family check the simulator layer leaves to the data layer: ``tr`` is a trajectory of the registered
    family ``task`` (``ltsgns_pyro.families``) with that family's dimension; ``ValueError`` naming the field."""
    fam = family(task)
    if tr.task != task:
        raise ValueError(f"Trajectory.task: a {tr.task!r} trajectory where a {task!r} one is expected")
    if tr.dim != fam.dim:
        raise ValueError(f"Trajectory.mesh_pos: the {task!r} family is {fam.dim}D, got D={tr.dim}")


@dataclass(frozen=True)
class Normalization:
    """Isotropic map of world positions into [-1, 1]: ``x_n = (x - center) / scale`` (docs/spec.md §2)."""

    center: np.ndarray
    scale: float

    @classmethod
    def fit(cls, trajectories: Iterable[Trajectory], margin: float = 1.0) -> Normalization:
        """Bounding box of all mesh and kinematic positions; the largest half-extent becomes the scale."""
        lo, hi = None, None
        for tr in trajectories:
            pts = np.concatenate([tr.mesh_pos.reshape(-1, tr.dim), tr.collider_pos.reshape(-1, tr.dim)])
            lo = pts.min(0) if lo is None else np.minimum(lo, pts.min(0))
            hi = pts.max(0) if hi is None else np.maximum(hi, pts.max(0))
        if lo is None:
            raise ValueError("Normalization.fit: no trajectories given")
        center = 0.5 * (lo + hi)
        scale = float(0.5 * (hi - lo).max()) * margin
        return cls(center=center, scale=max(scale, 1e-12))

    def apply(self, x: np.ndarray) -> np.ndarray:
        """World -> normalised coordinates."""
        return (x - self.center) / self.scale

    def invert(self, x: np.ndarray) -> np.ndarray:
        """Normalised -> world coordinates."""
        return x * self.scale + self.center

    def normalize(self, traj: Trajectory) -> Trajectory:
        """A copy of ``traj`` with normalised mesh and kinematic positions."""
        return replace(traj, mesh_pos=self.apply(traj.mesh_pos), collider_pos=self.apply(traj.collider_pos))


def chunk_shape(shape: tuple[int, ...], itemsize: int, target_bytes: int = CHUNK_BYTES) -> tuple[int, ...] | None:
    """Chunks of whole rows along axis 0 of about ``target_bytes`` (None: scalars and empty arrays, contiguous)."""
    if len(shape) == 0 or 0 in shape:
        return None
    row = itemsize * int(np.prod(shape[1:], dtype=np.int64))
    return (max(1, min(shape[0], target_bytes // max(row, 1))), *shape[1:])


def _create(g: h5py.Group, name: str, data: np.ndarray) -> None:
    g.create_dataset(name, data=data, chunks=chunk_shape(data.shape, data.dtype.itemsize))


def write_trajectories(
    path: str | os.PathLike,
    trajectories: Sequence[Trajectory],
    *,
    task: str,
    split: str,
    normalization: Normalization,
    base_seed: int,
    nu_mode: str,
    rejected_seeds: Sequence[int] = (),
    extra_attrs: Mapping[str, object] | None = None,
) -> Path:
    """Write ``trajectories`` to ``path`` atomically (temporary file in the same folder, then rename).

    ``extra_attrs`` are further root attributes (e.g. the shard bookkeeping of ``ltsgns_pyro.data.shards``).
    """
    path = Path(path)
    fam = family(task)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w", track_order=True) as f:
            f.attrs.update(
                format=FORMAT,
                schema_version=SCHEMA_VERSION,
                generator_version=fam.generator_version,
                task=task,
                split=split,
                base_seed=int(base_seed),
                nu_mode=str(nu_mode),
                num_trajectories=len(trajectories),
                norm_center=np.asarray(normalization.center, dtype=np.float64),
                norm_scale=float(normalization.scale),
                rejected_seeds=np.asarray(list(rejected_seeds), dtype=np.int64),
            )
            f.attrs.update(dict(extra_attrs or {}))
            for i, tr in enumerate(trajectories):
                try:
                    check_family(tr, task)
                    tr.validate()
                except ValueError as e:
                    raise ValueError(f"write_trajectories: trajectory {i}: {e}") from e
                g = f.create_group(f"traj_{i:05d}")
                _create(g, "mesh_pos", tr.mesh_pos.astype(np.float64))
                _create(g, "faces", tr.faces.astype(np.int64))
                _create(g, "edges", tr.edges.astype(np.int64))
                _create(g, fam.kinematic_name, tr.collider_pos.astype(np.float64))
                if fam.stores_collider_faces:
                    _create(g, "collider_faces", tr.collider_faces.astype(np.int64))
                _create(g, "prescribed", tr.prescribed_mask.astype(np.uint8))
                g.create_dataset("poisson_ratio", data=float(tr.poisson_ratio))
                g.create_dataset("youngs_modulus", data=float(tr.youngs_modulus))
                g.create_dataset("seed", data=int(tr.seed))
                for k, v in tr.params.items():
                    g.attrs[k] = v
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


@dataclass(frozen=True)
class RawLayout:
    """Where the bytes of an uncompressed dataset lie in its file: ``pieces`` of ``(file offset, bytes,
    first row, rows)`` along axis 0 (one for a contiguous dataset, one per chunk for a dataset chunked
    along its frames, :func:`chunk_shape`), so a reader can fetch it with plain ``os.pread`` s."""

    shape: tuple[int, ...]
    dtype: np.dtype
    pieces: tuple[tuple[int, int, int, int], ...]


def raw_layout(dset: h5py.Dataset) -> RawLayout | None:
    """The :class:`RawLayout` of ``dset``, or None where plain reads cannot decode it (filters/compression,
    non-native byte order, chunks that split a row, chunks not yet written, a non-numeric dtype)."""
    dt = dset.dtype
    if dt.kind not in "fiub" or not dt.isnative or dset.size == 0 or dset.ndim == 0:
        return None
    row = dt.itemsize * int(np.prod(dset.shape[1:], dtype=np.int64))
    if dset.chunks is None:
        offset = dset.id.get_offset()
        return None if offset is None else RawLayout(dset.shape, dt, ((offset, row * dset.shape[0], 0, dset.shape[0]),))
    if dset.id.get_create_plist().get_nfilters() or tuple(dset.chunks[1:]) != tuple(dset.shape[1:]):
        return None
    rows = dset.chunks[0]
    pieces = []
    for k in range(dset.id.get_num_chunks()):
        info = dset.id.get_chunk_info(k)
        if info.byte_offset is None or info.filter_mask or info.size != rows * row:
            return None
        first = int(info.chunk_offset[0])
        pieces.append((int(info.byte_offset), int(info.size), first, min(rows, dset.shape[0] - first)))
    if sum(p[3] for p in pieces) != dset.shape[0]:
        return None  # a chunk was never written (fill value): leave it to HDF5
    return RawLayout(dset.shape, dt, tuple(sorted(pieces, key=lambda p: p[2])))


def read_raw(fd: int, layout: RawLayout) -> np.ndarray:
    """The dataset described by ``layout``, read from the open file descriptor ``fd`` (equals ``dset[()]``)."""
    out = np.empty(layout.shape, layout.dtype)
    flat = out.reshape(layout.shape[0], -1)
    for offset, size, first, rows in layout.pieces:
        data = os.pread(fd, size, offset)
        if len(data) != size:
            raise DatasetError(f"short read at byte {offset} ({len(data)} of {size} bytes): the file was truncated")
        flat[first : first + rows] = np.frombuffer(data, layout.dtype).reshape(-1, flat.shape[1])[:rows]
    return out


class TrajectoryFile:
    """Reader of one task/split file; returns typed :class:`Trajectory` objects (normalised by default).

    Opening checks the format marker, the schema version and the trajectory count; a truncated, foreign or
    wrong-version file raises :class:`DatasetError` naming the file and the problem.
    """

    def __init__(self, path: str | os.PathLike, normalized: bool = True) -> None:
        self.path = Path(path)
        self.normalized = normalized
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: no such data file")
        try:
            with h5py.File(self.path, "r") as f:
                attrs = dict(f.attrs)
                names = sorted(k for k in f.keys() if k.startswith("traj_"))
        except OSError as e:
            raise DatasetError(f"{self.path}: not a readable HDF5 file (truncated or foreign?): {e}") from e
        if attrs.get("format") != FORMAT:
            raise DatasetError(f"{self.path}: not an ltsgns-pyro data file (root attribute 'format' missing or wrong)")
        version = attrs.get("schema_version")
        if version not in READABLE_SCHEMAS:
            raise DatasetError(
                f"{self.path}: schema_version {version} is not supported (this code reads {READABLE_SCHEMAS});"
                " regenerate the data with `ltsgns generate`"
            )
        self.schema_version = int(version)
        self.task = str(attrs["task"])
        if self.task not in FAMILIES:
            raise DatasetError(f"{self.path}: unknown task {self.task!r}")
        fam, stored = family(self.task), str(attrs.get("generator_version"))
        if version == 1 and stored != fam.generator_version:
            raise DatasetError(
                f"{self.path}: schema_version 1 file of generator_version {stored} stores "
                f"no prescribed-node mask and its scenes cannot be rebuilt by this code ({self.task} "
                f"generator_version {fam.generator_version}); regenerate the data with `ltsgns generate`"
            )
        accepted = (fam.generator_version, IMPORTED_VERSION, *(fam.accepted_versions or ()))
        if fam.accepted_versions is not None and stored not in accepted:  # imported data is no scene of ours
            raise DatasetError(
                f"{self.path}: {self.task} data of generator_version {stored}, but this code generates "
                f"{self.task} generator_version {fam.generator_version} (another scene); regenerate the data "
                f"with `ltsgns generate {self.task}`"
            )
        self.split = str(attrs.get("split", ""))
        self.attrs = attrs
        if len(names) != int(attrs.get("num_trajectories", -1)):
            raise DatasetError(
                f"{self.path}: holds {len(names)} trajectories but the header announces "
                f"{attrs.get('num_trajectories')} (incomplete file)"
            )
        self._names = names
        self.normalization = Normalization(
            center=np.asarray(attrs["norm_center"], dtype=np.float64), scale=float(attrs["norm_scale"])
        )
        self._cache: dict[int, Trajectory] = {}

    def __len__(self) -> int:
        return len(self._names)

    def __getitem__(self, index: int) -> Trajectory:
        if not -len(self) <= index < len(self):
            raise IndexError(f"{self.path}: trajectory index {index} out of range [0, {len(self)})")
        index %= len(self)
        if index not in self._cache:
            self._cache[index] = self._read(index)
        return self._cache[index]

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def read(self, index: int, handle: h5py.File | None = None) -> Trajectory:
        """Trajectory ``index`` read from the file now (not cached); ``handle``: an open ``h5py.File`` of it."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"{self.path}: trajectory index {index} out of range [0, {len(self)})")
        return self._read(index % len(self), handle)

    def read_positions(self, index: int, handle: h5py.File | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Only the mesh and kinematic positions of trajectory ``index`` (normalised if the reader is), as
        :meth:`read` gives them: the per-frame part of a trajectory, for readers that keep the rest."""
        kin = family(self.task).kinematic_name
        with contextlib.ExitStack() as stack:
            f = handle if handle is not None else stack.enter_context(h5py.File(self.path, "r"))
            g = f[self._names[index]]
            mesh, kinematic = g["mesh_pos"][()], g[kin][()]
        if self.normalized:
            return self.normalization.apply(mesh), self.normalization.apply(kinematic)
        return mesh, kinematic

    def position_layouts(self, index: int, handle: h5py.File) -> tuple[RawLayout, RawLayout] | None:
        """The :class:`RawLayout` s of the mesh and kinematic positions of trajectory ``index``, or None where
        either cannot be read with plain reads (then use :meth:`read_positions`)."""
        g = handle[self._names[index]]
        layouts = raw_layout(g["mesh_pos"]), raw_layout(g[family(self.task).kinematic_name])
        return None if None in layouts else layouts  # type: ignore[return-value]

    def read_positions_raw(self, fd: int, layouts: tuple[RawLayout, RawLayout]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`read_positions` through ``os.pread`` at known :meth:`position_layouts` (no HDF5 call):
        the same arrays, normalised the same way, several times faster."""
        mesh, kinematic = read_raw(fd, layouts[0]), read_raw(fd, layouts[1])
        if self.normalized:  # Normalization.apply's operations, in place in the fresh arrays
            for x in (mesh, kinematic):
                np.subtract(x, self.normalization.center, out=x)
                np.divide(x, self.normalization.scale, out=x)
        return mesh, kinematic

    def shapes(self, index: int, handle: h5py.File | None = None) -> dict[str, tuple[int, ...]]:
        """Shapes of the array datasets of trajectory ``index`` (HDF5 metadata only, no data read)."""
        with contextlib.ExitStack() as stack:
            f = handle if handle is not None else stack.enter_context(h5py.File(self.path, "r"))
            g = f[self._names[index]]
            return {k: tuple(g[k].shape) for k in g.keys()}

    def _prescribed(self, g: h5py.Group, name: str) -> np.ndarray:
        """The stored mask, or (schema 1) the mask of the stored seed's scene."""
        if "prescribed" in g:
            return g["prescribed"][()].astype(bool)
        if self.schema_version >= 2:
            raise DatasetError(f"{self.path}: group {name} lacks dataset 'prescribed'")
        derive = family(self.task).prescribed_for_seed
        if derive is None:
            raise DatasetError(f"{self.path}: schema_version 1 file of task {self.task!r}: no prescribed-node mask "
                               "can be derived; regenerate the data with `ltsgns generate`")
        return np.asarray(derive(int(g["seed"][()])), dtype=bool)

    def _read(self, index: int, handle: h5py.File | None = None) -> Trajectory:
        name = self._names[index]
        kin = family(self.task).kinematic_name
        with contextlib.ExitStack() as stack:
            f = handle if handle is not None else stack.enter_context(h5py.File(self.path, "r"))
            g = f[name]
            missing = [k for k in (*_REQUIRED, kin) if k not in g]
            if missing:
                raise DatasetError(f"{self.path}: group {name} lacks datasets {missing}")
            try:
                tr = Trajectory(
                    task=self.task,
                    mesh_pos=g["mesh_pos"][()],
                    faces=g["faces"][()],
                    edges=g["edges"][()],
                    collider_pos=g[kin][()],
                    collider_faces=g["collider_faces"][()] if "collider_faces" in g else np.zeros((0, 3), np.int64),
                    poisson_ratio=float(g["poisson_ratio"][()]),
                    youngs_modulus=float(g["youngs_modulus"][()]),
                    seed=int(g["seed"][()]),
                    params={k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items()},
                    prescribed=self._prescribed(g, name),
                )
            except OSError as e:
                raise DatasetError(f"{self.path}: group {name} cannot be read (truncated file?): {e}") from e
        try:
            check_family(tr, self.task)
            tr.validate()
        except ValueError as e:
            raise DatasetError(f"{self.path}: group {name}: {e}") from e
        return self.normalization.normalize(tr) if self.normalized else tr
