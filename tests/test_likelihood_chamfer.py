"""The nearest-neighbour Chamfer term (SPEC §5) equals the dense formula in value and gradient, on the sampled
path (candidates + certificate + fallback) and the chunked path, with padding masks."""

from __future__ import annotations

import pytest
import torch

from ltsgns_pyro.likelihood import chamfer_distance, nearest_indices, nearest_indices_sampled


def dense(pred, cloud, mask=None):
    d2 = (pred.unsqueeze(-2) - cloud.unsqueeze(-3)).square().sum(-1)
    if mask is None:
        mask = torch.ones(cloud.shape[:-1], dtype=torch.bool)
    count = mask.sum(-1)
    has = count > 0
    t1 = torch.where(mask.unsqueeze(-2), d2, torch.inf).amin(-1).mean(-1)
    t2 = (d2.amin(-2) * mask).sum(-1) / count.clamp_min(1)
    return torch.where(has, t1 + t2, torch.zeros(()))


@pytest.mark.parametrize("spread", [0.003, 0.3, 3.0])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("dim", [2, 3])
def test_sampled_chamfer_equals_dense(spread, masked, dim):
    g = torch.Generator().manual_seed(int(spread * 1000) + dim)
    base = torch.randn(3, 2, 12, dim, generator=g, dtype=torch.float64)
    pred = (base + spread * torch.randn(6, 3, 2, 12, dim, generator=g, dtype=torch.float64)).requires_grad_(True)
    cloud = base[..., torch.randint(0, 12, (40,), generator=g), :] + 0.05 * torch.randn(3, 2, 40, dim, generator=g,
                                                                                       dtype=torch.float64)
    mask = None
    if masked:
        mask = torch.rand(3, 2, 40, generator=g) > 0.4
        mask[0, 1] = False  # a cloud without real points contributes 0
    got, want = chamfer_distance(pred, cloud, mask), dense(pred, cloud, mask)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    if masked:
        assert (got[:, 0, 1] == 0).all()
    ga, = torch.autograd.grad(got.sum(), pred)
    gb, = torch.autograd.grad(want.sum(), pred)
    torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-12)


def test_sampled_and_chunked_indices_agree():
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(5, 4, 10, 2, generator=g, dtype=torch.float64)
    cloud = torch.randn(4, 30, 2, generator=g, dtype=torch.float64)
    a_pc, a_cp = nearest_indices_sampled(pred, cloud, k_cloud=3)
    b_pc, b_cp = nearest_indices(pred, cloud, chunk_elements=50)  # many chunks
    assert torch.equal(a_pc, b_pc) and torch.equal(a_cp, b_cp)
    assert a_pc.shape == (5, 4, 10) and a_cp.shape == (5, 4, 30)
