"""The task plate as Pyro means it: guides x ELBOs x {full batch, subsampled plate} on LTS-GNS.

The model's plate is ``pyro.plate("tasks", size=N, subsample=batch.task_ids)``. Every ELBO estimate is checked
against the closed expression ``(N / B) Σ_b [log p̃_b(z_b) − log q_b(z_b)]`` computed outside Pyro from the model's
fast path (``model.target``) and the guide's own density, at the guide's sample ``z``.
"""

from __future__ import annotations

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch
from fakes import fake_plate
from pyro import poutine
from pyro.infer import SVI, Importance, Predictive, RenyiELBO, Trace_ELBO, TraceGraph_ELBO, TraceMeanField_ELBO
from pyro.infer.autoguide import AutoMultivariateNormal, AutoNormal

from inference import GMMGuide, SemtruxConfig
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.tasks import TaskSet

TINY = ModelConfig(latent=8, num_blocks=1, repeats=1, decoder_hidden=8, z_dim=2, sigma=0.1)
N = 12  # 3 trajectories x 4 anchors: the "train" id space
ELBOS = {
    "Trace_ELBO": lambda: Trace_ELBO(),
    "TraceGraph_ELBO": lambda: TraceGraph_ELBO(),
    "RenyiELBO": lambda: RenyiELBO(alpha=0.5, num_particles=1),  # one particle: equals the ELBO sample
}


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    ts = TaskSet([fake_plate(s, steps=8) for s in range(3)], num_anchors=4, dtype=torch.float64)
    model = LTSGNS(ts.graphs.spec, TINY).double()
    assert ts.num_train_tasks == N
    full = ts.make_batch(np.repeat(range(3), 4), np.tile(range(4), 3), np.tile([[5, 6]], (N, 1)), id_space="train")
    small = ts.make_batch([0, 2], [1, 3], np.array([[4, 6], [5, 7]]), id_space="train")
    other = ts.make_batch([1, 2, 0], [0, 2, 3], np.array([[1, 2], [3, 8], [4, 5]]), id_space="train")
    return ts, model, {"full": full, "small": small, "other": other}


def make_guide(kind, model):
    pyro.clear_param_store()
    if kind == "GMMGuide":
        return GMMGuide(model, N, config=SemtruxConfig(num_components=2, dim=2, samples_per_component=4), seed=3)
    if kind == "AutoNormal":
        return AutoNormal(model, create_plates=model.task_plate, init_scale=0.5)
    return AutoMultivariateNormal(model, init_scale=0.5)


def guide_log_q(kind, guide, z, batch):
    """log q of the guide's sample, per task (unscaled), or one joint value for AutoMultivariateNormal."""
    if kind == "GMMGuide":
        return guide.log_q(z, batch.task_ids)
    if kind == "AutoNormal":
        loc, scale = guide.locs.z[batch.task_ids], guide.scales.z[batch.task_ids]
        return dist.Normal(loc, scale).log_prob(z).sum(-1)
    return guide.get_posterior().log_prob(z.reshape(-1))


def expected_elbo(kind, guide, model, batch, z):
    scale = batch.num_tasks_total / batch.num_tasks
    log_p = model.target(batch)(z.unsqueeze(0))[0]  # [B], the fast path: per task, unscaled
    log_q = guide_log_q(kind, guide, z, batch)
    if kind == "AutoMultivariateNormal":  # one joint latent outside the plate (only valid on the full batch)
        return scale * log_p.sum() - log_q
    return scale * (log_p - log_q).sum()


#: a known Pyro limitation, not a behaviour we rely on (README, "guides x ELBOs" table): RenyiELBO bounds every
#: element of an independent plate separately, so with one joint latent outside the plate
#: (AutoMultivariateNormal) it subtracts the joint log q once per task instead of once. Use Trace_ELBO there.
#: strict: should Pyro change this, the test passes unexpectedly and fails, so this note is revisited.
RENYI_JOINT_LATENT = pytest.mark.xfail(
    strict=True, raises=AssertionError,
    reason="Pyro's RenyiELBO subtracts a joint (outside-the-plate) log q once per plate element",
)


