"""Data-parallel meta-training: 2 gloo processes launched by torchrun on CPU give the θ (and guide
table, and Adam state) of a single-process run over the same global batches, and a 2-rank checkpoint resumes on
1 rank."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.model import ModelConfig
from ltsgns_pyro.tasks import BatchSpec
from ltsgns_pyro.train import DataConfig, EvalConfig, RunConfig, TrainConfig, train
from ltsgns_pyro.train.checkpoint import load_checkpoint, save_checkpoint
from ltsgns_pyro.train.components import build_model, load_tasks
from ltsgns_pyro.train.distributed import rank_positions, shard_spec

ROOT = Path(__file__).resolve().parents[1]

# float64 so that the only difference between the runs, the order of floating-point sums, stays far below 1e-5
CFG = RunConfig(
    model=ModelConfig(latent=8, num_blocks=1, repeats=1, decoder_hidden=8, decoder_layers=1),
    data=DataConfig(num_anchors=3, batch_cost=6.0, context_max=6, dtype="float64"),
    train=TrainConfig(
        epochs=1, batches_per_epoch=3, lr=1e-2, z_samples=4, samples_per_component=4, validate_every=0, val_iters=1,
        checkpoint_every_steps=0,
    ),
    eval=EvalConfig(iters=1, samples_per_component=4, contexts=(1,), samples=1, calibration_samples=2),
)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("plate_dist")
    generate_dataset("plate", d, sizes=(2, 1, 1), seed=5, workers=1, progress=False, substeps=1)
    return d


def _tensors(ck: dict) -> dict[str, torch.Tensor]:
    out = {f"model.{k}": v for k, v in ck["model"].items()}
    out.update({f"guide.{k}": v for k, v in ck["guide"].items()})
    for i, st in ck["optimizer"]["state"].items():
        out.update({f"adam.{i}.{k}": v for k, v in st.items()})
    return out


def _max_diff(a: dict, b: dict) -> float:
    ta, tb = _tensors(a), _tensors(b)
    assert ta.keys() == tb.keys()
    worst = 0.0
    for k in ta:
        x, y = ta[k], tb[k]
        assert x.shape == y.shape, k
        if x.is_floating_point():
            both_nan = torch.isnan(x) & torch.isnan(y)
            worst = max(worst, float((x - y).abs().masked_fill(both_nan, 0).max()) if x.numel() else 0.0)
        else:
            assert torch.equal(x, y), k
    return worst


def _metrics(path: Path) -> dict[str, np.ndarray]:
    head, *rows = [ln.split(",") for ln in path.read_text().splitlines()]
    return {c: np.array([float(r[i]) for r in rows]) for i, c in enumerate(head)}


def test_shard_spec_partitions_the_global_batch():
    spec = BatchSpec((0, 1, 2, 3, 4), (0, 1, 2, 0, 1), np.arange(10).reshape(5, 2), "train", None, 0, 0)
    parts = [shard_spec(spec, r, 3) for r in range(3)]
    assert [p.traj_index for p in parts] == [(0, 3), (1, 4), (2,)]
    assert parts[2].context_steps.tolist() == [[4, 5]]
    assert sorted(sum((rank_positions(5, r, 3) for r in range(3)), [])) == list(range(5))
    assert shard_spec(spec, 5, 6) is None  # more ranks than tasks: this rank sits the step out


def test_two_gloo_ranks_match_one_process_and_resume_on_one_rank(data_dir, tmp_path):
    cfg_file = tmp_path / "cfg.toml"
    cfg_file.write_text(CFG.to_toml())
    two = tmp_path / "two"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "ltsgns_pyro.train", "--config", str(cfg_file), "--data", str(data_dir), "--out", str(two),
           "--threads", "1", "--quiet"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    ck2 = load_checkpoint(two / "last.pt")
    assert ck2["step"] == 3 and ck2["epoch"] == 1
    assert len((two / "metrics.csv").read_text().splitlines()) == 4  # rank 0 alone logs

    one = tmp_path / "one"
    train(CFG, data_dir, one, progress=False, log=lambda s: None)
    ck1 = load_checkpoint(one / "last.pt")
    d = _max_diff(ck1, ck2)  # θ, guide table and Adam moments; measured 2e-10 (summation order)
    assert d < 1e-5, d
    m1, m2 = _metrics(one / "metrics.csv"), _metrics(two / "metrics.csv")  # global-batch loss, ELBO, acceptance
    for col in ("step", "context_size", "batch_size", "loss", "elbo", "accept", "grad_norm"):
        np.testing.assert_allclose(m2[col], m1[col], rtol=1e-5, atol=1e-8, err_msg=col)
    torch.manual_seed(0)  # what train() does before it builds the model: the untrained θ
    init = build_model(load_tasks(data_dir, CFG, "train"), CFG).state_dict()
    assert max(float((ck1["model"][k] - v).abs().max()) for k, v in init.items()) > 1e-3  # θ really moved

    # a 2-rank checkpoint resumes on 1 rank: extend both runs to 2 epochs (the checkpoint's config says 1)
    cfg2 = replace(CFG, train=replace(CFG.train, epochs=2))
    ck2["config"] = cfg2.to_dict()
    save_checkpoint(two / "last.pt", {k: v for k, v in ck2.items() if k not in ("format", "version")})
    train(cfg2, data_dir, two, resume=True, progress=False, log=lambda s: None)
    ref = tmp_path / "ref"
    train(cfg2, data_dir, ref, progress=False, log=lambda s: None)
    a, b = load_checkpoint(ref / "last.pt"), load_checkpoint(two / "last.pt")
    assert a["step"] == b["step"] == 6
    d = _max_diff(a, b)
    assert d < 1e-5, d
