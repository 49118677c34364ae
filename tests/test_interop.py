"""Reference-format pickles: round trips, hand-built files in the reference layout, and refused files."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull

from ltsgns_pyro import cli
from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.data.hdf5 import Normalization, TrajectoryFile, write_trajectories
from ltsgns_pyro.data.interop import (
    InteropError,
    UnsafePickleError,
    export_pickles,
    import_pickles,
    safe_load,
)
from ltsgns_pyro.data.interop import convert as convert_mod
from ltsgns_pyro.model import ModelConfig
from ltsgns_pyro.scenes import generate_tissue
from ltsgns_pyro.scenes.mesh import disk_mesh, edges_from_cells, grid_triangles
from ltsgns_pyro.train import DataConfig, EvalConfig, RunConfig, TrainConfig, train

SPLITS = ("train", "val", "test")
MICRO = RunConfig(
    model=ModelConfig(latent=4, num_blocks=1, repeats=1, decoder_hidden=8, decoder_layers=1),
    data=DataConfig(num_anchors=2, batch_cost=4.0, context_max=3),
    train=TrainConfig(epochs=1, batches_per_epoch=2, lr=1e-3, z_samples=2, samples_per_component=2, validate_every=1,
                      val_iters=1, checkpoint_every_steps=100),
    eval=EvalConfig(iters=1, samples_per_component=2, contexts=(1,), samples=1, calibration_samples=2),
)


# --- data sets of our own -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def plate_h5(tmp_path_factory):
    d = tmp_path_factory.mktemp("plate_h5")
    generate_dataset("plate", d, sizes=(2, 1, 1), seed=3, workers=1, progress=False)
    return d


@pytest.fixture(scope="module")
def tissue_h5(tmp_path_factory):
    """Two short tissue trajectories of the project's generator (a full one costs seconds), written like
    ``generate_dataset`` writes them; the test split is empty."""
    d = tmp_path_factory.mktemp("tissue_h5")
    trajs = {"train": [generate_tissue(11, num_steps=3)], "val": [generate_tissue(12, num_steps=3)], "test": []}
    norm = Normalization.fit(trajs["train"])
    for s in SPLITS:
        write_trajectories(d / f"tissue_{s}.h5", trajs[s], task="tissue", split=s, normalization=norm, base_seed=7,
                           nu_mode="discrete", rejected_seeds=[5] if s == "train" else [])
    return d


def _assert_same_files(a: Path, b: Path) -> None:
    """Every attribute and dataset of ``a`` is in ``b`` with equal value and dtype; ``b`` may add only the
    provenance attributes and the point-cloud datasets."""
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        for k, v in fa.attrs.items():
            assert np.array_equal(np.asarray(v), np.asarray(fb.attrs[k])), k
        assert all(k.startswith("source_") for k in set(fb.attrs) - set(fa.attrs))
        assert sorted(fa) == sorted(fb)
        for g in fa:
            assert dict(fa[g].attrs) == dict(fb[g].attrs), g
            for k in fa[g]:
                x, y = fa[g][k], fb[g][k]
                assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x[()], y[()]), (g, k)
            assert set(fb[g]) - set(fa[g]) <= {"point_cloud", "point_cloud_offsets", "point_cloud_colors"}


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("task", ["plate", "tissue"])
def test_round_trip_hdf5_pickles_hdf5_is_identical(task, plate_h5, tissue_h5, tmp_path):
    src = plate_h5 if task == "plate" else tissue_h5
    pk = export_pickles(src, tmp_path / "pk")
    report = import_pickles(tmp_path / "pk", task, tmp_path / "back")
    for s in SPLITS:
        _assert_same_files(src / f"{task}_{s}.h5", report.paths[s])
        with h5py.File(report.paths[s], "r") as f:
            assert f.attrs["source_sha256"] == _sha(pk[s])
            assert f.attrs["source_format"] == "reference-pickle"
            assert json.loads(f.attrs["source_ignored_keys"]) == []
    # the prescribed masks were derived from the positions alone and match the simulator's
    for s in SPLITS:
        for ours, back in zip(TrajectoryFile(src / f"{task}_{s}.h5"), TrajectoryFile(report.paths[s]), strict=True):
            assert ours.prescribed_mask.any() and np.array_equal(ours.prescribed_mask, back.prescribed_mask)
    # the imported files hold the exported point clouds, so a second export gives the same bytes
    again = export_pickles(tmp_path / "back", tmp_path / "pk2")
    assert [_sha(again[s]) for s in SPLITS] == [_sha(pk[s]) for s in SPLITS]


def test_exported_pickles_have_the_reference_layout(plate_h5, tissue_h5, tmp_path):
    plate = export_pickles(plate_h5, tmp_path / "plate", val_name="eval")
    assert plate["val"].name == "deformable_plate_eval.pkl"
    raw = plate["train"].read_bytes()
    assert b"numpy._core" not in raw and b"numpy.core" not in raw  # readable by numpy 1.x and 2.x
    d = pickle.loads(raw)[0]  # our own file: the reference code reads it with plain pickle
    assert len(d["nodes_grid"]) == 51 and d["nodes_grid"][0].shape == (81, 2)
    assert d["edge_index_grid"].shape == (416, 2) and d["triangles_grid"].shape == (128, 3)
    assert d["nodes_collider"][0].shape == (57, 2) and d["triangles_collider"].shape[1] == 3
    assert d["edge_index_collider"].shape[1] == 2 and len(d["pcd_points"]) == 51
    assert d["pcd_points"][0].shape == (600, 2) and d["pcd_colors"][0].shape == (600, 3)
    assert isinstance(d["poisson_ratio"], float)
    d["nodes_grid"][0][0, 0] = 1.0  # writable arrays
    t = pickle.loads(export_pickles(tissue_h5, tmp_path / "tissue")["train"].read_bytes())[0]
    assert t["tissue_mesh_positions"][0].shape == (361, 3) and t["gripper_position"][0].shape == (1, 3)
    assert t["tissue_pcd_points"][0].shape == (850, 3) and "pcd_colors" not in t
    bare = export_pickles(tissue_h5, tmp_path / "bare", point_clouds=False, metadata=False)["val"]
    assert sorted(pickle.loads(bare.read_bytes())[0]) == ["gripper_position", "poisson_ratio", "tissue_mesh_edges",
                                                          "tissue_mesh_positions", "tissue_mesh_triangles"]


# --- hand-built files in the reference layout ---------------------------------------------------------------

def _plate_trajectory(rng: np.random.Generator, steps: int, nu: float) -> dict:
    xs = np.linspace(-1.0, 1.0, 9)
    rest = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)  # row-major, bottom row first
    faces = grid_triangles(9, 9)
    edges = edges_from_cells(faces)
    disk, disk_faces = disk_mesh(0.3)
    nodes, collider, pcd, colors = [], [], [], []
    for t in range(steps + 1):
        squash = 1.0 - 0.2 * t / steps * (rest[:, 1] + 1.0) / 2.0
        x = np.stack([rest[:, 0], (rest[:, 1] + 1.0) * squash - 1.0], -1)
        nodes.append(x.astype(np.float32))
        collider.append((disk + [0.1, 1.4 - 0.4 * t / steps]).astype(np.float32))
        n = int(rng.integers(590, 610))  # voxel-subsampled clouds vary in size
        pcd.append(x[rng.integers(0, 81, n)] + rng.normal(0, 1e-3, (n, 2)))
        colors.append(rng.random((n, 3)))
    return {
        "nodes_grid": nodes, "edge_index_grid": np.concatenate([edges, edges[:, ::-1]]).astype(np.int32),
        "triangles_grid": faces.astype(np.int32), "nodes_collider": collider,
        "edge_index_collider": np.concatenate([edges_from_cells(disk_faces), edges_from_cells(disk_faces)[:, ::-1]]),
        "triangles_collider": disk_faces, "pcd_points": pcd, "pcd_colors": colors, "poisson_ratio": nu,
    }


def _closed_surface() -> tuple[np.ndarray, np.ndarray]:
    """361 points on a flat ellipsoid (a tissue-like flap) and its convex hull: 718 triangles."""
    i = np.arange(361) + 0.5
    z = 1 - 2 * i / 361
    r, phi = np.sqrt(1 - z**2), np.pi * (1 + 5**0.5) * i
    pts = np.stack([0.05 * r * np.cos(phi), 0.05 + 0.05 * z, 0.01 * r * np.sin(phi)], -1)
    return pts, ConvexHull(pts).simplices.astype(np.int64)


def _tissue_trajectory(rng: np.random.Generator, steps: int, nu: float, extra: bool = False) -> dict:
    rest, tri = _closed_surface()
    order = np.argsort(rest[:, 1])
    fixed, grip = order[:121], order[-1]  # the 121 lowest nodes are clamped, the top one is gripped
    direction = np.array([rng.normal(), rng.normal(), 0.0])
    direction *= 2e-4 / np.linalg.norm(direction)
    weight = (rest[:, 1] - rest[:, 1].min()) / np.ptp(rest[:, 1])
    weight[fixed], weight[grip] = 0.0, 1.0
    nodes = [rest + t * weight[:, None] * direction for t in range(steps + 1)]
    edges = edges_from_cells(tri)
    d = {
        "tissue_mesh_positions": nodes, "tissue_mesh_edges": np.concatenate([edges, edges[:, ::-1]]),
        "tissue_mesh_triangles": tri, "gripper_position": [x[grip].copy() for x in nodes],
        "tissue_pcd_points": [x[rng.integers(0, 361, 850)] for x in nodes], "poisson_ratio": np.float64(nu),
    }
    if extra:  # what GGNS's test split adds (visual only) and a key nobody knows
        d |= {"gripper_mesh_positions": [np.zeros((4, 3))] * (steps + 1), "gripper_mesh_triangles": np.zeros((2, 3)),
              "grasping_position": nodes[0][grip], "frame_rate": 100}
    return d


def _write_reference(folder: Path, task: str, steps: int = 8, val_name: str = "val", n: tuple = (2, 1, 1)) -> Path:
    rng = np.random.default_rng(0)
    name = "deformable_plate" if task == "plate" else "tissue_manipulation"
    folder.mkdir(parents=True, exist_ok=True)
    for split, count in zip(SPLITS, n, strict=True):
        nus = [-0.9, 0.0, 0.49]
        if task == "plate":
            data = [_plate_trajectory(rng, steps, nus[i % 3]) for i in range(count)]
        else:
            data = [_tissue_trajectory(rng, steps, nus[i % 3], extra=split == "test") for i in range(count)]
        suffix = val_name if split == "val" else split
        (folder / f"{name}_{suffix}.pkl").write_bytes(pickle.dumps(data, protocol=4))
    return folder


def _edited_reference(folder: Path, task: str, edit, split: str = "train", steps: int = 3,
                      n: tuple = (1, 1, 1)) -> Path:
    """A hand-built reference folder whose ``split`` file has had ``edit(list of dicts)`` applied."""
    src = _write_reference(folder, task, steps=steps, n=n)
    p = src / f"{'deformable_plate' if task == 'plate' else 'tissue_manipulation'}_{split}.pkl"
    data = pickle.loads(p.read_bytes())
    edit(data)
    p.write_bytes(pickle.dumps(data))
    return src


def test_hand_built_reference_layout_sizes():
    d = _tissue_trajectory(np.random.default_rng(0), 2, 0.0)
    assert d["tissue_mesh_triangles"].shape == (718, 3) and d["tissue_mesh_edges"].shape == (2154, 2)
    p = _plate_trajectory(np.random.default_rng(0), 2, 0.0)
    assert p["edge_index_grid"].shape == (416, 2) and p["triangles_grid"].shape == (128, 3)
    assert p["nodes_collider"][0].shape == (57, 2)


@pytest.mark.parametrize("task", ["plate", "tissue"])
def test_hand_built_reference_pickles_import_and_train(task, tmp_path):
    src = _write_reference(tmp_path / "ref", task, val_name="eval" if task == "tissue" else "val")
    report = import_pickles(src, task, tmp_path / "data")
    assert report.counts == {"train": 2, "val": 1, "test": 1} and report.warnings == []
    test = TrajectoryFile(report.paths["test"], normalized=False)
    tr = test[0]
    if task == "plate":
        assert tr.prescribed_mask.sum() == 9 and tr.prescribed_mask[:9].all()  # the bottom row
        assert tr.edges.shape == (208, 2) and tr.collider_faces.shape == (80, 3) and tr.youngs_modulus == 5000.0
        assert report.ignored_keys["test"] == []
    else:
        assert tr.prescribed_mask.sum() == 122 and tr.edges.shape == (1077, 2) and tr.faces.shape == (718, 3)
        from ltsgns_pyro.scenes.tissue import tissue_youngs_modulus

        assert tr.collider_pos.shape == (9, 1, 3) and tr.youngs_modulus == tissue_youngs_modulus(tr.poisson_ratio)
        assert report.ignored_keys["test"] == ["frame_rate", "grasping_position", "gripper_mesh_positions",
                                               "gripper_mesh_triangles"]
        assert report.unknown_keys["test"] == ["frame_rate"]
        assert report.sources["val"].name == "tissue_manipulation_eval.pkl"
    raw = pickle.loads(report.sources["test"].read_bytes())[0]
    points = "pcd_points" if task == "plate" else "tissue_pcd_points"
    with h5py.File(report.paths["test"], "r") as f:
        assert f.attrs["source_sha256"] == _sha(report.sources["test"])
        assert points in json.loads(f.attrs["source_keys"])
        assert f.attrs["generator_version"] == "imported" and f.attrs["base_seed"] == -1
        g = f["traj_00000"]
        off = g["point_cloud_offsets"][()]
        assert len(off) == 10 and np.allclose(g["point_cloud"][off[3]:off[4]], raw[points][3])
        assert ("point_cloud_colors" in g) == (task == "plate")
    cfg = replace(MICRO, data=replace(MICRO.data, task=task))
    r = train(cfg, tmp_path / "data", tmp_path / "run", seed=0, progress=False, log=lambda s: None)
    assert r.steps == 2 and np.isfinite(r.best_val)


def test_cli_lists_the_keys_it_ignores(tmp_path, capsys):
    src = _write_reference(tmp_path / "ref", "tissue", steps=2, n=(1, 1, 1))
    assert cli.main(["import", str(src), "--task", "tissue", "--out", str(tmp_path / "data")]) == 0
    test_line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("test:")][0]
    assert "unknown keys ignored: frame_rate; visual-only keys not stored: grasping_position, " in test_line


def test_cli_import_and_export_pickles(tmp_path, capsys):
    src = _write_reference(tmp_path / "ref", "plate", steps=4, n=(1, 1, 1))
    assert cli.main(["import", str(src), "--task", "plate", "--out", str(tmp_path / "data")]) == 0
    assert "1 trajectories from deformable_plate_train.pkl" in capsys.readouterr().out
    assert cli.main(["export-pickles", str(tmp_path / "data"), "--out", str(tmp_path / "pk"), "--val-name",
                     "eval"]) == 0
    assert (tmp_path / "pk" / "deformable_plate_eval.pkl").is_file()
    # the stored point clouds went out again unchanged
    a, _ = safe_load(src / "deformable_plate_test.pkl")
    b, _ = safe_load(tmp_path / "pk" / "deformable_plate_test.pkl")
    assert all(np.array_equal(x, y) for x, y in zip(a[0]["pcd_points"], b[0]["pcd_points"], strict=True))
    assert cli.main(["import", str(src), "--task", "tissue", "--out", str(tmp_path / "no")]) == 2
    assert "wrong --task" in capsys.readouterr().err and not (tmp_path / "no").exists()


# --- refused files ------------------------------------------------------------------------------------------

class _RunsACommand:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _no_output(folder: Path) -> None:
    assert not folder.exists() or list(folder.iterdir()) == [], list(folder.iterdir())


def test_malicious_pickle_is_refused_without_running(tmp_path, capsys):
    marker = tmp_path / "pwned"

    def plant(data):  # deep inside an otherwise valid file
        data[0]["pcd_colors"] = [_RunsACommand(marker)] + data[0]["pcd_colors"][1:]

    src = _edited_reference(tmp_path / "ref", "plate", plant, split="val")
    with pytest.raises(UnsafePickleError, match=r"deformable_plate_val.pkl: refused global (posix|os)\.system"):
        import_pickles(src, "plate", tmp_path / "out")
    assert not marker.exists()
    _no_output(tmp_path / "out")
    assert cli.main(["import", str(src), "--task", "plate", "--out", str(tmp_path / "out")]) == 2
    assert "refused global" in capsys.readouterr().err and not marker.exists()
    _no_output(tmp_path / "out")


@pytest.mark.parametrize("obj, refused", [
    (torch.nn.Parameter(torch.zeros(2)), "torch._utils._rebuild_parameter"),
    (pickle, "builtins.__import__"),
    (Path("/tmp"), "pathlib"),
])
def test_other_globals_are_refused_by_name(obj, refused, tmp_path):
    p = tmp_path / "x.pkl"
    try:
        p.write_bytes(pickle.dumps(obj))
    except (TypeError, pickle.PicklingError):  # a module does not pickle: name a callable by hand
        p.write_bytes(b"\x80\x02cbuiltins\n__import__\nX\x02\x00\x00\x00os\x85R.")
    with pytest.raises(UnsafePickleError, match=refused.replace(".", r"\.")):
        safe_load(p)


def test_numpy1_names_and_torch_tensors_are_read(tmp_path):
    a = np.arange(12.0).reshape(3, 4)
    p = tmp_path / "np1.pkl"
    p.write_bytes(pickle.dumps({"a": a, "s": np.float32(2.5)}, protocol=2).replace(b"numpy._core", b"numpy.core"))
    got, sha = safe_load(p)
    assert np.array_equal(got["a"], a) and got["s"] == 2.5 and sha == _sha(p)
    t = torch.arange(24, dtype=torch.float64).reshape(4, 6)[1:, ::2]
    for proto in (2, 4, 5):
        p.write_bytes(pickle.dumps([t, torch.tensor([1, 2]), torch.tensor([True])], protocol=proto))
        got, _ = safe_load(p)
        assert isinstance(got[0], np.ndarray) and np.array_equal(got[0], t.numpy()) and got[1].dtype == np.int64


def test_python2_numpy_pickles_are_read(tmp_path):
    """Protocol 2 as Python 2 wrote it: numpy.core names, the array's bytes as a Python 2 str."""
    raw = np.arange(4.0).tobytes()
    p = tmp_path / "py2.pkl"
    p.write_bytes(b"\x80\x02cnumpy.core.multiarray\n_reconstruct\nq\x00cnumpy\nndarray\nq\x01K\x00\x85q\x02U\x01b"
                  b"\x87q\x03Rq\x04(K\x01K\x04\x85cnumpy\ndtype\nU\x02f8K\x00K\x01\x87Rq\x05(K\x03U\x01<NNN"
                  b"J\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tbI00\nT" + len(raw).to_bytes(4, "little") + raw + b"tb.")
    assert np.array_equal(safe_load(p)[0], np.arange(4.0))


