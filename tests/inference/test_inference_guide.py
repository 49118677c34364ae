"""GMMGuide as a Pyro guide: Predictive, Trace_ELBO, checkpoints, targets and clear errors."""

from __future__ import annotations

import io

import pyro
import pyro.distributions as dist
import pytest
import torch
from pyro import poutine
from pyro.infer import Predictive, Trace_ELBO

from inference.guide import GMMGuide
from inference.semtrux import SemtruxConfig
from inference.toy_models import make_linear_gaussian


@pytest.fixture(scope="module")
def problem():
    return make_linear_gaussian(16, 8, 8, 0.5, seed=20)


def test_predictive_and_trace_elbo_accept_the_guide(problem):
    guide = GMMGuide(problem.model, 16, config=SemtruxConfig(num_components=1))
    guide.update(*problem.args, num_iters=40)
    z = Predictive(problem.model, guide=guide, num_samples=4000, parallel=True)(*problem.args)["z"]
    assert z.shape == (4000, 16, 8)
    torch.testing.assert_close(z.mean(0), problem.mean, atol=0.06, rtol=0)
    seq = Predictive(problem.model, guide=guide, num_samples=3, return_sites=["z", "y"])(*problem.args)
    assert seq["z"].shape == (3, 16, 8) and seq["y"].shape == (3, 16, 8)
    # at the exact posterior the ELBO equals the log evidence, with no Monte-Carlo spread
    elbo = -Trace_ELBO(num_particles=8, vectorize_particles=True).loss(problem.model, guide, *problem.args)
    assert abs(elbo - float(problem.log_evidence.sum())) < 1e-6
    assert abs(-Trace_ELBO().loss(problem.model, guide, *problem.args) - elbo) < 1e-6


def test_state_dict_round_trip_is_exact(problem):
    guide = GMMGuide(problem.model, 16, seed=3)
    guide.update(*problem.args, num_iters=3)
    buf = io.BytesIO()
    torch.save(guide.state_dict(), buf)
    buf.seek(0)
    other = GMMGuide(problem.model, 16, seed=99)
    other.load_state_dict(torch.load(buf))
    for name, value in guide.state_dict().items():
        assert torch.equal(value, other.state_dict()[name]), name
    guide.update(*problem.args, num_iters=2)
    other.update(*problem.args, num_iters=2)  # same seed and counters restored: identical continuation
    assert torch.equal(guide.means, other.means) and torch.equal(guide.chol, other.chol)


def test_reset_from_prior_is_seeded_and_selective(problem):
    guide = GMMGuide(problem.model, 16, seed=1)
    init = guide.means.clone()
    assert abs(float(init.std()) - 1) < 0.2 and torch.all(guide.chol == torch.eye(8, dtype=torch.float64))
    guide.update(*problem.args, num_iters=3)
    guide.reset_from_prior(torch.tensor([0, 5]))
    assert torch.equal(guide.means[[0, 5]], init[[0, 5]]) and not torch.equal(guide.means[1], init[1])
    assert torch.all(guide.stepsize[[0, 5]] == guide.config.initial_stepsize) and torch.all(guide.step[[0, 5]] == 0)
    assert not torch.equal(GMMGuide(problem.model, 16, seed=2).means, init)


def test_update_of_a_subset_touches_only_those_rows(problem):
    A, y, sigma, mask = problem.args
    guide = GMMGuide(problem.model, 100, seed=0)
    before = guide.means.clone()
    ids = torch.tensor([90, 3, 42])
    guide.update(A[:3], y[:3], sigma, mask[:3], num_iters=2, task_ids=ids)
    changed = (guide.means != before).flatten(1).any(-1)
    assert changed[ids].all() and changed.sum() == 3
    with pytest.raises(ValueError, match=r"plate 'tasks' has size 3 but this GMMGuide's table has 100 rows"):
        guide(A[:3], y[:3], sigma, mask[:3])


