"""Sharded generation and merge (docs/spec.md §2): sharded + merged equals the unsharded run bit for bit."""

from __future__ import annotations

import shutil
from dataclasses import replace

import h5py
import numpy as np
import pytest

from ltsgns_pyro import cli
from ltsgns_pyro.data import generate as gen
from ltsgns_pyro.data.hdf5 import DatasetError
from ltsgns_pyro.data.shards import merge_shards, parse_shard, shard_path
from ltsgns_pyro.families import FAMILIES
from ltsgns_pyro.scenes import SimulationError

SIZES = (3, 2, 1)


def h5_contents(path) -> dict:
    """Every dataset (bytes and dtype) and every attribute of a file, keyed by HDF5 path."""
    out = {}
    with h5py.File(path, "r") as f:
        out["/attrs"] = {k: np.asarray(v).tobytes() for k, v in f.attrs.items()}

        def visit(name, obj):
            out[f"{name}/attrs"] = {k: (type(v).__name__, np.asarray(v).tobytes()) for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                out[name] = (obj.dtype.str, obj.shape, obj[()].tobytes())

        f.visititems(visit)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The unsharded run and a 3-way sharded run (via the CLI) with one rejected draw, of the same seed."""
    mp = pytest.MonkeyPatch()
    bad = gen.trajectory_seed(5, "val", 1)
    real = FAMILIES["plate"].generator

    def flaky(seed, nu="discrete"):
        if seed == bad:
            raise SimulationError("element 3 inverted")
        return real(seed, nu=nu)

    mp.setitem(FAMILIES, "plate", replace(FAMILIES["plate"], generator=flaky))
    full = tmp_path_factory.mktemp("full")
    gen.generate_dataset("plate", full, sizes=SIZES, seed=5, workers=1, progress=False)
    sharded = tmp_path_factory.mktemp("sharded")
    for i in range(3):
        args = ["generate", "plate", "--out", str(sharded), "--sizes", "3,2,1", "--seed", "5", "--workers", "1"]
        assert cli.main([*args, "--shard", f"{i}/3"]) == 0
    mp.undo()
    return full, sharded


def test_sharded_and_merged_equals_unsharded(runs, tmp_path):
    full, sharded = runs
    assert sorted(p.name for p in sharded.iterdir())[0] == "plate_test.shard0000-of0003.h5"
    assert not list(sharded.glob("plate_train.h5"))
    out = tmp_path / "merged"
    assert cli.main(["merge", str(sharded), "--out", str(out)]) == 0
    for split in ("train", "val", "test"):
        a, b = h5_contents(full / f"plate_{split}.h5"), h5_contents(out / f"plate_{split}.h5")
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == b[k], f"{split}: {k} differs"
    with h5py.File(full / "plate_val.h5") as f:
        assert len(f.attrs["rejected_seeds"]) == 1  # the rejected draw was exercised


def test_each_trajectory_is_in_exactly_one_shard(runs):
    _, sharded = runs
    seen = []
    for i in range(3):
        with h5py.File(shard_path(sharded, "plate", "train", (i, 3))) as f:
            seen += [int(x) for x in f.attrs["traj_indices"]]
            assert f.attrs["shard_index"] == i and f.attrs["shard_count"] == 3
    assert sorted(seen) == [0, 1, 2]


def _copy(src, dst, skip=()):
    dst.mkdir()
    for p in src.iterdir():
        if p.name not in skip:
            shutil.copy(p, dst / p.name)
    return dst


def test_merge_refuses_incomplete_duplicate_and_foreign_sets(runs, tmp_path):
    _, sharded = runs
    missing = _copy(sharded, tmp_path / "missing", skip={"plate_val.shard0001-of0003.h5"})
    with pytest.raises(DatasetError, match=r"incomplete shard set: split 'val' lacks shards \[1\] of 3"):
        merge_shards(missing)
    assert not list(missing.glob("plate_*.h5")) or all(".shard" in p.name for p in missing.glob("plate_*.h5"))

    foreign = _copy(sharded, tmp_path / "foreign", skip={"plate_train.shard0002-of0003.h5"})
    gen.generate_dataset("plate", tmp_path / "other", sizes=SIZES, seed=6, workers=1, progress=False, shard=(2, 3))
    shutil.copy(shard_path(tmp_path / "other", "plate", "train", (2, 3)), foreign)
    with pytest.raises(DatasetError, match="foreign shard: base_seed=6"):
        merge_shards(foreign)

    dup = _copy(sharded, tmp_path / "dup")
    with h5py.File(dup / "plate_train.shard0001-of0003.h5", "a") as f:
        f.attrs["traj_indices"] = np.array([0])  # claims trajectory 0, which shard 0 holds
    with pytest.raises(DatasetError, match="duplicate trajectory train #0"):
        merge_shards(dup)

    wrong_n = _copy(sharded, tmp_path / "n")
    gen.generate_dataset("plate", wrong_n, sizes=SIZES, seed=5, workers=1, progress=False, shard=(0, 2))
    with pytest.raises(DatasetError, match="foreign shard: shard_count"):
        merge_shards(wrong_n)
    assert cli.main(["merge", str(wrong_n)]) == 2


@pytest.mark.parametrize(
    "text, field",
    [("3/3", "shard index"), ("1/0", "shard count"), ("a/2", "--shard"), ("2", "--shard"), ("-1/2", "--shard")],
)
def test_bad_shard_values_name_the_field(text, field, tmp_path, capsys):
    with pytest.raises(ValueError, match=field):
        parse_shard(text)
    assert cli.main(["generate", "plate", "--out", str(tmp_path), "--sizes", "1,0,0", f"--shard={text}"]) == 2
    err = capsys.readouterr().err
    assert "--shard" in err or field in err
    assert not list(tmp_path.iterdir())


def test_generate_dataset_checks_shard(tmp_path):
    with pytest.raises(ValueError, match="shard: the shard index"):
        gen.generate_dataset("plate", tmp_path, sizes=(1, 0, 0), shard=(1, 1), progress=False)


def test_more_shards_than_trajectories_give_empty_shards_that_merge(tmp_path):
    for i in range(8):
        gen.generate_dataset("plate", tmp_path, sizes=(1, 1, 0), seed=2, workers=1, progress=False, shard=(i, 8))
    full = tmp_path / "full"
    gen.generate_dataset("plate", full, sizes=(1, 1, 0), seed=2, workers=1, progress=False)
    merge_shards(tmp_path)
    for split in ("train", "val", "test"):
        assert h5_contents(full / f"plate_{split}.h5") == h5_contents(tmp_path / f"plate_{split}.h5")
