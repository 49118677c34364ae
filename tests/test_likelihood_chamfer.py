"""The Chamfer term (docs/spec.md §5) equals the brute-force formula in value, gradient and second derivative: the
searches of ``ltsgns_pyro.nearest`` (every test twice: the compiled CPU search, and the torch searches other
devices use) with padded clouds and masks, empty clouds, broadcast sample dims, near ties; finite differences
through the point-cloud target of the model."""

from __future__ import annotations

import pytest
import torch
from fakes import fake_plate

from ltsgns_pyro.graph import AnchorGraphBuilder
from ltsgns_pyro.likelihood import chamfer_distance
from ltsgns_pyro.model import LTSGNS, ModelConfig
from ltsgns_pyro.nearest import nearest_both_ways
from ltsgns_pyro.tasks import TaskSet


@pytest.fixture(params=["compiled", "torch"], autouse=True)
def search(request, monkeypatch):
    """Run each test with the compiled search and with the torch searches (what a GPU gets)."""
    import ltsgns_pyro.nearest as nearest

    if request.param == "torch":
        monkeypatch.setattr(nearest, "_compiled_kernel", lambda: None)
    return request.param


def brute_force(pred, cloud, mask=None):
    """Dense Chamfer: the full ``[..., P1, P2]`` matrix, masked ``amin`` both ways."""
    d2 = (pred.unsqueeze(-2) - cloud.unsqueeze(-3)).square().sum(-1)
    if mask is None:
        mask = torch.ones(cloud.shape[:-1], dtype=torch.bool)
    mask = mask.expand(d2.shape[:-2] + mask.shape[-1:])
    count = mask.sum(-1)
    t1 = torch.where(mask.unsqueeze(-2), d2, torch.inf).amin(-1).mean(-1)
    t2 = torch.where(mask, d2.amin(-2), 0.0).sum(-1) / count.clamp_min(1)
    return torch.where(count > 0, t1, 0.0) + t2


def scene(seed, dtype, dim=2, spread=0.3, S=6, L=(3, 2), P1=12, P2=40, masked=True):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(*L, P1, dim, generator=g, dtype=dtype)
    pred = base + spread * torch.randn(S, *L, P1, dim, generator=g, dtype=dtype)
    cloud = base[..., torch.randint(0, P1, (P2,), generator=g), :] + 0.05 * torch.randn(*L, P2, dim, generator=g,
                                                                                        dtype=dtype)
    mask = None
    if masked:
        mask = torch.rand(*L, P2, generator=g) > 0.4
        mask[0, 1] = False  # a cloud without real points contributes 0
        cloud = torch.where(mask.unsqueeze(-1), cloud, 1e3)  # padding far away must not matter
    return pred, cloud, mask


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("block", [1 << 18, 50])
def test_chamfer_equals_brute_force(dtype, masked, dim, block, monkeypatch):
    import ltsgns_pyro.nearest as nearest

    monkeypatch.setattr(nearest, "BLOCK_ELEMENTS", block)
    pred, cloud, mask = scene(dim + 10 * masked, dtype, dim, masked=masked)
    pred.requires_grad_(True)
    got, want = chamfer_distance(pred, cloud, mask), brute_force(pred, cloud, mask)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=2e-6, atol=1e-6)
    torch.testing.assert_close(got, want, **tol)
    if masked:
        assert (got[:, 0, 1] == 0).all()
    ga, = torch.autograd.grad(got.sum(), pred)
    gb, = torch.autograd.grad(want.sum(), pred)
    torch.testing.assert_close(ga, gb, rtol=1e-10 if dtype == torch.float64 else 1e-4, atol=1e-6)
    if masked:
        assert (ga[:, 0, 1] == 0).all()  # an empty cloud gives no gradient


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_indices_reach_the_brute_force_minima(dtype):
    """Both directions: the distance at the returned index is the exact minimum (first index on exact ties)."""
    pred, cloud, mask = scene(3, dtype, S=4, L=(5,), P1=9, P2=70)
    # exact ties: repeated predicted points and cloud points on a coarse grid
    pred = torch.round(pred * 4) / 4
    cloud = torch.where(mask.unsqueeze(-1), torch.round(cloud * 4) / 4, cloud)
    pred[..., 1, :] = pred[..., 0, :]
    for block in (1 << 18, 7):
        i_pc, i_cp, d2_cp = nearest_both_ways(pred, cloud, mask, block_elements=block)
        d2 = (pred.unsqueeze(-2) - cloud.unsqueeze(-3)).square().sum(-1)
        masked = torch.where(mask.unsqueeze(-2), d2, torch.inf)
        has = mask.any(-1).expand(i_pc.shape[:-1])
        got_pc = torch.gather(masked, -1, i_pc.unsqueeze(-1)).squeeze(-1)
        assert torch.equal(got_pc[has], masked.amin(-1)[has])
        assert (i_pc[~has] == 0).all()
        assert torch.equal(torch.gather(d2, -2, i_cp.unsqueeze(-2)).squeeze(-2), d2.amin(-2))
        assert torch.equal(d2_cp, d2.amin(-2))
        assert torch.equal(i_cp, d2.min(-2).indices)  # same tie-breaking as min