def test_torch_tensor_trajectories_import(tmp_path):
    numpy_nodes = []

    def to_torch(data):
        numpy_nodes.extend(x.copy() for x in data[0]["nodes_grid"])
        data[0]["nodes_grid"] = [torch.from_numpy(x) for x in numpy_nodes]

    src = _edited_reference(tmp_path / "ref", "plate", to_torch)
    out = import_pickles(src, "plate", tmp_path / "out").paths["train"]
    assert np.array_equal(TrajectoryFile(out, normalized=False)[0].mesh_pos, np.stack(numpy_nodes))


def _break(key, value):
    def edit(d):
        d[key] = value(d) if callable(value) else value
    return edit


MALFORMED = {
    "nan position": (_break("nodes_grid", lambda d: [x * np.nan if t == 2 else x
                                                     for t, x in enumerate(d["nodes_grid"])]),
                     r"trajectory 1, key 'nodes_grid\[2\]': contains NaN or Inf"),
    "inf collider": (_break("nodes_collider", lambda d: [x + np.inf for x in d["nodes_collider"]]),
                     r"trajectory 1, key 'nodes_collider\[0\]': contains NaN or Inf"),
    "3d plate": (_break("nodes_grid", lambda d: [np.zeros((81, 3))] * len(d["nodes_grid"])),
                 r"trajectory 1, key 'nodes_grid': expected T\+1 × \[K, 2\] positions, got shape \(4, 81, 3\)"),
    "ragged steps": (_break("nodes_grid", lambda d: d["nodes_grid"][:2] + [np.zeros((80, 2))] * 2),
                     r"trajectory 1, key 'nodes_grid': step 2 has shape \(80, 2\), step 0 has \(81, 2\)"),
    "nu out of range": (_break("poisson_ratio", 0.7), r"trajectory 1, key 'poisson_ratio': ν = 0.7"),
    "nu nan": (_break("poisson_ratio", float("nan")), r"trajectory 1, key 'poisson_ratio': ν = nan"),
    "nu not a number": (_break("poisson_ratio", "0.3"), r"trajectory 1, key 'poisson_ratio': expected one number"),
    "edge outside": (_break("edge_index_grid", lambda d: d["edge_index_grid"] + 1),
                     r"trajectory 1, key 'edge_index_grid': indices must lie in \[0, 81\)"),
    "float edges": (_break("edge_index_grid", lambda d: d["edge_index_grid"].astype(float)),
                    r"key 'edge_index_grid': expected an integer array"),
    "triangle outside": (_break("triangles_grid", lambda d: d["triangles_grid"] - 1),
                         r"key 'triangles_grid': indices must lie in \[0, 81\)"),
    "collider face outside": (_break("triangles_collider", lambda d: d["triangles_collider"] + 57),
                              r"key 'triangles_collider': indices must lie in \[0, 57\) \(57 collider nodes\)"),
    "collider steps": (_break("nodes_collider", lambda d: d["nodes_collider"][:-1]),
                       r"key 'nodes_collider': 3 steps, but 'nodes_grid' has 4"),
    "point clouds per step": (_break("pcd_points", lambda d: d["pcd_points"][:-1]),
                              r"key 'pcd_points': expected one point cloud per step \(4\), got 3"),
    "missing key": (lambda d: d.pop("triangles_grid"), r"trajectory 1: missing keys \['triangles_grid'\]"),
    "length": (lambda d: [d.__setitem__(k, d[k] + d[k][-1:]) for k in ("nodes_grid", "nodes_collider", "pcd_points",
                                                                       "pcd_colors")],
               r"different lengths \(3, 4 steps; 3 steps: 3 \(first: deformable_plate_train.pkl trajectory 0\); "
               r"4 steps: 1 \(first: deformable_plate_train.pkl trajectory 1\)\)"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_files_are_refused_naming_trajectory_and_key(case, tmp_path):
    edit, message = MALFORMED[case]
    src = _edited_reference(tmp_path / "ref", "plate", lambda data: edit(data[1]), n=(2, 1, 1))
    with pytest.raises(InteropError, match=message):
        import_pickles(src, "plate", tmp_path / "out")
    _no_output(tmp_path / "out")


def test_different_lengths_are_truncated_on_request(tmp_path):
    src = _edited_reference(tmp_path / "ref", "plate", lambda data: MALFORMED["length"][0](data[1]), n=(2, 1, 1))
    report = import_pickles(src, "plate", tmp_path / "out", truncate=True)
    assert report.truncated_to == 3
    f = TrajectoryFile(report.paths["train"])
    assert [tr.num_steps for tr in f] == [3, 3] and f.attrs["source_truncated_to"] == 3


def test_not_a_list_and_missing_split_are_refused(tmp_path):
    src = _write_reference(tmp_path / "ref", "plate", steps=2, n=(1, 1, 1))
    (src / "deformable_plate_test.pkl").write_bytes(pickle.dumps({"nodes_grid": []}))
    with pytest.raises(InteropError, match="deformable_plate_test.pkl: expected a list of trajectory dicts"):
        import_pickles(src, "plate", tmp_path / "out")
    (src / "deformable_plate_test.pkl").unlink()
    with pytest.raises(FileNotFoundError, match=r"no test split \(deformable_plate_test.pkl\)"):
        import_pickles(src, "plate", tmp_path / "out")
    (src / "deformable_plate_test.pkl").write_bytes(b"not a pickle at all")
    with pytest.raises(ValueError, match="not a readable pickle"):
        import_pickles(src, "plate", tmp_path / "out")
    _no_output(tmp_path / "out")


def test_a_failed_write_leaves_no_file(tmp_path, monkeypatch):
    src = _write_reference(tmp_path / "ref", "plate", steps=2, n=(1, 1, 1))
    real = convert_mod._write_clouds
    calls = []

    def fail_on_test(path, clouds):
        calls.append(path)
        if len(calls) == 3:
            raise OSError("disk full")
        real(path, clouds)

    monkeypatch.setattr(convert_mod, "_write_clouds", fail_on_test)
    with pytest.raises(OSError, match="disk full"):
        import_pickles(src, "plate", tmp_path / "out" / "new")
    assert list((tmp_path / "out").iterdir()) == []  # not even the folder it made


def test_a_gripper_no_node_follows_is_reported(tmp_path):
    def lift(data):  # the gripper drifts off its node
        data[0]["gripper_position"] = [g + [0.0, 0.0, 1e-3 * t] for t, g in enumerate(data[0]["gripper_position"])]

    src = _edited_reference(tmp_path / "ref", "tissue", lift)
    report = import_pickles(src, "tissue", tmp_path / "out")
    assert len(report.warnings) == 1 and "no node follows the gripper" in report.warnings[0]
    assert TrajectoryFile(report.paths["train"])[0].prescribed_mask.sum() == 121
