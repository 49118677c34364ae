"""Sub-steps by accuracy and bad input (docs/spec.md §1): overrides, recording, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from ltsgns_pyro import cli
from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.data.hdf5 import TrajectoryFile
from ltsgns_pyro.scenes import EffectSpec, Scene, Simulator, build_plate_scene, generate_tissue
from ltsgns_pyro.scenes.refinement import relative_rms


def test_substeps_override_is_used_and_recorded(tmp_path):
    scene, _ = build_plate_scene(0, substeps=5)
    assert Simulator(scene).substeps == 5
    generate_dataset("plate", tmp_path, sizes=(1, 0, 0), seed=2, workers=1, progress=False, substeps=3)
    f = TrajectoryFile(tmp_path / "plate_train.h5")
    assert f[0].params["substeps"] == 3
    generate_dataset("plate", tmp_path / "d", sizes=(1, 0, 0), seed=2, workers=1, progress=False)
    assert TrajectoryFile(tmp_path / "d" / "plate_train.h5")[0].params["substeps"] == 2  # the default


@pytest.mark.parametrize("bad", ["0", "-2", "two"])
def test_cli_substeps_must_be_positive(tmp_path, capsys, bad):
    with pytest.raises(SystemExit):
        cli.main(["generate", "plate", "--out", str(tmp_path), "--substeps", bad])
    assert "--substeps" in capsys.readouterr().err


def test_generate_dataset_rejects_bad_substeps(tmp_path):
    with pytest.raises(ValueError, match="substeps: must be an integer >= 1"):
        generate_dataset("plate", tmp_path, sizes=(1, 0, 0), substeps=0, progress=False)


@pytest.mark.parametrize("field,value", [("youngs_modulus", float("nan")), ("youngs_modulus", -1.0),
                                         ("density", 0.0), ("dt", float("nan")), ("poisson_ratio", float("nan")),
                                         ("substeps", 0), ("min_substeps", -1)])
def test_scene_rejects_bad_scalars_naming_the_field(field, value):
    nodes = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    kw = {"youngs_modulus": 1.0, "poisson_ratio": 0.3, field: value}
    with pytest.raises(ValueError, match=field):
        Scene(nodes, np.array([[0, 1, 2]]), effects=[EffectSpec("elasticity"), EffectSpec("lumped_mass")], **kw)


@pytest.mark.parametrize("spec,match", [
    (EffectSpec("disk_contact", {"radius": float("nan"), "center": (0, 2), "velocity": (0, -1)}), "radius"),
    (EffectSpec("disk_contact", {"radius": 0.2, "center": (0, float("nan")), "velocity": (0, -1)}), "center"),
    (EffectSpec("disk_contact", {"radius": 0.2, "center": (0, 2), "velocity": (0, -1), "kappa": -1.0}), "kappa"),
    (EffectSpec("rayleigh_damping", {"alpha": float("nan")}), "alpha"),
    (EffectSpec("gravity", {"g": (0.0, float("nan"))}), "g must be finite"),
])
def test_effects_reject_bad_parameters_naming_the_field(spec, match):
    scene, _ = build_plate_scene(0)
    scene.effects.append(spec)
    with pytest.raises(ValueError, match=match):
        Simulator(scene)


@pytest.mark.slow
@pytest.mark.parametrize("seed,nu", [(1, 0.49), (2, 0.0)])
def test_tissue_default_substeps_within_one_percent_of_4x(seed, nu):
    a = generate_tissue(seed, nu)
    b = generate_tissue(seed, nu, substeps=4 * a.params["substeps"])
    assert relative_rms(a, b) <= 0.01
