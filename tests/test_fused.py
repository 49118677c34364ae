"""``ltsgns_pyro.nn.fused``: the compiled prediction passes against the torch ops they replace."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from ltsgns_pyro.nn import MessagePassingNetwork, fused

needs_numba = pytest.mark.skipif(fused.numba is None, reason="numba cannot be imported")


@pytest.fixture
def backend():
    before = fused.fused_backend()
    yield fused.set_fused_backend
    fused.set_fused_backend(before)


def _latents(rows: int, h: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.nn.LayerNorm]:
    g = torch.Generator().manual_seed(seed)
    norm = torch.nn.LayerNorm(h)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5, generator=g)
        norm.bias.normal_(generator=g)
    y = 3.0 * torch.randn(rows, h, generator=g) + 1.0
    return torch.randn(rows, h, generator=g), y, norm


@needs_numba
@pytest.mark.parametrize("rows, h", [(2028, 128), (7, 33), (1, 256)])
def test_residual_layer_norm_matches_torch(backend, rows: int, h: int) -> None:
    res, y, norm = _latents(rows, h, seed=rows)
    with torch.no_grad():
        exact = res.double() + F.layer_norm(y.double(), (h,), norm.weight.double(), norm.bias.double(), norm.eps)
        torch_err = ((res + norm(y)).double() - exact).abs().max().item()
        backend("compiled")
        ours = fused.residual_layer_norm(res, y, norm)
    assert ours.shape == y.shape and ours.dtype == torch.float32
    # reassociated row sums: float32 rounding of the mean and variance, like torch's own kernel
    assert (ours.double() - exact).abs().max().item() <= max(4 * torch_err, 4e-6)


@needs_numba
def test_residual_layer_norm_propagates_nan_and_inf(backend) -> None:
    res, y, norm = _latents(4, 16, seed=1)
    y[1, 3], y[2, 0], res[3, 5] = float("nan"), float("inf"), float("nan")
    backend("compiled")
    with torch.no_grad():
        ours = fused.residual_layer_norm(res, y, norm)
        ref = res + norm(y)
    assert torch.equal(torch.isnan(ours), torch.isnan(ref))
    torch.testing.assert_close(ours[0], ref[0])


@needs_numba
def test_edge_preactivation_is_bit_identical(backend) -> None:
    g = torch.Generator().manual_seed(0)
    n, e, h = 300, 1700, 128
    p_src, p_dst = torch.randn(n, h, generator=g), torch.randn(n, h, generator=g)
    src, dst = torch.randint(0, n, (e,), generator=g), torch.randint(0, n, (e,), generator=g)
    pre = torch.randn(e, h, generator=g)
    ref = F.leaky_relu(pre + p_src[src] + p_dst[dst], 0.01)
    backend("compiled")
    with torch.no_grad():
        ours = fused.edge_preactivation(pre.clone(), p_src, p_dst, src, dst, 0.01)
    assert torch.equal(ours, ref)


def test_autograd_and_other_dtypes_take_the_torch_ops(backend, monkeypatch) -> None:
    """With gradients recorded (training, SEMTRUX) or in float64 nothing reaches the compiled passes."""

    def refuse(*args):
        raise AssertionError("compiled pass called")

    monkeypatch.setattr(fused, "_residual_layer_norm_rows", refuse)
    monkeypatch.setattr(fused, "_gather_leaky_rows", refuse)
    monkeypatch.setattr(fused, "_concat_mean_rows", refuse)
    res, y, norm = _latents(50, 16, seed=2)
    out = fused.residual_layer_norm(res, y, norm)  # the LayerNorm's parameters require grad
    assert out.grad_fn is not None
    needs_grad = res.clone().requires_grad_()
    assert fused.concat_mean_compiled(needs_grad, y, torch.zeros(50, dtype=torch.long), torch.ones(50)) is None
    out = fused.edge_preactivation(y.clone(), needs_grad, res, torch.arange(50), torch.arange(50), 0.01)
    assert out.grad_fn is not None
    with torch.no_grad():
        fused.residual_layer_norm(res.double(), y.double(), norm.double())
        assert fused.concat_mean_compiled(res.double(), y.double(), torch.zeros(50, dtype=torch.long),
                                          torch.ones(50, dtype=torch.float64)) is None
    backend("torch")
    with torch.no_grad():
        fused.residual_layer_norm(res, y, norm.float())


def test_bad_backend_is_refused(backend) -> None:
    with pytest.raises(ValueError, match="fused backend must be one of"):
        backend("numba")


@needs_numba
def test_mpn_prediction_matches_the_autograd_path(backend, monkeypatch) -> None:
    """The same MPN with its compiled passes (no grad) and without (grad recorded) gives the same latents."""
    g = torch.Generator().manual_seed(3)
    n, e = 361, 2028
    x, ea = torch.randn(n, 4, generator=g), torch.randn(e, 3, generator=g)
    ei = torch.randint(0, n, (2, e), generator=g)
    torch.manual_seed(0)
    mpn = MessagePassingNetwork(node_in=4, edge_in=3)
    with_grad = mpn(x, ea, ei).detach()
    backend("compiled")
    counts = dict.fromkeys(("_gather_leaky_rows", "_residual_layer_norm_rows", "_concat_mean_rows"), 0)
    real = {name: getattr(fused, name) for name in counts}

    def counting(name):
        def run(*args):
            counts[name] += 1
            return real[name](*args)
        return run

    for name in counts:
        monkeypatch.setattr(fused, name, counting(name))
    with torch.inference_mode():
        compiled = mpn(x, ea, ei)
    assert counts == {"_gather_leaky_rows": 10, "_residual_layer_norm_rows": 20, "_concat_mean_rows": 10}
    torch.testing.assert_close(compiled, with_grad, rtol=1e-4, atol=2e-5)


@needs_numba
def test_concat_mean_is_bit_identical_and_isolated_nodes_get_zero(backend) -> None:
    from ltsgns_pyro.nn import inverse_in_degree, scatter_mean

    g = torch.Generator().manual_seed(5)
    n, e, h = 200, 900, 64
    dst = torch.randint(0, n - 3, (e,), generator=g)  # the last three nodes have no incoming edges
    hs, es = torch.randn(n, h, generator=g), torch.randn(e, h, generator=g)
    inv = inverse_in_degree(dst, n, torch.float32)
    ref = torch.cat([hs, scatter_mean(es, dst, inv)], dim=-1)
    backend("compiled")
    with torch.no_grad():
        ours = fused.concat_mean_compiled(hs, es, dst, inv)
    assert ours is not None and torch.equal(ours, ref)
    assert torch.equal(ours[-3:, h:], torch.zeros(3, h))
    backend("torch")
    assert fused.concat_mean_compiled(hs, es, dst, inv) is None


@needs_numba
def test_compiled_passes_refuse_bad_indices_and_shapes(backend) -> None:
    """The compiled loops do not check bounds; the wrappers refuse what the torch ops would, before writing."""
    backend("compiled")
    p, pre = torch.zeros(3, 8), torch.full((2, 8), 7.0)
    with torch.no_grad():
        for bad in ([0, 5], [0, -1]):
            with pytest.raises(IndexError, match="src out of range for 3 rows"):
                fused.edge_preactivation(pre, p, p, torch.tensor(bad), torch.tensor([0, 1]), 0.01)
            with pytest.raises(IndexError, match="dst out of range"):
                fused.concat_mean_compiled(p, pre, torch.tensor(bad), torch.ones(3))
        with pytest.raises(ValueError, match="must be \\[N, 8\\]"):
            fused.edge_preactivation(pre, torch.zeros(3, 4), torch.zeros(3, 4), torch.tensor([0, 1]),
                                     torch.tensor([0, 1]), 0.01)
        with pytest.raises(ValueError, match="dst \\(2, 1\\) must be \\[2\\]"):
            fused.concat_mean_compiled(p, pre, torch.zeros(2, 1, dtype=torch.long), torch.ones(3))
    assert torch.equal(pre, torch.full((2, 8), 7.0))  # nothing written (a write would leave 0 or 0.07)
    with torch.no_grad():  # int32 indices, which torch's ops accept: the torch ops, same answer
        i32 = torch.tensor([0, 2], dtype=torch.int32)
        ref = F.leaky_relu(pre + p[i32.long()] + p[i32.long()], 0.01)
        assert torch.equal(fused.edge_preactivation(pre.clone(), p, p, i32, i32, 0.01), ref)
        assert fused.concat_mean_compiled(p, pre, i32, torch.ones(3)) is None


@needs_numba
def test_warm_up_leaves_the_backend(backend) -> None:
    backend("torch")
    fused.warm_up()
    assert fused.fused_backend() == "torch" and fused.effective_fused_backend() == "torch"
    backend("auto")
    assert fused.effective_fused_backend() == "compiled"
