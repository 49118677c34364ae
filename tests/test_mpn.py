"""Message passing network (docs/spec.md §4): gradients, equivariance, split first layer, batching, isolated nodes."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call

from ltsgns_pyro.nn import MessagePassingNetwork, inverse_in_degree, scatter_mean

F64 = torch.float64


def random_graph(n: int, e: int, fn: int, fe: int, seed: int, dtype: torch.dtype = torch.float32):
    """Random directed graph; the last node has outgoing edges only (no incoming ones)."""
    g = torch.Generator().manual_seed(seed)
    src = torch.randint(0, n, (e,), generator=g)
    dst = torch.randint(0, n - 1, (e,), generator=g)
    src[0] = n - 1  # the node without incoming edges still sends
    x = torch.randn(n, fn, generator=g).to(dtype)
    ea = torch.randn(e, fe, generator=g).to(dtype)
    return x, ea, torch.stack([src, dst])


def make_mpn(seed: int = 0, **kw) -> MessagePassingNetwork:
    torch.manual_seed(seed)
    return MessagePassingNetwork(**{"node_in": 4, "edge_in": 3, **kw})


def test_output_shape_and_shared_repeats() -> None:
    x, ea, ei = random_graph(20, 60, 4, 3, seed=0)
    m1, m2 = make_mpn(repeats=1), make_mpn(repeats=2)
    assert m1(x, ea, ei).shape == (20, 128)
    # repeats reuse the block weights: same parameter count, same weights, different function
    assert sum(p.numel() for p in m1.parameters()) == sum(p.numel() for p in m2.parameters())
    assert len(m2.blocks) == 5
    assert not torch.allclose(m1(x, ea, ei), m2(x, ea, ei))


@pytest.mark.parametrize("dtype, atol", [(torch.float32, 1e-5), (F64, 1e-12)])
def test_split_equals_concat(dtype: torch.dtype, atol: float) -> None:
    x, ea, ei = random_graph(50, 300, 4, 3, seed=1, dtype=dtype)
    m = make_mpn().to(dtype)
    m.split_first_layer = True
    h_split = m(x, ea, ei)
    m.split_first_layer = False
    h_cat = m(x, ea, ei)
    assert h_split.abs().max() > 0.5
    torch.testing.assert_close(h_split, h_cat, rtol=0, atol=atol)
    if dtype != F64:
        return
    # gradients agree too
    grads = []
    for split in (True, False):
        m.split_first_layer = split
        m.zero_grad()
        m(x, ea, ei).square().sum().backward()
        grads.append(m.blocks[0].edge.first.weight.grad.clone())
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-10, atol=1e-10)


def test_node_relabelling_permutes_output() -> None:
    x, ea, ei = random_graph(30, 120, 4, 3, seed=2, dtype=F64)
    m = make_mpn().double()
    h = m(x, ea, ei)
    g = torch.Generator().manual_seed(3)
    perm = torch.randperm(30, generator=g)  # new node i is old node perm[i]
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(30)
    eperm = torch.randperm(120, generator=g)  # edge order must not matter either
    h_perm = m(x[perm], ea[eperm], inv[ei][:, eperm])
    torch.testing.assert_close(h_perm, h[perm], rtol=0, atol=1e-10)


def test_batching_with_offsets_equals_separate_graphs() -> None:
    g1 = random_graph(25, 90, 4, 3, seed=4)
    g2 = random_graph(40, 150, 4, 3, seed=5)
    m = make_mpn()
    x = torch.cat([g1[0], g2[0]])
    ea = torch.cat([g1[1], g2[1]])
    ei = torch.cat([g1[2], g2[2] + 25], 1)
    h = m(x, ea, ei)
    torch.testing.assert_close(h[:25], m(*g1), rtol=0, atol=1e-5)
    torch.testing.assert_close(h[25:], m(*g2), rtol=0, atol=1e-5)


def test_nodes_without_incoming_edges() -> None:
    x, ea, ei = random_graph(12, 40, 4, 3, seed=6, dtype=F64)
    # mean aggregation: zero for a node with no incoming edges, the mean otherwise
    vals = torch.randn(40, 5, dtype=F64)
    agg = scatter_mean(vals, ei[1], inverse_in_degree(ei[1], 12, F64))
    assert torch.equal(agg[11], torch.zeros(5, dtype=F64))
    for j in range(11):
        mask = ei[1] == j
        expect = vals[mask].mean(0) if mask.any() else torch.zeros(5, dtype=F64)
        torch.testing.assert_close(agg[j], expect)
    # the sink-less node never receives: its latent depends on its own features only
    m = make_mpn(latent=16).double()
    h = m(x, ea, ei)
    x2 = x.clone()
    x2[:11] += torch.randn(11, 4, dtype=F64)
    ea2 = ea + 1.0
    h2 = m(x2, ea2, ei)
    torch.testing.assert_close(h2[11], h[11], rtol=0, atol=1e-12)
    assert (h2[:11] - h[:11]).abs().max() > 1e-2
    # a graph without edges at all runs and is finite
    h0 = m(x, ea[:0], ei[:, :0])
    assert h0.shape == (12, 16) and torch.isfinite(h0).all()


def test_gradcheck_inputs_and_parameter() -> None:
    x, ea, ei = random_graph(6, 14, 4, 3, seed=7, dtype=F64)
    m = make_mpn(latent=8, num_blocks=2, repeats=2).double()
    x.requires_grad_(True)
    ea.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: m(a, b, ei), (x, ea), eps=1e-6, atol=1e-6)
    name = "blocks.1.edge.first.weight"
    params = dict(m.named_parameters())
    w = params[name].detach().clone().requires_grad_(True)

    def f(w: torch.Tensor) -> torch.Tensor:
        return functional_call(m, {**params, name: w}, (x.detach(), ea.detach(), ei))

    assert torch.autograd.gradcheck(f, (w,), eps=1e-6, atol=1e-6)


def test_bad_inputs_raise() -> None:
    x, ea, ei = random_graph(6, 14, 4, 3, seed=8)
    m = make_mpn(latent=8)
    with pytest.raises(ValueError):
        m(x[:, :3], ea, ei)
    with pytest.raises(ValueError):
        m(x, ea[:5], ei)
    with pytest.raises(TypeError):
        m(x, ea, ei.int())
    with pytest.raises(IndexError):
        m(x, ea, ei.clamp(max=5) + 1)