def test_chamfer_broadcasts_pred_without_sample_dim_and_cloud_per_sample():
    pred, cloud, mask = scene(5, torch.float64, S=3, L=(2,), P1=6, P2=15)
    one = pred[0]
    torch.testing.assert_close(chamfer_distance(one, cloud, mask), brute_force(one, cloud, mask), rtol=1e-12, atol=0)
    per_sample = cloud.expand(3, *cloud.shape).clone()
    torch.testing.assert_close(chamfer_distance(pred, per_sample, mask), brute_force(pred, cloud, mask), rtol=1e-12,
                               atol=0)


def test_chamfer_gradient_and_hessian_by_finite_differences():
    pred, cloud, mask = scene(7, torch.float64, S=2, L=(2,), P1=5, P2=11)
    x = pred.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: chamfer_distance(p, cloud, mask), (x,), eps=1e-6, atol=1e-7)
    assert torch.autograd.gradgradcheck(lambda p: chamfer_distance(p, cloud, mask), (x,), eps=1e-6, atol=1e-6)


def test_point_cloud_target_and_theta_gradient_by_finite_differences():
    """∇_z of the fast target and ∇_θ of the context log factor (the θ step with point-cloud context)."""
    torch.manual_seed(0)
    ts = TaskSet([fake_plate(s, steps=8) for s in range(2)], AnchorGraphBuilder.for_task("plate", 2),
                 context="pointcloud", dtype=torch.float64, num_points=30)
    cfg = ModelConfig(latent=8, num_blocks=1, repeats=1, decoder_hidden=8, sigma=0.1)
    model = LTSGNS(ts.graphs.spec, cfg).to(torch.float64)
    batch = next(ts.test_batches(3))
    z = torch.randn(2, batch.num_tasks, cfg.z_dim, dtype=torch.float64, requires_grad=True)
    f = model.target(batch)
    assert torch.autograd.gradcheck(lambda z: f(z), (z,), eps=1e-6, atol=1e-5)
    w = next(model.decoder.parameters())
    w0 = w.detach().clone()

    def loss_of(weight):
        with torch.no_grad():
            w.copy_(weight)
        return model.log_likelihood(batch, z.detach()).sum()

    loss = model.log_likelihood(batch, z.detach()).sum()
    g, = torch.autograd.grad(loss, w)
    direction = torch.randn_like(w0)
    h = 1e-6
    fd = (loss_of(w0 + h * direction) - loss_of(w0 - h * direction)) / (2 * h)
    loss_of(w0)
    torch.testing.assert_close((g * direction).sum(), fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("spread", [0.0, 0.003, 0.05, 3.0])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("blocked", [False, True])
def test_sampled_search_equals_brute_force(spread, dtype, dim, blocked, monkeypatch):
    """Candidates around the sample mean + certificate + exhaustive fallback, and the switch to the dense search
    for wide samples (also forced off, so the fallback runs), in one block or frame by frame: the distances at
    the indices are the brute-force minima."""
    import ltsgns_pyro.nearest as nearest

    if blocked:
        monkeypatch.setattr(nearest, "SAMPLED_BLOCK_ELEMENTS", 1)
        blocks = []
        block_fn = nearest._sampled_block
        monkeypatch.setattr(nearest, "_sampled_block", lambda p, *a: blocks.append(p.shape[1]) or block_fn(p, *a))

    pred, cloud, mask = scene(int(spread * 100) + dim, dtype, dim, spread=spread, S=5, L=(6,), P1=10, P2=60)
    calls = {"dense": 0, "fallback": 0}
    dense, exhaustive = nearest.nearest_both_ways, nearest._exhaustive

    def count(name, fn):
        def wrapped(*a, **k):
            calls[name] += 1
            return fn(*a, **k)
        return wrapped

    monkeypatch.setattr(nearest, "nearest_both_ways", count("dense", dense))
    monkeypatch.setattr(nearest, "_exhaustive", count("fallback", exhaustive))
    d2 = (pred.unsqueeze(-2) - cloud.unsqueeze(-3)).square().sum(-1)
    masked = torch.where(mask.unsqueeze(-2), d2, torch.inf)
    for force in (False, True):
        monkeypatch.setattr(nearest, "SPREAD_FRACTION", 2.0 if force else 0.05)
        for k_cloud, k_pred in ((4, 2), (60, 10), (8, 3)):
            i_pc, i_cp, d2_cp = nearest.nearest_both_ways_sampled(pred, cloud, mask, k_cloud=k_cloud, k_pred=k_pred)
            has = mask.any(-1).expand(i_pc.shape[:-1])
            got_pc = torch.gather(masked, -1, i_pc.unsqueeze(-1)).squeeze(-1)
            assert torch.equal(got_pc[has], masked.amin(-1)[has])
            assert (i_pc[~has] == 0).all()
            real = mask.expand(d2_cp.shape)
            assert torch.equal(d2_cp[real], d2.amin(-2)[real])
            assert torch.equal(torch.gather(d2, -2, i_cp.unsqueeze(-2)).squeeze(-2)[real], d2.amin(-2)[real])
        if not force and spread == 0.0:
            assert calls["dense"] == 0  # identical samples: always the candidate search
        if not force and spread == 3.0:
            assert calls["dense"] > 0  # wide samples: the dense search
    if spread >= 0.05:
        assert calls["fallback"] > 0  # the certificate failed somewhere and the exhaustive search ran
    if blocked:
        assert set(blocks) == {1}  # one frame per block


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 1e200])
@pytest.mark.parametrize("masked", [False, True])
def test_a_non_finite_sample_leaves_the_other_samples_chamfer_unchanged(bad, masked):
    """The sampled search centres its candidates on the sample mean: one NaN/Inf (or overflowing) point of one
    sample made the mean, the margin and the certificates of its frame NaN/Inf, and the other samples got wrong
    nearest points (3 % off in Chamfer here) -- while SEMTRUX counts them as valid samples."""
    g = torch.Generator().manual_seed(0)
    cloud = torch.randn(3, 50, 2, generator=g, dtype=torch.float64)
    mask = (torch.rand(3, 50, generator=g) > 0.2) if masked else None
    pred = torch.randn(3, 40, 2, generator=g, dtype=torch.float64) + 0.01 * torch.randn(
        6, 3, 40, 2, generator=g, dtype=torch.float64)
    pred[2, 1, 5] = bad
    good = [0, 1, 3, 4, 5]
    together = chamfer_distance(pred, cloud, mask)[good]
    alone = chamfer_distance(pred[good], cloud, mask)
    assert torch.isfinite(alone).all()
    torch.testing.assert_close(together, alone, rtol=1e-13, atol=0)


