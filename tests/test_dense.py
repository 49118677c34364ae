"""``ltsgns_pyro.nn.dense.linear``: the oneDNN kernel against ``F.linear`` (values, gradients, dispatch rules)."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from ltsgns_pyro.nn import MessagePassingNetwork, NodeDecoder, dense

needs_onednn = pytest.mark.skipif(not dense.onednn_available(), reason="this PyTorch has no oneDNN linear kernel")


@pytest.fixture
def backend():
    """Set the backend for one test and restore the previous one after it."""
    before = dense.linear_backend()
    yield dense.set_linear_backend
    dense.set_linear_backend(before)


@pytest.fixture
def calls(monkeypatch):
    """Count the calls that reach the oneDNN kernel."""
    n = {"onednn": 0}
    real = dense._pointwise

    def counted(x, w, b):
        n["onednn"] += 1
        return real(x, w, b)

    monkeypatch.setattr(dense, "_pointwise", counted)
    return n


def _operands(rows: int, k: int, n: int, seed: int = 0, lead: tuple[int, ...] = ()):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*lead, rows, k, generator=g), torch.randn(n, k, generator=g), torch.randn(n, generator=g)


@needs_onednn
@pytest.mark.parametrize("rows, k, n, lead", [(2028, 128, 128, ()), (362, 256, 256, ()), (300, 384, 31, ()),
                                              (100, 128, 256, (3,))])
def test_values_match_blas_to_float32_rounding(backend, calls, rows, k, n, lead) -> None:
    x, w, b = _operands(rows, k, n, lead=lead)
    exact = F.linear(x.double(), w.double(), b.double())
    backend("onednn")
    for bias in (b, None):
        with torch.inference_mode():
            y = dense.linear(x, w, bias)
        ref = exact if bias is not None else exact - b.double()
        assert y.dtype == torch.float32 and y.shape == (*lead, rows, n)
        # float32 accumulation of k terms: error a few ulp of sqrt(k)·|x||w|, like BLAS
        err = (y.double() - ref).abs().max().item()
        blas_err = (F.linear(x, w, bias).double() - ref).abs().max().item()
        assert err <= 4 * blas_err + 1e-6, (err, blas_err)
    assert calls["onednn"] == 2


@needs_onednn
def test_strided_weight_view(backend, calls) -> None:
    """A column block of a stacked weight (the split first layers) is a strided view: same values, fast."""
    x, w, b = _operands(2028, 128, 128)
    stacked = torch.cat([torch.randn(128, 128), w, torch.randn(128, 128)], dim=1)
    view = stacked[:, 128:256]
    assert not view.is_contiguous()
    backend("onednn")
    torch.testing.assert_close(dense.linear(x, view, b), F.linear(x, w, b), rtol=1e-5, atol=1e-4)
    assert calls["onednn"] == 1


@needs_onednn
@pytest.mark.parametrize("with_bias", [True, False])
def test_gradients_match_autograd_of_f_linear(backend, calls, with_bias: bool) -> None:
    x, w, b = _operands(700, 128, 96, seed=3, lead=(2,))
    b = b if with_bias else None
    g = torch.randn(2, 700, 96, generator=torch.Generator().manual_seed(4))
    leaves = [t.double().requires_grad_() for t in (x, w) + ((b,) if with_bias else ())]
    (F.linear(*leaves) * g.double()).sum().backward()
    backend("onednn")
    ours = [t.clone().requires_grad_() for t in (x, w) + ((b,) if with_bias else ())]
    y = dense.linear(*ours)
    assert y.grad_fn is not None and calls["onednn"] == 1
    (y * g).sum().backward()
    assert calls["onednn"] == 2  # the input gradient went through the kernel too
    for mine, ref in zip(ours, leaves, strict=True):
        scale = ref.grad.abs().max().item()
        torch.testing.assert_close(mine.grad.double(), ref.grad, rtol=0, atol=1e-5 * scale)


@needs_onednn
def test_only_some_inputs_need_grad(backend) -> None:
    """Only the input needs a gradient (the weights are constants), and only the weight does."""
    x, w, b = _operands(600, 128, 128, seed=5)
    backend("onednn")
    xg = x.clone().requires_grad_()
    dense.linear(xg, w, b).square().sum().backward()
    xr = x.clone().requires_grad_()
    F.linear(xr, w, b).square().sum().backward()
    torch.testing.assert_close(xg.grad, xr.grad, rtol=1e-4, atol=1e-3)
    wg = w.clone().requires_grad_()
    dense.linear(x, wg).sum().backward()
    torch.testing.assert_close(wg.grad, x.sum(0).expand(128, -1), rtol=1e-4, atol=1e-3)


def test_dispatch_rules(backend, calls) -> None:
    """Small products, other dtypes, autocast and the ``blas`` switch stay on ``F.linear``."""
    small_k = _operands(4000, 12, 128)  # the raw-feature embeddings
    small_work = _operands(1, 256, 256)  # one z projection
    big = _operands(2028, 128, 128)
    backend("blas")
    dense.linear(*big)
    assert calls["onednn"] == 0
    if not dense.onednn_available():
        return
    backend("onednn")
    dense.linear(*small_k)
    dense.linear(*small_work)
    dense.linear(*(t.double() for t in big))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = dense.linear(*big)
    assert y.dtype == torch.bfloat16 and calls["onednn"] == 0
    dense.linear(*big)
    assert calls["onednn"] == 1


def test_bad_backend_is_refused(backend) -> None:
    with pytest.raises(ValueError, match="linear backend must be one of"):
        backend("mkl")


@needs_onednn
def test_frozen_weights_computes_no_weight_gradient(backend, calls) -> None:
    """Under ``frozen_weights`` (the ∇_z-only targets) the weights are detached: the graph has no path to them,
    so no ∂W product runs, while ∂x is the same as without it."""
    x, w, b = _operands(700, 128, 128, seed=6)
    w.requires_grad_()
    b.requires_grad_()
    backend("onednn")
    xs = [x.clone().requires_grad_() for _ in range(2)]
    with dense.frozen_weights():
        assert dense.weights_frozen()
        y = dense.linear(xs[0], w, b)
    assert not dense.weights_frozen()
    y_free = dense.linear(xs[1], w, b)
    assert calls["onednn"] == 2

    def reaches_weight(fn) -> bool:
        return any(getattr(f, "variable", None) is w for f, _ in fn.next_functions if f is not None)

    assert not reaches_weight(y.grad_fn) and reaches_weight(y_free.grad_fn)
    y.square().sum().backward()  # backward() fills every reachable leaf's .grad: not the frozen weight
    assert w.grad is None and b.grad is None
    y_free.square().sum().backward()
    assert w.grad is not None and b.grad is not None
    assert torch.equal(xs[0].grad, xs[1].grad)


@needs_onednn
def test_forward_mode_ad_steps_aside(backend, calls) -> None:
    """The kernel has no forward derivative: jvp and dual numbers go to F.linear (a correct tangent)."""
    x, w, b = _operands(2028, 128, 128, seed=7)
    t = torch.randn_like(x)
    backend("onednn")
    _, tangent = torch.func.jvp(lambda v: dense.linear(v, w, b), (x,), (t,))
    torch.testing.assert_close(tangent, F.linear(t, w), rtol=1e-4, atol=1e-4)
    import torch.autograd.forward_ad as fwad

    with fwad.dual_level():
        out = dense.linear(fwad.make_dual(x, t), w, b)
        torch.testing.assert_close(fwad.unpack_dual(out).tangent, F.linear(t, w), rtol=1e-4, atol=1e-4)
    bs = torch.randn(3, 128)  # vmap over the bias only, with a weight that requires grad
    wg = w.clone().requires_grad_()
    out = torch.func.vmap(lambda bb: dense.linear(x, wg, bb))(bs)
    torch.testing.assert_close(out, F.linear(x, w, None).detach() + bs[:, None], rtol=1e-4, atol=1e-4)
    assert calls["onednn"] == 0
    dense.linear(x, w, b)
    assert calls["onednn"] == 1


def test_effective_backend_is_recorded(backend) -> None:
    backend("blas")
    assert dense.effective_linear_backend() == "blas"
    if dense.onednn_available():
        backend("onednn")
        assert dense.effective_linear_backend() == "onednn"


@needs_onednn
def test_networks_agree_across_backends(backend) -> None:
    """MPN latents, decoder outputs and a weight gradient through oneDNN are as close to a float64 evaluation
    as the BLAS ones are (float32 rounding through 10 message-passing steps, not bit-identity)."""
    g = torch.Generator().manual_seed(0)
    n, e = 400, 2400
    x, ea = torch.randn(n, 4, generator=g), torch.randn(e, 3, generator=g)
    ei = torch.randint(0, n, (2, e), generator=g)
    z = torch.randn(16, 1, 8, generator=g)
    torch.manual_seed(0)
    mpn = MessagePassingNetwork(node_in=4, edge_in=3)
    dec = NodeDecoder(latent=128, z_dim=8, hidden=256, out_dim=2, tau_min=0.3, tau_range=3.0)

    def run(dtype: torch.dtype):
        mpn.to(dtype).zero_grad()
        dec.to(dtype)
        h = mpn(x.to(dtype), ea.to(dtype), ei)
        p = dec(h, z.to(dtype))
        (p.weights.square().mean() + p.tau.mean()).backward()
        return [t.double() for t in (h.detach(), p.weights.detach(), mpn.blocks[0].edge.first.weight.grad)]

    exact = run(torch.float64)
    backend("blas")
    blas = run(torch.float32)
    backend("onednn")
    n_calls = {"n": 0}
    real = dense._pointwise

    def counted(*args):
        n_calls["n"] += 1
        return real(*args)

    dense._pointwise = counted
    try:
        ours = run(torch.float32)
    finally:
        dense._pointwise = real
    assert n_calls["n"] > 20  # the oneDNN path was taken (forward and input gradients)
    for a, b, ref in zip(ours, blas, exact, strict=True):
        err, blas_err = (a - ref).abs().max().item(), (b - ref).abs().max().item()
        assert err <= 3 * blas_err, (err, blas_err, ref.abs().max().item())