@pytest.mark.parametrize("mode", ["full", "subsampled"])
@pytest.mark.parametrize("elbo", list(ELBOS))
@pytest.mark.parametrize("kind", ["GMMGuide", "AutoNormal", "AutoMultivariateNormal"])
def test_elbo_is_scaled_by_the_plate(setup, kind, elbo, mode, request):
    _, model, batches = setup
    if (kind, elbo, mode) == ("AutoMultivariateNormal", "RenyiELBO", "full"):
        request.applymarker(RENYI_JOINT_LATENT)
    guide = make_guide(kind, model)
    batch = batches["full" if mode == "full" else "small"]
    if kind == "AutoMultivariateNormal" and mode == "subsampled":
        pyro.set_rng_seed(0)
        with pytest.raises(ValueError, match="AutoContinuous guides .* use them on a full, ordered batch"):
            ELBOS[elbo]().loss(model, guide, batch)
        return
    guide(batch)  # autoguides set themselves up on the first call
    pyro.set_rng_seed(1)
    loss = ELBOS[elbo]().loss(model, guide, batch)
    pyro.set_rng_seed(1)
    z = poutine.trace(guide).get_trace(batch).nodes["z"]["value"]
    with torch.no_grad():
        expected = expected_elbo(kind, guide, model, batch, z)
    assert np.isfinite(loss)
    np.testing.assert_allclose(-loss, float(expected), rtol=1e-9, atol=1e-6)


@pytest.mark.parametrize("kind", ["GMMGuide", "AutoNormal"])
def test_svi_across_batches_of_varying_size(setup, kind):
    _, model, batches = setup
    guide = make_guide(kind, model)
    guide(batches["small"])
    start = guide.locs.z.detach().clone() if kind == "AutoNormal" else None  # all N rows
    svi = SVI(model, guide, pyro.optim.Adam({"lr": 0.01}), Trace_ELBO())
    for name in ("small", "other", "small"):
        assert np.isfinite(svi.step(batches[name]))
    if kind == "AutoNormal":  # only the rows of the batches it saw moved
        seen = torch.cat([batches["small"].task_ids, batches["other"].task_ids])
        assert start.shape == (N, 2)
        moved = (guide.locs.z.detach() != start).any(-1)
        assert moved[seen].all() and not moved[~torch.isin(torch.arange(N), seen)].any()


def test_gmm_guide_follows_the_plate_and_checks_its_table(setup):
    ts, model, batches = setup
    guide = make_guide("GMMGuide", model)
    for name in ("small", "other"):
        tr = poutine.trace(guide).get_trace(batches[name])
        assert tr.nodes["z"]["value"].shape == (batches[name].num_tasks, 2)
        assert tr.nodes["z"]["scale"] == N / batches[name].num_tasks
    wrong = GMMGuide(model, ts.num_test_tasks, config=SemtruxConfig(num_components=2, dim=2))
    with pytest.raises(ValueError, match=r"plate 'tasks' has size 12 but this GMMGuide's table has 3 rows: build"):
        wrong(batches["small"])
    test_batch = next(ts.test_batches(2))  # the "test" id space: its own table
    assert test_batch.id_space == "test" and test_batch.num_tasks_total == ts.num_test_tasks == 3
    assert wrong(test_batch).shape == (3, 2)
    with pytest.raises(ValueError, match="size 3 but this GMMGuide's table has 12 rows"):
        guide(test_batch)
    # SEMTRUX on the model path reads the rows from the plate; the fast path takes them explicitly, same result
    a, b = make_guide("GMMGuide", model), make_guide("GMMGuide", model)
    a.update(batches["small"], num_iters=2)
    b.update(num_iters=2, target=model.target(batches["small"]), task_ids=batches["small"].task_ids)
    torch.testing.assert_close(a.means, b.means, rtol=1e-7, atol=1e-9)
    changed = (a.means != make_guide("GMMGuide", model).means).flatten(1).any(-1)
    assert changed.nonzero().flatten().tolist() == sorted(batches["small"].task_ids.tolist())