def test_compiled_terms_equal_the_gather_scatter_form(search) -> None:
    """``chamfer_terms`` (one compiled pass) gives the gather/scatter form's values bit for bit and its gradient
    to rounding, for samples broadcast against padded clouds (one frame without a real point)."""
    if search == "torch":
        pytest.skip("the compiled pass only")
    import ltsgns_pyro.likelihood as lk

    g = torch.Generator().manual_seed(11)
    pred = torch.randn(6, 2, 3, 40, 2, generator=g, dtype=torch.float64).requires_grad_()
    cloud = torch.randn(2, 3, 55, 2, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 3, 55, generator=g) > 0.3
    mask[1, 2] = False
    idx_pc, idx_cp, d2_cp = nearest_both_ways(pred, cloud, mask)
    a1, a2 = lk._compiled_terms(pred, cloud, mask, idx_pc, idx_cp, d2_cp)
    b1 = (pred - lk._gather(cloud, idx_pc)).square().sum(-1)
    b2 = lk._cloud_to_pred(pred, cloud, idx_cp, d2_cp, mask)
    assert torch.equal(a1.detach(), b1.detach()) and torch.equal(a2.detach(), b2.detach())
    w1, w2 = torch.randn(a1.shape, generator=g, dtype=torch.float64), torch.randn(a2.shape, generator=g,
                                                                                   dtype=torch.float64)
    (ga,) = torch.autograd.grad((a1 * w1).sum() + (a2 * w2).sum(), pred)
    (gb,) = torch.autograd.grad((b1 * w1).sum() + (b2 * w2).sum(), pred)
    torch.testing.assert_close(ga, gb, rtol=1e-12, atol=1e-12)
    with pytest.raises(IndexError, match="idx_cp out of range"):
        lk.nearest_chamfer_terms(pred, cloud, mask, idx_pc, idx_cp + 40)


def test_forward_mode_tangent_equals_the_reverse_mode_directional_derivative(search) -> None:
    """A forward-mode tangent through the Chamfer (a dual ``pred``, no ``requires_grad``) is ∇·t, both paths."""
    import torch.autograd.forward_ad as fwad

    from ltsgns_pyro.likelihood import chamfer_distance

    g = torch.Generator().manual_seed(12)
    pred = torch.randn(3, 20, 2, generator=g, dtype=torch.float64)
    cloud = torch.randn(3, 31, 2, generator=g, dtype=torch.float64)
    t = torch.randn(pred.shape, generator=g, dtype=torch.float64)
    p = pred.clone().requires_grad_()
    (grad,) = torch.autograd.grad(chamfer_distance(p, cloud).sum(), p)
    with fwad.dual_level():
        out = chamfer_distance(fwad.make_dual(pred, t), cloud)
        tangent = fwad.unpack_dual(out).tangent
    assert tangent is not None
    torch.testing.assert_close(tangent.sum(), (grad * t).sum(), rtol=1e-10, atol=1e-10)
