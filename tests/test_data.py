"""HDF5 storage, normalisation, point clouds and meshio export (docs/spec.md §2), on synthetic trajectories."""

from __future__ import annotations

import os

import h5py
import meshio
import numpy as np
import pytest
from fakes import grid_mesh

from ltsgns_pyro.data.hdf5 import (
    SCHEMA_VERSION,
    DatasetError,
    Normalization,
    TrajectoryFile,
    write_trajectories,
)
from ltsgns_pyro.data.pointcloud import boundary_edges, sample_point_cloud
from ltsgns_pyro.scenes.trajectory import Trajectory
from ltsgns_pyro.viz.export import export_xdmf


def fake_trajectory(seed: int, steps: int = 5) -> Trajectory:
    rng = np.random.default_rng(seed)
    pos, faces, edges = grid_mesh()
    mesh_pos = 3.0 * pos[None] + 0.01 * rng.normal(size=(steps + 1, *pos.shape)) + np.array([5.0, 2.0])
    coll = np.linspace([5.0, 6.0], [5.0, 5.0], steps + 1)[:, None, :]
    return Trajectory(
        task="plate",
        mesh_pos=mesh_pos,
        faces=faces,
        edges=edges,
        collider_pos=coll,
        collider_faces=np.zeros((0, 3), np.int64),
        poisson_ratio=0.3,
        youngs_modulus=5000.0,
        seed=seed,
        params={"shape": 3, "radius": 0.2},
    )


def write(path, trajs):
    norm = Normalization.fit(trajs)
    return write_trajectories(path, trajs, task="plate", split="train", normalization=norm, base_seed=0, nu_mode="x")


def test_round_trip_and_normalisation(tmp_path):
    trajs = [fake_trajectory(s) for s in range(3)]
    path = write(tmp_path / "plate_train.h5", trajs)
    raw = TrajectoryFile(path, normalized=False)
    assert len(raw) == 3 and raw.task == "plate"
    for a, b in zip(trajs, raw, strict=True):
        np.testing.assert_array_equal(a.mesh_pos, b.mesh_pos)
        np.testing.assert_array_equal(a.collider_pos, b.collider_pos)
        np.testing.assert_array_equal(a.edges, b.edges)
        assert b.params == {"shape": 3, "radius": 0.2} and b.seed == a.seed
    normed = TrajectoryFile(path)
    allpos = np.concatenate(
        [np.concatenate([t.mesh_pos.reshape(-1, 2), t.collider_pos.reshape(-1, 2)]) for t in normed]
    )
    assert allpos.min() >= -1 - 1e-12 and allpos.max() <= 1 + 1e-12
    assert np.isclose(np.abs(allpos).max(), 1.0)
    np.testing.assert_allclose(normed.normalization.invert(normed[1].mesh_pos), trajs[1].mesh_pos, atol=1e-12)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_same_input_gives_identical_bytes(tmp_path):
    trajs = [fake_trajectory(s) for s in range(2)]
    a = write(tmp_path / "a.h5", trajs).read_bytes()
    b = write(tmp_path / "b.h5", trajs).read_bytes()
    assert a == b


def test_truncated_file_is_rejected(tmp_path):
    path = write(tmp_path / "plate_train.h5", [fake_trajectory(0)])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match=r"plate_train\.h5.*(truncated|not a readable)"):
        f = TrajectoryFile(path)
        f[0]


def test_foreign_and_wrong_version_files_are_rejected(tmp_path):
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.create_dataset("x", data=[1, 2, 3])
    with pytest.raises(DatasetError, match=r"foreign\.h5.*not an ltsgns-pyro data file"):
        TrajectoryFile(foreign)
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(DatasetError, match=r"text\.h5.*not a readable HDF5"):
        TrajectoryFile(tmp_path / "text.h5")
    path = write(tmp_path / "old.h5", [fake_trajectory(0)])
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 7
    with pytest.raises(DatasetError, match=rf"old\.h5.*schema_version {SCHEMA_VERSION + 7} is not supported"):
        TrajectoryFile(path)
    with pytest.raises(DatasetError, match="no such data file"):
        TrajectoryFile(tmp_path / "missing.h5")


