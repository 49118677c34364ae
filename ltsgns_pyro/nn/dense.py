"""The affine map ``y = x Wᵀ + b`` of every layer in ``ltsgns_pyro.nn`` (docs/spec.md §4), with a faster CPU kernel.

PyTorch's CPU ``addmm`` goes to its BLAS (MKL), which on AMD processors runs its AVX2 code path even where
the core has AVX-512, while oneDNN's inner product (``torch.ops.mkldnn._linear_pointwise``) picks its kernel
from the instruction set and not the vendor and runs the layers' products about twice as fast there
(benchmarks/RESULTS.md). Both are float32 with float32 accumulation: the results agree to
float32 rounding (bit-identical for the 128-wide products measured, a few ulp of the output's scale for
wider ones), but not always bit for bit, so the choice is a switch (:func:`set_linear_backend`). ``"auto"``
takes oneDNN on every CPU where PyTorch dispatches AVX-512 kernels (compared on AMD processors; on Intel
CPUs MKL has AVX-512 kernels of its own and the two should be close).

:func:`linear` uses oneDNN when all of these hold, else ``F.linear``:

* backend ``"onednn"``, or ``"auto"`` on a CPU whose PyTorch capability is ``AVX512``;
* ``x`` and ``W`` are float32 CPU tensors, autocast is off (it has its own lower-precision kernels), and no
  forward-mode AD or ``torch.func`` transform is active (the kernel has no forward derivative);
* the product is big enough that oneDNN's fixed cost per call is paid back: the contraction
  has ``K ≥ 32`` and ``rows · K · N ≥ 2¹⁹`` (smaller ones — the z projections, the raw-feature
  embeddings — stay on BLAS, where they are faster).

Gradients: with autograd recording, :class:`_OneDNNLinear` computes ``∂x = ∂y W`` with oneDNN as well and
``∂W = ∂yᵀ x``, ``∂b = Σ ∂y`` with BLAS (a ``[N, rows] x [rows, K]`` product that BLAS runs well and a
transposed copy for oneDNN would not repay); first derivatives only (a double backward raises). A custom
function cannot tell which of its inputs ``autograd.grad(..., inputs=z)`` asks for, so a target that needs
only ∇_z evaluates the network under :func:`frozen_weights`, which hands the layers detached weights:
no ``∂W`` is computed there (BLAS's ``addmm`` skips it by itself). Deterministic for a fixed thread count,
like the BLAS path.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Literal

import torch
from torch.autograd.function import once_differentiable
from torch.nn import functional as F

LinearBackend = Literal["auto", "onednn", "blas"]
_BACKENDS = ("auto", "onednn", "blas")
_backend: LinearBackend = "auto"
#: smallest ``rows · K · N`` sent to oneDNN (below it the per-call cost outweighs the faster kernel)
MIN_WORK: int = 1 << 19
#: smallest contraction length ``K`` sent to oneDNN
MIN_K: int = 32


def set_linear_backend(backend: LinearBackend) -> None:
    """Choose the CPU kernel of :func:`linear`: ``"auto"`` (oneDNN on AVX-512 CPUs), ``"onednn"``, ``"blas"``."""
    global _backend
    if backend not in _BACKENDS:
        raise ValueError(f"linear backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "onednn" and not onednn_available():
        raise RuntimeError("linear backend 'onednn' requested, but this PyTorch has no oneDNN linear kernel")
    _backend = backend


def linear_backend() -> LinearBackend:
    """The backend set by :func:`set_linear_backend` (``"auto"`` unless changed)."""
    return _backend


def effective_linear_backend() -> str:
    """What :func:`linear` uses for large float32 CPU products here: ``"onednn"`` or ``"blas"`` (for records)."""
    return "onednn" if _onednn_wanted() else "blas"


def onednn_available() -> bool:
    """Whether this PyTorch build has oneDNN and its ``_linear_pointwise`` kernel."""
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def _avx512() -> bool:
    return torch.backends.cpu.get_cpu_capability() == "AVX512"


def _autocast_on() -> bool:
    try:
        return torch.is_autocast_enabled("cpu")
    except TypeError:  # torch < 2.4: no device argument
        return torch.is_autocast_cpu_enabled()


def transformed(*tensors: torch.Tensor | None) -> bool:
    """Whether any of these tensors carries a forward-mode tangent or is wrapped by a ``torch.func`` transform
    (then the compiled and oneDNN paths of ``ltsgns_pyro.nn``, which only have first-order reverse derivatives,
    step aside)."""
    ts = [t for t in tensors if t is not None]
    if any(torch.autograd.forward_ad.unpack_dual(t).tangent is not None for t in ts):
        return True
    active = getattr(torch._C, "_are_functorch_transforms_active", None)
    if active is not None and active():
        return True
    wrapped = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", None)
    return wrapped is not None and any(wrapped(t) for t in ts)


_frozen = threading.local()


@contextmanager
def frozen_weights() -> Iterator[None]:
    """Within this block :func:`linear` uses detached weights and biases: for targets whose gradient is taken
    with respect to z only (SEMTRUX, ``autograd.grad(..., inputs=z)``). Gradients to the weights are zero
    there by construction, so never compute a θ gradient inside it."""
    before = getattr(_frozen, "on", False)
    _frozen.on = True
    try:
        yield
    finally:
        _frozen.on = before


def weights_frozen() -> bool:
    """Whether the caller is inside :func:`frozen_weights`."""
    return getattr(_frozen, "on", False)


_AUTO: bool | None = None  # "auto" decision, computed once


def _onednn_wanted() -> bool:
    global _AUTO
    if _backend == "blas":
        return False
    if _backend == "onednn":
        return True
    if _AUTO is None:
        _AUTO = onednn_available() and _avx512()
    return _AUTO


def _applies(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> bool:
    if x.dtype != torch.float32 or weight.dtype != torch.float32 or x.device.type != "cpu":
        return False
    if weight.device.type != "cpu" or _autocast_on():
        return False
    n, k = weight.shape
    return k >= MIN_K and x.numel() * n >= MIN_WORK and _onednn_wanted() and not transformed(x, weight, bias)


def _pointwise(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    # the kernel needs contiguous operands: a strided weight view (a column block of a split layer) runs ~1000x
    # slower; copying a [N, K] weight costs a few microseconds
    return torch.ops.mkldnn._linear_pointwise(x.contiguous(), weight.contiguous(), bias, "none", [], "")


class _OneDNNLinear(torch.autograd.Function):
    """``y = x Wᵀ + b`` with oneDNN forward and ``∂x``; ``∂W``, ``∂b`` with BLAS (see the module docstring)."""

    @staticmethod
    def forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:  # type: ignore[override]
        return _pointwise(x, weight, bias)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # type: ignore[override]
        x, weight, bias = inputs
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        x, weight = ctx.saved_tensors
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = _pointwise(grad, weight.t(), None) if grad.numel() else grad.new_zeros(x.shape)
        g2 = grad.reshape(-1, grad.shape[-1])
        if ctx.needs_input_grad[1]:
            gw = g2.t().mm(x.reshape(-1, x.shape[-1]))
        if ctx.has_bias and ctx.needs_input_grad[2]:
            gb = g2.sum(0)
        return gx, gw, gb


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``x [..., K] Wᵀ [K, N] + b [N] -> [..., N]``: ``F.linear``, with oneDNN where the module docstring says."""
    if weights_frozen():
        weight = weight.detach()
        bias = bias.detach() if bias is not None else None
    if not _applies(x, weight, bias):
        return F.linear(x, weight, bias)
    if torch.is_grad_enabled() and (
        x.requires_grad or weight.requires_grad or (bias is not None and bias.requires_grad)
    ):
        return _OneDNNLinear.apply(x, weight, bias)
    return _pointwise(x, weight, bias)
