"""The public API of ``ltsgns_pyro`` and ``inference``: every name resolves, ``import ltsgns_pyro`` stays cheap, and
load_run / infer_latent / predict give what the evaluation path computes, on a tiny trained run."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch

import ltsgns_pyro
from ltsgns_pyro.evaluate import LTSGNSPredictor
from ltsgns_pyro.model import ModelConfig
from ltsgns_pyro.train import DataConfig, EvalConfig, RunConfig, TrainConfig
from ltsgns_pyro.train.loop import make_predictor

TINY = RunConfig(
    model=ModelConfig(latent=8, num_blocks=1, repeats=1, decoder_hidden=8, decoder_layers=1, decoder_init_scale=0.01),
    data=DataConfig(num_anchors=3, batch_cost=6.0, context_max=8),
    train=TrainConfig(epochs=1, batches_per_epoch=3, lr=1e-3, z_samples=4, samples_per_component=4,
                      validate_every=1, val_iters=2),
    eval=EvalConfig(iters=3, samples_per_component=4, contexts=(5,), samples=2, calibration_samples=6),
)


def test_every_public_name_resolves_and_import_is_cheap():
    for name in ltsgns_pyro.__all__:
        assert getattr(ltsgns_pyro, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ltsgns_pyro.nope  # noqa: B018
    code = "import sys, ltsgns_pyro; print('torch' in sys.modules, 'pyro' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_inference_exports_the_guide_semtrux_svi_nuts_and_compare():
    import inference

    for name in ("GMMGuide", "SemtruxConfig", "VARIANTS", "SVIRunner", "SVI_GUIDES", "GradientGMMGuide",
                 "TaskMVNGuide", "TaskFlowGuide", "nuts_posterior", "compare", "posterior_accuracy"):
        assert name in inference.__all__ and getattr(inference, name) is not None, name
    assert {"AutoNormal", "TaskMVN", "TaskFlow", "GMMGradient"} <= set(inference.SVI_GUIDES)
    assert set(inference.VARIANTS) >= {"SEMTRUX", "SEMTRUX_FIXED", "SAMTRUX"}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    data, out = root / "data", root / "run"
    paths = ltsgns_pyro.generate_dataset("plate", data, sizes=(2, 1, 2), seed=0, workers=1, progress=False)
    assert sorted(paths) == ["test", "train", "val"]
    result = ltsgns_pyro.train(TINY, data, out, seed=0, progress=False, log=lambda s: None)
    assert result.steps == 3
    return data, out


def test_load_run_gives_model_config_and_tasks_in_one_call(run):
    data, out = run
    loaded = ltsgns_pyro.load_run(out, data)
    model, cfg, tasks = loaded
    assert cfg == TINY and loaded.step == 3 and len(tasks) == 2
    assert not any(p.requires_grad for p in model.parameters())
    assert isinstance(tasks, ltsgns_pyro.TaskSet) and tasks.trajectories[0].mesh_pos.shape == (51, 81, 2)
    f = ltsgns_pyro.TrajectoryFile(data / "plate_test.h5")
    torch.testing.assert_close(torch.as_tensor(f[1].mesh_pos), torch.as_tensor(tasks.trajectories[1].mesh_pos))


def test_infer_latent_is_the_evaluations_inference_and_predict_its_draws(run):
    data, out = run
    model, cfg, tasks = ltsgns_pyro.load_run(out, data)
    batch = next(tasks.test_batches(context_size=5, batch_size=len(tasks)))
    post = ltsgns_pyro.infer_latent(model, batch, cfg, seed=7)
    mean, cov = post.mean(), post.covariance()
    assert mean.shape == (2, 8) and cov.shape == (2, 8, 8) and post.iters == 3 and post.sigma == 0.01
    assert bool((torch.linalg.eigvalsh(cov) > 0).all())
    assert post.mixtures().means.shape == (2, 3, 8) and int(post.guide.step[batch.task_ids].min()) == 3
    z = post.sample(500, seed=1)
    assert z.shape == (500, 2, 8) and post.log_prob(z).shape == (500, 2)
    torch.testing.assert_close(z.mean(0), mean, atol=0.35, rtol=0)  # 500 draws: within a few standard errors

    # the same fit as the evaluation's predictor (same config, seed and batch): identical mixtures
    ref = make_predictor(model, batch.num_tasks_total, cfg, 7)
    ref.infer(batch)
    torch.testing.assert_close(ref.guide.moments(batch.task_ids.cpu())[0], mean, rtol=0, atol=0)

    pred = ltsgns_pyro.predict(post, num_samples=cfg.eval.calibration_samples)
    assert pred.draws.shape == (6, 2, 51, 81, 2) and pred.mean.shape == (2, 51, 81, 2)
    assert torch.equal(pred.steps, batch.target_steps)
    fixed = batch.prescribed[:, None, :, None].expand_as(pred.std)
    assert float(pred.std[fixed].abs().max()) == 0.0 and float(pred.std[~fixed].min()) > 0  # spread off the boundary
    lo, hi = pred.interval(0.9)
    assert bool((lo <= pred.mean + 1e-6).all() and (pred.mean <= hi + 1e-6).all())  # float32 rounding
    assert isinstance(ref, LTSGNSPredictor)
    latent = ltsgns_pyro.predict(post, num_samples=cfg.eval.calibration_samples, observation_noise=False)
    torch.testing.assert_close(ref(batch.without_truth(), 2).draws, latent.draws, rtol=0, atol=0)  # the eval's draws
    noise = (pred.draws - latent.draws)[:, ~fixed]
    assert float(noise.std()) == pytest.approx(0.01, rel=0.05) and float(noise.abs().max()) > 0  # σ·ε, σ = 0.01
    mse = float((pred.mean - batch.target_pos).square().mean())
    still = float((batch.anchor_pos[:, None] - batch.target_pos).square().mean())
    assert math.isfinite(mse) and mse < 10 * still  # a barely trained model stays near the anchor state

    sharper = ltsgns_pyro.infer_latent(model, batch, cfg, iters=0, seed=7)  # no iterations: the prior's draw
    assert float(sharper.covariance().diagonal(dim1=-2, dim2=-1).mean()) > float(cov.diagonal(dim1=-2, dim2=-1).mean())


def test_evaluate_run_is_public(run, tmp_path):
    data, out = run
    ev = ltsgns_pyro.evaluate_run(out, data, contexts=(5,), iters=2, out_dir=tmp_path / "eval", progress=False)
    assert math.isfinite(ev.row("ltsgns", 5)["rollout_mse"]) and ev.row("nothing_moves", 5)["rollout_mse"] > 0
    assert (tmp_path / "eval" / "eval.csv").is_file()


def test_the_shipped_plate_model_loads_and_reproduces_its_validation_mse(tmp_path):
    shipped = ltsgns_pyro.pretrained("plate")
    model, cfg, info = shipped
    assert (shipped.path / "model.pt").stat().st_size <= 5 * 2**20
    assert cfg.data.task == "plate" and not any(p.requires_grad for p in model.parameters())
    data = shipped.generate_data(tmp_path / "data")  # the data set it was trained on, from its seed
    mse = shipped.validation_mse(data)
    assert math.isclose(mse, info["val_rollout_mse"], rel_tol=1e-3), (mse, info["val_rollout_mse"])
    test = shipped.tasks(data, "test", max_trajectories=2)
    post = ltsgns_pyro.infer_latent(model, next(test.test_batches(context_size=5)), cfg, iters=10)
    pred = ltsgns_pyro.predict(post, num_samples=4)
    assert pred.mean.shape == (2, 51, 81, 2) and bool(torch.isfinite(pred.draws).all())
    with pytest.raises(ValueError, match="no model 'nope'"):
        ltsgns_pyro.pretrained("nope")