def test_missing_group_is_detected(tmp_path):
    path = write(tmp_path / "p.h5", [fake_trajectory(0), fake_trajectory(1)])
    with h5py.File(path, "a") as f:
        del f["traj_00001"]
    with pytest.raises(DatasetError, match="incomplete file"):
        TrajectoryFile(path)


def test_failed_write_leaves_nothing(tmp_path):
    bad = fake_trajectory(0)
    bad = Trajectory(**{**bad.__dict__, "mesh_pos": bad.mesh_pos * np.nan})
    with pytest.raises(ValueError, match="mesh_pos: contains NaN"):
        write_trajectories(
            tmp_path / "x.h5",
            [bad],
            task="plate",
            split="train",
            normalization=Normalization(np.zeros(2), 1.0),
            base_seed=0,
            nu_mode="x",
        )
    assert os.listdir(tmp_path) == []


def test_point_cloud_2d_lies_on_outline_and_is_seeded():
    pos, faces, _ = grid_mesh(5)
    be = boundary_edges(faces)
    assert len(be) == 16
    pc = sample_point_cloud(pos, faces, num_points=600, seed=3)
    assert pc.shape == (600, 2)
    assert np.allclose(np.abs(pc).max(1), 1.0)  # every point on the square's outline
    np.testing.assert_array_equal(pc, sample_point_cloud(pos, faces, num_points=600, seed=3))
    occl = sample_point_cloud(
        pos, faces, num_points=600, seed=3, collider_center=np.array([0.0, 1.0]), collider_radius=0.5
    )
    assert occl.shape == (600, 2) and (np.linalg.norm(occl - [0, 1], axis=1) > 0.5).all()
    noisy = sample_point_cloud(pos, faces, num_points=600, seed=3, noise_std=0.01)
    assert 0.003 < np.abs(noisy - pc).std() < 0.03


def test_point_cloud_3d_visible_side():
    pos, faces, _ = grid_mesh(5)
    pos3 = np.concatenate([pos, np.zeros((len(pos), 1))], 1)
    pc = sample_point_cloud(pos3, faces, num_points=850, seed=0)
    assert pc.shape == (850, 3) and np.allclose(pc[:, 2], 0) and np.abs(pc[:, :2]).max() <= 1
    with pytest.raises(ValueError, match="positions: contains NaN"):
        sample_point_cloud(pos3 * np.nan, faces, num_points=850)


def test_export_xdmf_readable(tmp_path):
    tr = fake_trajectory(0)
    paths = export_xdmf(tmp_path / "traj.xdmf", tr.mesh_pos, tr.faces, tr.collider_pos)
    assert [p.name for p in paths] == ["traj.xdmf", "traj_collider.xdmf"]
    with meshio.xdmf.TimeSeriesReader(str(paths[0])) as reader:
        points, cells = reader.read_points_cells()
        assert reader.num_steps == tr.mesh_pos.shape[0]
        t, point_data, _ = reader.read_data(3)
    np.testing.assert_allclose(point_data["position"][:, :2], tr.mesh_pos[3])
    np.testing.assert_allclose(points[:, :2] + point_data["displacement"][:, :2], tr.mesh_pos[3])
    assert cells[0].data.shape == tr.faces.shape
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".export")]


def test_generation_runs_blas_single_threaded(monkeypatch):
    """A generation job runs its scene with one BLAS thread (small dense solves; threaded OpenBLAS on a loaded
    machine made them ~30x slower), whatever the process default is."""
    from threadpoolctl import threadpool_info

    import ltsgns_pyro.data.generate as gen

    seen = []

    class Fake:
        def generator(self, seed, nu):
            seen.extend(p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas")
            return "trajectory"

    monkeypatch.setattr(gen, "family", lambda task: Fake())
    assert gen._generate_one(("plate", 0, "train", 0, "discrete", None)) == ("trajectory", [])
    assert seen and all(n == 1 for n in seen)
