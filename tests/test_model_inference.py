"""The LTS-GNS model with the generic inference package: GMMGuide through Pyro and through the fast path."""

from __future__ import annotations

import torch
from fakes import fake_plate
from pyro.infer import Predictive, Trace_ELBO

from inference import GMMGuide, SemtruxConfig
from ltsgns_pyro.graph import AnchorGraphBuilder
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.tasks import TaskSet

SMALL = ModelConfig(latent=16, num_blocks=2, repeats=1, decoder_hidden=16, sigma=0.1)


def setup(dtype=torch.float64):
    torch.manual_seed(0)
    ts = TaskSet([fake_plate(s, steps=12) for s in range(3)], AnchorGraphBuilder.for_task("plate", 2), dtype=dtype)
    model = LTSGNS(ts.graphs.spec, SMALL).to(dtype)
    batch = next(ts.test_batches(4))
    cfg = SemtruxConfig(samples_per_component=8)
    return ts, model, batch, cfg


def test_fast_path_equals_the_pyro_model_path():
    _, model, batch, cfg = setup()
    ids = batch.task_ids
    via_pyro = GMMGuide(model, num_tasks=3, config=cfg, seed=5)
    via_target = GMMGuide(model, num_tasks=3, config=cfg, seed=5)
    r1 = via_pyro.update(batch, num_iters=3, task_ids=ids)
    r2 = via_target.update(num_iters=3, task_ids=ids, target=model.target(batch))
    assert r1.num_evals == r2.num_evals == 3 * 3 * 3 * 8  # iterations x tasks x components x samples
    g1, g2 = via_pyro.gmm(ids), via_target.gmm(ids)
    for field in ("log_weights", "means", "chol"):
        torch.testing.assert_close(getattr(g1, field), getattr(g2, field), rtol=1e-7, atol=1e-9)
    assert not torch.equal(g1.means, GMMGuide(model, num_tasks=3, config=cfg, seed=5).gmm(ids).means)
    assert not any(p.grad is not None for p in model.parameters())  # only ∇_z was taken


def test_guide_improves_the_elbo_and_works_with_predictive():
    _, model, batch, cfg = setup(torch.float32)
    guide = GMMGuide(model, num_tasks=3, config=cfg, seed=1)

    def elbo():
        torch.manual_seed(0)
        return -Trace_ELBO(num_particles=64, vectorize_particles=True).loss(model, guide, batch)

    before = elbo()
    guide.update(num_iters=30, task_ids=batch.task_ids, target=model.target(batch))
    after = elbo()
    assert after > before
    z = Predictive(model, guide=guide, num_samples=5, return_sites=["z"])(batch)["z"]
    assert z.shape == (5, 3, 8) and torch.isfinite(z).all()