def test_callable_target_matches_the_model_path(problem):
    A, y, sigma, _ = problem.args

    def fast_logp(z):  # z [S, B, d] -> log p~ [S, B]
        prior = dist.Normal(0.0, 1.0).log_prob(z).sum(-1)
        return prior + dist.Normal((A @ z.unsqueeze(-1)).squeeze(-1), sigma).log_prob(y).sum(-1)

    g1, g2 = GMMGuide(problem.model, 16, seed=4), GMMGuide(problem.model, 16, seed=4)
    r1 = g1.update(*problem.args, num_iters=3)
    r2 = g2.update(num_iters=3, target=fast_logp)
    torch.testing.assert_close(g1.means, g2.means, atol=1e-9, rtol=1e-9)
    assert r1.num_evals == r2.num_evals == 3 * 3 * 40 * 16
    with pytest.raises(ValueError, match=r"shape \[S=120, B=16\]"):
        g2.update(num_iters=1, target=lambda z: z.sum(-1).sum(0))


class ParamModel(pyro.nn.PyroModule):
    def __init__(self):
        super().__init__()
        self.lin = pyro.nn.PyroModule[torch.nn.Linear](8, 4)

    def forward(self, y):
        with pyro.plate("tasks", y.shape[0]):
            z = pyro.sample("z", dist.Normal(torch.zeros(8), 1.0).to_event(1))
            pyro.sample("y", dist.Normal(self.lin(z), 0.5).to_event(1), obs=y)


def test_no_model_parameter_accumulates_gradient():
    model = ParamModel()
    y = torch.randn(5, 4)
    guide = GMMGuide(model, 5)
    guide.update(y, num_iters=2)
    assert all(p.grad is None for p in model.parameters())
    assert not any("lin" in k for k in guide.state_dict())  # the model is not a submodule of the guide


def bad_models():
    def no_plate(x):
        return pyro.sample("z", dist.Normal(torch.zeros(8), 1.0).to_event(1))

    def matrix_site(x):
        with pyro.plate("tasks", 3):
            return pyro.sample("z", dist.Normal(torch.zeros(2, 8), 1.0).to_event(2))

    def scalar_site(x):
        with pyro.plate("tasks", 3):
            return pyro.sample("z", dist.Normal(0.0, 1.0))

    return no_plate, matrix_site, scalar_site


def test_bad_inputs_give_clear_errors(problem):
    guide = GMMGuide(problem.model, 16, site="w")
    with pytest.raises(KeyError, match="no sample site named 'w'.*'z'"):
        guide.update(*problem.args)
    no_plate, matrix_site, scalar_site = bad_models()
    with pytest.raises(ValueError, match="task plate at dim -1"):
        GMMGuide(no_plate, 3).update(None)
    with pytest.raises(ValueError, match=r"vector per task.*event_shape \[2, 8\]"):
        GMMGuide(matrix_site, 3).update(None)
    with pytest.raises(ValueError, match=r"vector per task.*event_shape \[\]"):
        GMMGuide(scalar_site, 3).update(None)
    with pytest.raises(ValueError, match="dimension 8 but the guide was built for dim=4"):
        GMMGuide(problem.model, 16, config=SemtruxConfig(dim=4)).update(*problem.args)
    good = GMMGuide(problem.model, 16)
    with pytest.raises(ValueError, match="check that task_ids match the model's task plate"):
        good.update(*problem.args, task_ids=torch.arange(10))
    with pytest.raises(IndexError, match=r"\[0, 16\)"):
        good.update(*problem.args, task_ids=torch.arange(1, 17))
    with pytest.raises(ValueError, match="distinct"):
        good.update(*problem.args, task_ids=torch.zeros(16, dtype=torch.long))
    with pytest.raises(KeyError, match="unknown SEMTRUX variant"):
        SemtruxConfig.variant("NOPE")
    with pytest.raises(ValueError, match="samples_per_component >= 2"):
        SemtruxConfig(samples_per_component=1)


