"""The Pyro model (docs/spec.md §5): site shapes, vectorised samples, encoder reuse, gradients, Chamfer, bad input."""

from __future__ import annotations

from dataclasses import replace

import pyro
import pyro.distributions as dist
import pytest
import torch
from fakes import fake_plate
from pyro import poutine
from pyro.infer import Predictive, Trace_ELBO

from ltsgns_pyro.graph import AnchorGraphBuilder
from ltsgns_pyro.likelihood import chamfer_distance, chamfer_log_factor
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.tasks import TaskSet

SMALL = ModelConfig(latent=16, num_blocks=2, repeats=1, decoder_hidden=16)


def make(context="mesh", dtype=torch.float32, config=SMALL, steps=12, n=3):
    torch.manual_seed(0)
    ts = TaskSet(
        [fake_plate(s, steps=steps) for s in range(n)],
        AnchorGraphBuilder.for_task("plate", 2),
        context=context,
        dtype=dtype,
        num_points=40,
    )
    model = LTSGNS(ts.graphs.spec, config).to(dtype)
    return ts, model


def site_shapes(model, batch, samples=None):
    if samples is None:
        tr = poutine.trace(model).get_trace(batch)
    else:
        with pyro.plate("samples", samples, dim=-2):
            tr = poutine.trace(model).get_trace(batch)
    tr.compute_log_prob()
    return {k: tuple(s["log_prob"].shape) for k, s in tr.nodes.items() if s["type"] == "sample" and k != "tasks"}


@pytest.mark.parametrize("context", ["mesh", "pointcloud"])
def test_trace_shapes_with_and_without_samples(context):
    ts, model = make(context)
    batch = next(ts.test_batches(4))
    assert site_shapes(model, batch) == {"z": (3,), "context": (3,), "trajectory": (3,)}  # test batches: targets
    assert site_shapes(model, batch, samples=5) == {"z": (5, 3), "context": (5, 3), "trajectory": (5, 3)}


def test_target_reuses_encoder_and_matches_the_trace():
    ts, model = make()
    batch = next(ts.test_batches(5))
    z = torch.randn(7, 3, 8)
    calls = []
    hook = model.encoder.register_forward_hook(lambda *a: calls.append(1))
    f = model.target(batch)
    lp = torch.stack([f(z), f(z)])
    hook.remove()
    assert len(calls) == 1  # encoder ran once for two evaluations of 7 x 3 latents
    with pyro.plate("samples", 7, dim=-2):
        tr = poutine.trace(poutine.condition(model, data={"z": z})).get_trace(batch)
    tr.compute_log_prob()
    joint = tr.nodes["z"]["log_prob"] + tr.nodes["context"]["log_prob"]
    torch.testing.assert_close(lp[0], joint, rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(lp[0], lp[1])


def test_point_cloud_context_decodes_only_the_surface_nodes():
    """The plate's outline is a strict subset of its nodes; the Chamfer factor of the surface-only decode equals
    the one of the full decode sliced to the surface, in the target, log_likelihood and the model's factor site,
    with and without a trajectory site (which still predicts every node)."""
    ts, model = make("pointcloud", dtype=torch.float64)
    batch = next(ts.test_batches(4))
    n_nodes, surface = batch.anchor_pos.shape[1], batch.surface_nodes
    assert 0 < len(surface) < n_nodes
    z = torch.randn(5, batch.num_tasks, 8, dtype=torch.float64)
    enc = model.encode(batch)
    full = model.trajectory(enc, z, batch.anchor_pos, batch.context_times)  # [5, B, C, N, D]
    want = chamfer_log_factor(full[..., surface, :], batch.point_clouds, batch.point_mask, model.config.sigma)
    rows = []
    hook = model.decoder.register_forward_hook(lambda m, a, out: rows.append(a[0].shape[-2]))
    got = model.log_likelihood(batch, z, enc)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-9)
    assert rows == [len(surface)]  # the decoder saw only the surface nodes
    for steps in (None, torch.tensor([0, 3])):
        rows.clear()
        b = replace(batch, target_steps=None, target_pos=None, prescribed_pos=None) if steps is None else batch
        with pyro.plate("samples", 5, dim=-2):
            tr = poutine.trace(poutine.condition(model, data={"z": z})).get_trace(b, steps=steps)
        torch.testing.assert_close(tr.nodes["context"]["fn"].log_factor, want, rtol=1e-12, atol=1e-9)
        if steps is None:
            assert rows == [len(surface)]
        else:
            assert rows == [n_nodes] and tr.nodes["trajectory"]["value"].shape[-2] == n_nodes
    hook.remove()


def test_prediction_starts_at_the_anchor_state():
    ts, model = make()
    batch = next(ts.test_batches(3))
    pred = model.predict(batch, torch.randn(2, 3, 8))
    assert pred.shape == (2, 3, ts.num_steps + 1, 16, 2)
    torch.testing.assert_close(pred[:, :, 0], batch.anchor_pos.expand(2, -1, -1, -1), atol=1e-6, rtol=0)


