"""Data-set generation and the command line (docs/spec.md §1–2): files, determinism, rejected draws, show, export."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from ltsgns_pyro import cli
from ltsgns_pyro.data import generate as gen
from ltsgns_pyro.data.hdf5 import TrajectoryFile
from ltsgns_pyro.families import FAMILIES
from ltsgns_pyro.scenes import SimulationError


@pytest.fixture(scope="module")
def plate_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("plate")
    assert cli.main(["generate", "plate", "--out", str(out), "--sizes", "3,1,1", "--seed", "7"]) == 0
    return out


def test_generate_writes_valid_split_files(plate_dir):
    for split, n in (("train", 3), ("val", 1), ("test", 1)):
        f = TrajectoryFile(plate_dir / f"plate_{split}.h5")
        assert len(f) == n and f.task == "plate" and f.split == split
        tr = f[0]
        assert tr.mesh_pos.shape == (51, 81, 2) and tr.collider_pos.shape == (51, 57, 2)
        assert tr.edges.shape == (208, 2) and tr.faces.shape == (128, 3)
        assert np.abs(tr.mesh_pos).max() <= 1.5
        assert tr.seed == gen.trajectory_seed(7, split, 0)


def test_same_seed_same_bytes_with_one_or_two_workers(plate_dir, tmp_path):
    gen.generate_dataset("plate", tmp_path, sizes=(3, 1, 1), seed=7, workers=1, progress=False)
    for split in ("train", "val", "test"):
        name = f"plate_{split}.h5"
        assert (tmp_path / name).read_bytes() == (plate_dir / name).read_bytes()


def test_rejected_draws_are_replaced_and_recorded(tmp_path, monkeypatch):
    bad = gen.trajectory_seed(1, "train", 1)
    real = FAMILIES["plate"].generator

    def flaky(seed, nu="discrete"):
        if seed == bad:
            raise SimulationError(f"element 3 inverted (seed {seed})")
        return real(seed, nu=nu)

    monkeypatch.setitem(FAMILIES, "plate", replace(FAMILIES["plate"], generator=flaky))
    gen.generate_dataset("plate", tmp_path, sizes=(2, 0, 0), seed=1, workers=1, progress=False)
    f = TrajectoryFile(tmp_path / "plate_train.h5")
    assert f[1].seed == gen.trajectory_seed(1, "train", 1, attempt=1)
    assert list(f.attrs["rejected_seeds"]) == [bad]
    with threadpool_limits(limits=1, user_api="blas"):  # generation jobs run BLAS single-threaded (bit-identical)
        direct = real(f[1].seed).mesh_pos
    np.testing.assert_array_equal(f[1].mesh_pos, f.normalization.apply(direct))


def test_show_and_export(plate_dir, tmp_path):
    png = tmp_path / "p.png"
    assert cli.main(["show", str(plate_dir / "plate_train.h5"), "--traj", "1", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert cli.main(["export", str(plate_dir / "plate_train.h5"), "--traj", "0", "--out", str(tmp_path / "t")]) == 0
    assert (tmp_path / "t.xdmf").exists() and (tmp_path / "t_collider.xdmf").exists()


def test_cli_errors_name_the_problem(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["generate", "plate", "--out", str(tmp_path), "--sizes", "3,1"])
    assert "--sizes" in capsys.readouterr().err
    assert cli.main(["show", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "x.png")]) == 2
    assert "nope.h5: no such data file" in capsys.readouterr().err
    assert cli.main(["generate", "plate", "--out", str(tmp_path), "--nu", "soft"]) == 2
    assert "--nu" in capsys.readouterr().err