def _subsampled_model(x, y, ids=None, subsample_size=None):
    with pyro.plate("tasks", x.shape[0], subsample=ids, subsample_size=subsample_size) as idx:
        z = pyro.sample("z", dist.Normal(torch.zeros(2), 1.0).to_event(1))
        pyro.sample("y", dist.Normal(z[..., :1] * x[idx] + z[..., 1:], 0.1).to_event(1), obs=y[idx])


def test_guide_follows_a_subsampling_plate_given_or_drawn():
    g = torch.Generator().manual_seed(0)
    x = torch.linspace(-1, 1, 4).expand(10, 4)
    y = 0.3 * x + 0.1 * torch.randn(10, 4, generator=g)
    guide = GMMGuide(_subsampled_model, 10, config=SemtruxConfig(num_components=2, dim=2), seed=0)
    ids = torch.tensor([7, 2, 5])
    guide.update(x, y, ids, num_iters=3)  # rows read from the plate; the plate's N/B factor is divided out
    ref = GMMGuide(_subsampled_model, 10, config=SemtruxConfig(num_components=2, dim=2), seed=0)

    def fast(z):  # per-task log p~ of rows ids, unscaled
        lik = dist.Normal(z[..., :1] * x[ids] + z[..., 1:], 0.1).log_prob(y[ids]).sum(-1)
        return dist.Normal(0.0, 1.0).log_prob(z).sum(-1) + lik

    ref.update(num_iters=3, target=fast, task_ids=ids)
    torch.testing.assert_close(guide.means, ref.means, rtol=1e-6, atol=1e-7)  # model path runs in float32
    tr = poutine.trace(guide).get_trace(x, y, ids)
    assert tr.nodes["z"]["scale"] == 10 / 3 and tr.nodes["z"]["value"].shape == (3, 2)
    # a plate that draws its own subsample: the guide draws it and Pyro replays it into the model
    gtr = poutine.trace(guide).get_trace(x, y, None, 4)
    mtr = poutine.trace(poutine.replay(_subsampled_model, trace=gtr)).get_trace(x, y, None, 4)
    assert torch.equal(gtr.nodes["tasks"]["value"], mtr.nodes["tasks"]["value"]) and mtr.nodes["z"]["scale"] == 2.5
    with pytest.raises(ValueError, match="draws a new subsample on every call"):
        guide.update(x, y, None, 4)


def test_site_info_follows_the_models_dtype_and_batch_size(monkeypatch):
    """The guide samples in the model's current dtype (e.g. after ``model.double()``) and sizes, not the first's."""
    import inference.guide as guide_module

    prototypes = []
    inspect = guide_module.inspect_site
    monkeypatch.setattr(guide_module, "inspect_site", lambda *a: prototypes.append(a[1][0].dtype) or inspect(*a))

    def model(x):
        with pyro.plate("tasks", 6, subsample=torch.arange(x.shape[0])):
            z = pyro.sample("z", dist.Normal(torch.zeros(2, dtype=x.dtype), 1.0).to_event(1))
            pyro.sample("y", dist.Normal(z, 1.0).to_event(1), obs=x)

    guide = GMMGuide(model, 6, config=SemtruxConfig(dim=2, num_components=2), seed=0)
    x32 = torch.zeros(4, 2)
    assert guide(x32).dtype == torch.float32 and guide.site_info(x32).num_tasks == 4
    assert guide(x32[:3]).shape == (3, 2) and guide.site_info(x32[:3]).num_tasks == 3
    info = guide.site_info(x32.double()[:2])
    assert (info.dtype, info.num_tasks, info.full_size) == (torch.float64, 2, 6)
    tr = poutine.trace(guide).get_trace(x32.double())
    assert tr.nodes["z"]["value"].dtype == torch.float64 and tr.log_prob_sum().dtype == torch.float64
    assert guide(x32).dtype == torch.float32  # and back
    # the full prototype trace runs only when the dtype changes, not per call or batch size
    assert prototypes == [torch.float32, torch.float64, torch.float32]