def test_gradcheck_wrt_z_and_a_parameter():
    ts, model = make(dtype=torch.float64)
    batch = next(ts.test_batches(3))
    z = torch.randn(2, 3, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda z: model.target(batch, sigma=1.0)(z), (z,), eps=1e-6, atol=1e-5)
    name = "decoder.first.weight"
    p0 = dict(model.named_parameters())[name].detach().clone().requires_grad_(True)

    class LogLik(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, z):
            return self.m.log_likelihood(batch, z, sigma=1.0)

    wrapper = LogLik(model)

    def ll_of_param(p):
        return torch.func.functional_call(wrapper, {"m." + name: p}, (z.detach(),))

    assert torch.autograd.gradcheck(ll_of_param, (p0,), eps=1e-6, atol=1e-5)


def test_predictive_and_elbo_with_a_simple_guide():
    ts, model = make()
    batch = next(ts.test_batches(2))

    def guide(batch, encoding=None):
        loc = pyro.param("loc", torch.zeros(batch.num_tasks, 8))
        with pyro.plate("tasks", batch.num_tasks, dim=-1):
            pyro.sample("z", dist.Normal(loc, 0.1).to_event(1))

    pyro.clear_param_store()
    out = Predictive(model, guide=guide, num_samples=4, return_sites=["z"])(batch)
    assert out["z"].shape == (4, 3, 8)
    loss = Trace_ELBO().differentiable_loss(model, guide, batch)
    assert torch.isfinite(loss)


def test_empty_context_is_prior_only():
    ts, model = make()
    batch = next(ts.test_batches(0))
    assert site_shapes(model, batch) == {"z": (3,), "trajectory": (3,)}
    assert site_shapes(model, replace(batch, target_steps=None, target_pos=None, prescribed_pos=None)) == {"z": (3,)}
    z = torch.randn(4, 3, 8)
    torch.testing.assert_close(model.target(batch)(z), dist.Normal(0, 1).log_prob(z).sum(-1))


def test_gmm_prior_option():
    ts, model = make(config=replace(SMALL, prior="gmm"))
    batch = next(ts.test_batches(2))
    assert site_shapes(model, batch, samples=3) == {"z": (3, 3), "context": (3, 3), "trajectory": (3, 3)}
    with pytest.raises(ValueError, match="ModelConfig.prior"):
        ModelConfig(prior="laplace")


def test_chamfer_equals_brute_force_and_handles_padding():
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(4, 5, 2, generator=g), torch.randn(4, 7, 2, generator=g)
    mask = torch.ones(4, 7, dtype=torch.bool)
    mask[1, 4:] = False
    mask[2] = False
    got = chamfer_distance(a, b, mask)
    for i in range(4):
        real = [j for j in range(7) if mask[i, j]]
        if not real:
            assert got[i] == 0
            continue
        d = lambda p, q: float(((p - q) ** 2).sum())  # noqa: E731
        t1 = sum(min(d(a[i, k], b[i, j]) for j in real) for k in range(5)) / 5
        t2 = sum(min(d(a[i, k], b[i, j]) for k in range(5)) for j in real) / len(real)
        assert abs(float(got[i]) - (t1 + t2)) < 1e-5
    x = a.clone().requires_grad_(True)
    chamfer_distance(x, b, mask).sum().backward()
    assert torch.isfinite(x.grad).all()
    assert (x.grad[2] == 0).all()  # empty cloud: no gradient


def test_bad_input_is_named():
    """The batch validates itself on construction; the model checks only that the batch fits it."""
    ts, model = make()
    batch = next(ts.test_batches(3))
    with pytest.raises(ValueError, match="mesh node counts"):
        replace(batch, anchor_pos=batch.anchor_pos[:, :-1])
    with pytest.raises(ValueError, match="anchor_pos: contains NaN"):
        replace(batch, anchor_pos=batch.anchor_pos * float("nan"))
    with pytest.raises(ValueError, match="context_times: must lie in"):
        replace(batch, context_times=batch.context_times + 1.0)
    with pytest.raises(ValueError, match="task_ids: ids repeat"):
        replace(batch, task_ids=torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"task_ids: must be int64 ids in \[0, num_tasks_total=3\)"):
        replace(batch, task_ids=batch.task_ids + 1)
    with pytest.raises(ValueError, match=r"the batch is torch.float32 but the model's parameters are torch.float64"):
        model.double()(batch)
    model.float()
    pred = model.double().predict(batch.to(dtype=torch.float64), torch.zeros(3, 8, dtype=torch.float64))
    assert pred.dtype == torch.float64 and pred.shape == (3, 13, 16, 2)
    with pytest.raises(ValueError, match="ModelConfig.tau_min"):
        ModelConfig(tau_min=0.0)
    with pytest.raises(AttributeError):
        SMALL.sigma = 1.0  # frozen