def test_importance_weights_and_scale_mask_handlers(setup):
    _, model, batches = setup
    batch = batches["other"]
    guide = make_guide("GMMGuide", model)
    pyro.set_rng_seed(2)
    imp = Importance(model, guide, num_samples=3).run(batch)
    for tr, log_w in zip(imp.exec_traces, imp.log_weights, strict=True):
        with torch.no_grad():
            expected = expected_elbo("GMMGuide", guide, model, batch, tr.nodes["z"]["value"])
        np.testing.assert_allclose(float(log_w), float(expected), rtol=1e-9)
    pyro.set_rng_seed(4)
    base = Trace_ELBO().loss(model, guide, batch)
    pyro.set_rng_seed(4)
    scaled = Trace_ELBO().loss(poutine.scale(model, scale=0.25), poutine.scale(guide, scale=0.25), batch)
    np.testing.assert_allclose(scaled, 0.25 * base, rtol=1e-12)
    keep = torch.tensor([True, False, True])
    pyro.set_rng_seed(4)
    masked = Trace_ELBO().loss(poutine.mask(model, mask=keep), poutine.mask(guide, mask=keep), batch)
    pyro.set_rng_seed(4)
    z = poutine.trace(guide).get_trace(batch).nodes["z"]["value"]
    with torch.no_grad():
        per_task = model.target(batch)(z[None])[0] - guide.log_q(z, batch.task_ids)
    np.testing.assert_allclose(-masked, float(N / 3 * per_task[keep].sum()), rtol=1e-9)


def test_trace_mean_field_elbo_refuses_the_mixture_guide(setup):
    _, model, batches = setup
    with pytest.raises(NotImplementedError, match="fully reparameterized"):
        TraceMeanField_ELBO().loss(model, make_guide("GMMGuide", model), batches["small"])


def test_posterior_predictive_trajectory_and_context(setup):
    ts, model, _ = setup
    batch = next(ts.test_batches(2))  # anchor 0, C = 2, targets at every frame
    guide = GMMGuide(model, ts.num_test_tasks, config=SemtruxConfig(num_components=2, dim=2))
    pyro.set_rng_seed(0)
    out = Predictive(model, guide=guide, num_samples=200, parallel=True)(batch, observe=False)
    S, B, C, Q = 200, 3, 2, ts.num_steps + 1
    assert out["z"].shape == (S, B, 2) and out["trajectory"].shape == (S, B, Q, 16, 2)
    assert out["context"].shape == (S, B, C, 16, 2)
    with torch.no_grad():
        np.testing.assert_allclose(out["trajectory"][0], model.predict(batch, out["z"][0]), rtol=1e-10, atol=1e-12)
    at_context = out["trajectory"][:, torch.arange(B)[:, None], batch.context_steps]  # [S, B, C, N, D]
    resid = (out["context"] - at_context) / TINY.sigma  # Normal(ŷ, σ) noise around the predicted mesh
    assert abs(float(resid.mean())) < 0.02 and abs(float(resid.std()) - 1) < 0.02
    assert not torch.allclose(out["context"][0], batch.context_pos)
    steps = torch.tensor([0, 4, 8])
    with torch.no_grad():
        tr = poutine.trace(model).get_trace(batch, steps=steps)
    assert tr.nodes["trajectory"]["value"].shape == (B, 3, 16, 2)
    np.testing.assert_allclose(tr.nodes["trajectory"]["value"][:, 0], batch.anchor_pos, atol=1e-10)  # ŷ(0) = y0


def test_gmm_guide_follows_model_double():
    """After ``model.double()`` the guide samples (and scores) in float64: it does not keep the first dtype."""
    trajs = [fake_plate(s, steps=8) for s in range(2)]
    ts32, ts64 = TaskSet(trajs, num_anchors=2), TaskSet(trajs, num_anchors=2, dtype=torch.float64)
    torch.manual_seed(0)
    model = LTSGNS(ts32.graphs.spec, TINY)
    guide = GMMGuide(model, ts32.num_test_tasks, config=SemtruxConfig(num_components=2, dim=2), seed=0)
    assert guide(next(ts32.test_batches(2))).dtype == torch.float32
    model.double()
    batch = next(ts64.test_batches(2))
    tr = poutine.trace(guide).get_trace(batch)
    assert tr.nodes["z"]["value"].dtype == torch.float64
    elbo = -Trace_ELBO().loss(model, guide, batch)
    assert np.isfinite(elbo)
