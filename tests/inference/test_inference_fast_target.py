"""Cheaper target evaluation without changing the numbers (docs/spec.md §6): the toy models'
closed-form log-densities against the Pyro model path, validation skipped after the first call, the model-path
target reused across ``update`` calls, and the counter-based sampler against a scalar reference."""

from __future__ import annotations

import math

import pyro
import pyro.distributions as dist
import pytest
import torch

from inference import GMMGuide, SemtruxConfig
from inference.rng import _mix_int, derive_seed, task_normal
from inference.semtrux import SemtruxState, run_semtrux
from inference.target import CallableTarget, GradientTarget, PyroModelTarget
from inference.toy_models import make_banana, make_bimodal, make_linear_gaussian

PROBLEMS = {
    "linear_gaussian": lambda: make_linear_gaussian(6, 8, 5, 0.5, seed=1, mask=torch.tensor([1, 0, 1, 1, 0, 1]).bool()),
    "bimodal": lambda: make_bimodal(6, dim=5, seed=1),
    "banana": lambda: make_banana(6, dim=5, beta=0.7, seed=1),
}


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_closed_form_density_equals_the_pyro_model_path(name):
    prob = PROBLEMS[name]()
    d = prob.mean.shape[1]
    z = 1.5 * torch.randn(7, 6, d, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    lp_ref, g_ref = PyroModelTarget(prob.model, prob.args).log_density_and_grad(z)
    target = prob.target()
    assert isinstance(target, GradientTarget)
    lp, g = target.log_density_and_grad(z)
    torch.testing.assert_close(lp, lp_ref, rtol=1e-13, atol=1e-12)  # constants included, masked task too
    torch.testing.assert_close(g, g_ref, rtol=1e-13, atol=1e-12)
    assert target.num_evals == 7 * 6


def test_gradient_target_checks_shapes():
    target = GradientTarget(lambda z: (z.sum(-1), z.sum(-1)))
    with pytest.raises(ValueError, match=r"gradient \[S, B, d=3\]"):
        target.log_density_and_grad(torch.zeros(2, 4, 3, dtype=torch.float64))


def test_semtrux_with_the_fast_target_follows_the_pyro_path():
    prob = make_linear_gaussian(16, 8, 8, 0.5, seed=4)
    ids = torch.arange(16)
    runs = {}
    for name, target in (("pyro", PyroModelTarget(prob.model, prob.args)), ("fast", prob.target())):
        g = GMMGuide(prob.model, 16, seed=0).gmm()
        state = SemtruxState(torch.full((16, 3), 0.05, dtype=torch.float64),
                             torch.full((16, 3), math.nan, dtype=torch.float64), torch.zeros(16, dtype=torch.long))
        runs[name] = run_semtrux(g, state, target, SemtruxConfig(), 15, 0, ids)
    (g_p, _, i_p), (g_f, _, i_f) = runs["pyro"], runs["fast"]
    assert all(torch.equal(a.accepted, b.accepted) for a, b in zip(i_p, i_f, strict=True))
    assert float((g_p.means - g_f.means).abs().max()) < 1e-9 and float((g_p.chol - g_f.chol).abs().max()) < 1e-9
    assert bool(torch.stack([i.accepted for i in i_p]).any())  # the runs moved


def _model(bad_scale: float):
    def model(y):
        with pyro.plate("tasks", y.shape[0], dim=-1):
            z = pyro.sample("z", dist.Normal(y.new_zeros(2), 1.0).to_event(1))
            scale = torch.where(z[..., 0] > 3.0, torch.full_like(z[..., 0], bad_scale), torch.ones_like(z[..., 0]))
            pyro.sample("y", dist.Normal(z[..., 1], scale), obs=y)
            pyro.factor("c", torch.where(z[..., 0] < -3.0, -math.inf, 0.0))
    return model


def test_later_calls_skip_validation_but_still_raise_on_invalid_values():
    y = torch.zeros(3, dtype=torch.float64)
    target = PyroModelTarget(_model(-1.0), (y,))
    ok = torch.zeros(4, 3, 2, dtype=torch.float64)
    lp, _ = target.log_density_and_grad(ok)  # first call: validated
    assert bool(torch.isfinite(lp).all())
    forbidden = ok.clone()
    forbidden[1, 2, 0] = -4.0  # a valid -inf (forbidden region) on an unvalidated call: returned as -inf
    lp2, _ = target.log_density_and_grad(forbidden)
    assert math.isinf(float(lp2[1, 2])) and float(lp2[1, 2]) < 0 and bool(torch.isfinite(lp2[0]).all())
    bad = ok.clone()
    bad[2, 1, 0] = 4.0  # a negative Normal scale at this z: the validation error, naming the model's output
    with pytest.raises(ValueError, match="the model returned NaN"):
        target.log_density_and_grad(bad)


def test_guide_reuses_its_model_path_target_for_the_same_arguments():
    prob = make_linear_gaussian(4, 8, 8, 0.5, seed=2)
    guide = GMMGuide(prob.model, 4, seed=0)
    guide.update(*prob.args, num_iters=1)
    first = guide._last_target
    res = guide.update(*prob.args, num_iters=2)
    assert guide._last_target is first and res.num_evals == 2 * 4 * 120
    guide.update(*(a.clone() if isinstance(a, torch.Tensor) else a for a in prob.args), num_iters=1)
    assert guide._last_target is not first  # other argument objects: a new target
    looped = GMMGuide(prob.model, 4, seed=0)
    for _ in range(4):
        looped.update(*prob.args, num_iters=1)
    one = GMMGuide(prob.model, 4, seed=0)
    one.update(*prob.args, num_iters=4)
    # equal up to rounding: between calls the table's tensors are fresh copies, and BLAS may pick other kernels
    # for other memory layouts (bit-equal on the Intel machines, ~2e-15 apart on an AMD EPYC)
    torch.testing.assert_close(looped.means, one.means, rtol=0, atol=1e-12)
    torch.testing.assert_close(looped.chol, one.chol, rtol=0, atol=1e-12)


def test_task_normal_matches_a_scalar_splitmix_reference():
    ids, steps, stream, n = torch.tensor([0, 5, 2**40]), torch.tensor([0, 3, 7]), 1, 5
    out = task_normal(-7, ids, steps, stream, (n,))
    for b in range(3):
        key = derive_seed(-7, int(ids[b]), int(steps[b]) * 0x1000 + stream)
        # derive_seed masks to 63 bits; the vectorised key keeps all 64: rebuild it unmasked
        k = _mix_int(_mix_int(_mix_int((-7) & (2**64 - 1)) ^ int(ids[b])) ^ (int(steps[b]) * 0x1000 + stream))
        assert k & (2**63 - 1) == key
        m = (n + 1) // 2
        u = [((_mix_int((k + _mix_int(i)) & (2**64 - 1)) >> 11) + 0.5) / 2**53 for i in range(2 * m)]
        ref = [math.sqrt(-2 * math.log(u[i])) * math.cos(2 * math.pi * u[m + i]) for i in range(m)]
        ref += [math.sqrt(-2 * math.log(u[i])) * math.sin(2 * math.pi * u[m + i]) for i in range(m)]
        torch.testing.assert_close(out[b], torch.tensor(ref[:n], dtype=torch.float64), rtol=1e-14, atol=1e-14)


def test_a_chunked_callable_target_is_the_same_function():
    prob = make_linear_gaussian(3, 4, 4, 0.5, seed=1)
    fn = PyroModelTarget(prob.model, prob.args).log_density
    z = torch.randn(10, 3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    whole = CallableTarget(fn)
    lp, grad = whole.log_density_and_grad(z)
    for chunk in (1, 3, 10, 25):
        t = CallableTarget(fn, sample_chunk=chunk)
        lp_c, grad_c = t.log_density_and_grad(z)
        torch.testing.assert_close(lp_c, lp, rtol=1e-13, atol=1e-12)
        torch.testing.assert_close(grad_c, grad, rtol=1e-13, atol=1e-12)
        assert t.num_evals == whole.num_evals == 30
    with pytest.raises(ValueError, match="sample_chunk"):
        CallableTarget(fn, sample_chunk=0)
