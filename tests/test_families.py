"""One home per task family: the registry is what the other layers read; a new family is one entry."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from fakes import fake_plate
from pyro import poutine

from ltsgns_pyro.baselines import MeshStepModel
from ltsgns_pyro.baselines.config import BaselineConfig, preset, preset_names
from ltsgns_pyro.cli import build_parser
from ltsgns_pyro.data.hdf5 import DatasetError, Normalization, TrajectoryFile, write_trajectories
from ltsgns_pyro.families import FAMILIES, GraphSettings, TaskFamily, family
from ltsgns_pyro.graph import GraphSpec
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.scenes import generate_plate, generate_tissue
from ltsgns_pyro.scenes.plate import NU_RANGE
from ltsgns_pyro.tasks import TaskSet

TINY = ModelConfig(latent=8, num_blocks=1, repeats=1, decoder_hidden=8, z_dim=2)


def test_the_registry_is_what_the_layers_read():
    assert set(FAMILIES) == {"plate", "tissue"}
    assert (family("plate").generator, family("tissue").generator) == (generate_plate, generate_tissue)
    assert (family("plate").default_splits, family("tissue").default_splits) == ((675, 135, 135), (600, 120, 120))
    assert (family("plate").points_per_cloud, family("tissue").points_per_cloud) == (600, 850)
    for name, fam in FAMILIES.items():
        spec = GraphSpec.for_task(name)
        assert (spec.dim, spec.radius, spec.collider_edges) == (fam.dim, fam.graph.radius, fam.graph.collider_edges)
        assert ModelConfig.for_family(name).sigma == fam.sigma
        assert fam.nu_range == NU_RANGE  # the generators' uniform ν range
    # the paper's decoder width (App. table, docs/spec.md §4): 128 plate, 256 tissue, also in the baselines' presets
    widths = [ModelConfig.for_family(name).decoder_hidden for name in ("plate", "tissue")]
    assert widths == [128, 256]
    assert preset("mgn-mp-tissue-paper").mp == ModelConfig.for_family("tissue", latent=128, num_blocks=5, repeats=2)
    assert family("plate").kinematic_name == "collider_pos" and family("tissue").kinematic_name == "gripper_pos"
    assert build_parser().parse_args(["generate", "tissue", "--out", "x"]).task == "tissue"
    with pytest.raises(ValueError, match="unknown task family 'beam'; known families: plate, tissue"):
        family("beam")
    with pytest.raises(ValueError, match="the 'plate' family is 2D, got dim=3"):
        GraphSpec.for_task("plate", 3)
    with pytest.raises(ValueError, match=r"ModelConfig.for_family\('plate'\): unknown fields \['width'\]"):
        ModelConfig.for_family("plate", width=3)
    with pytest.raises(ValueError, match="TaskFamily.surface"):
        replace(family("plate"), surface="edges")


def sheet(seed: int) -> object:
    """A plate-like trajectory of a made-up family "sheet": no kinematic object at all."""
    tr = fake_plate(seed, steps=8)
    return replace(tr, task="sheet", collider_pos=np.zeros((9, 0, 2)), collider_faces=np.zeros((0, 3), np.int64))


def test_a_third_family_is_one_new_entry(monkeypatch):
    entry = TaskFamily(
        name="sheet",
        dim=2,
        generator=sheet,
        default_splits=(4, 1, 1),
        kinematic_name="none_pos",
        stores_collider_faces=False,
        graph=GraphSettings(has_collider=False),
        points_per_cloud=30,
        collider_occludes=False,
        surface="all",
        sigma=0.05,
        model_preset={"z_dim": 2},
    )
    monkeypatch.setitem(FAMILIES, "sheet", entry)
    ts = TaskSet([sheet(s) for s in range(2)], context="pointcloud", num_anchors=3)
    assert ts.graphs.spec == GraphSpec(dim=2, has_collider=False, collider_edges=False, radius=0.3)
    assert ts.num_points == 30 and torch.equal(ts.surface_nodes, torch.arange(16))
    batch = next(ts.train_batches(0, batch_cost=3.0))
    assert batch.family == "sheet" and batch.point_clouds.shape[2:] == (30, 2)
    assert int(batch.graph.node_type.max()) == 0  # mesh nodes only
    cfg = ModelConfig.for_family("sheet", latent=8, num_blocks=1, repeats=1, decoder_hidden=8)
    assert (cfg.z_dim, cfg.sigma) == (2, 0.05)
    torch.manual_seed(0)
    model = LTSGNS(ts.graphs.spec, cfg)
    tr = poutine.trace(model).get_trace(batch)
    tr.compute_log_prob()
    assert tr.nodes["z"]["value"].shape == (batch.num_tasks, 2)
    assert torch.isfinite(tr.nodes["context"]["log_prob"]).all()
    assert tr.nodes["z"]["scale"] == ts.num_train_tasks / batch.num_tasks


def test_a_third_family_round_trips_through_hdf5_and_the_baselines(monkeypatch, tmp_path):
    entry = TaskFamily(
        name="sheet", dim=2, generator=sheet, default_splits=(2, 0, 0), kinematic_name="none_pos",
        stores_collider_faces=False, graph=GraphSettings(has_collider=False), points_per_cloud=30,
        collider_occludes=False, surface="all", nu_range=(0.0, 0.4), model_preset={"z_dim": 2},
    )
    trajs = [sheet(s) for s in range(2)]
    with pytest.raises(ValueError, match="unknown task family 'sheet'"):  # before registration
        write_trajectories(tmp_path / "x.h5", trajs, task="sheet", split="train",
                           normalization=Normalization.fit(trajs), base_seed=0, nu_mode="discrete")
    monkeypatch.setitem(FAMILIES, "sheet", entry)
    path = write_trajectories(tmp_path / "sheet_train.h5", trajs, task="sheet", split="train",
                              normalization=Normalization.fit(trajs), base_seed=0, nu_mode="discrete")
    back = TrajectoryFile(path, normalized=False)
    assert back.task == "sheet" and len(back) == 2
    for a, b in zip(trajs, back, strict=True):
        assert b.task == "sheet" and b.collider_pos.shape == (9, 0, 2) and b.collider_faces.shape == (0, 3)
        np.testing.assert_array_equal(a.mesh_pos, b.mesh_pos)
        np.testing.assert_array_equal(a.edges, b.edges)
        assert (a.poisson_ratio, a.seed) == (b.poisson_ratio, b.seed)
    with pytest.raises(ValueError, match=r"trajectory 0: Trajectory.task: a 'sheet' trajectory where a 'plate'"):
        write_trajectories(tmp_path / "p.h5", trajs, task="plate", split="train",
                           normalization=Normalization.fit(trajs), base_seed=0, nu_mode="discrete")
    flat3d = replace(trajs[0], mesh_pos=np.zeros((9, 16, 3)), collider_pos=np.zeros((9, 0, 3)))
    with pytest.raises(ValueError, match=r"the 'sheet' family is 2D, got D=3"):
        write_trajectories(tmp_path / "s3.h5", [flat3d], task="sheet", split="train",
                           normalization=Normalization.fit([flat3d]), base_seed=0, nu_mode="discrete")
    # the baselines: presets and configs for the new family, ν mapped from the family's own range
    assert "mgn-mp-sheet-tiny" in preset_names()
    cfg = preset("mgn-m-sheet-paper")
    assert cfg.task == "sheet" and cfg.mp.z_dim == 2 and cfg.mgn.use_material
    assert BaselineConfig(method="mgn", task="sheet").task == "sheet"
    mgn = MeshStepModel.for_task("sheet", 2, trajs[0].edges, None, cfg.mgn)
    assert mgn.nu_range == (0.0, 0.4) and not mgn.spec.has_collider
    monkeypatch.delitem(FAMILIES, "sheet")
    with pytest.raises(DatasetError, match="unknown task 'sheet'"):
        TrajectoryFile(path)
