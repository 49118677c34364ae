"""Two steps of every message-passing update fused into one pass each, for prediction (docs/spec.md §4, MGN eqs. 1-2).

* :func:`edge_preactivation`: ``LeakyReLU(W3 e + b + (W1 h)[src] + (W2 h)[dst])``, the hidden layer of the
  edge MLP in split form (``mpn.py``), gathered and activated in place (bit-identical to the torch ops:
  the same additions in the same order);
* :func:`concat_mean_compiled`: ``[h, mean_{i->j} e_ij]``, the node MLP's input: the mean aggregation
  written beside the node latents (bit-identical to ``index_add_``, scaling and ``cat``: the same additions
  in the same order);
* :func:`residual_layer_norm`: ``r + LN(y)``, the residual LayerNorm closing both updates: mean, biased
  variance, normalise, scale, shift, add, written once. Its row sums are reassociated so that they vectorise
  (NaN and Inf still propagate as in IEEE arithmetic), so it agrees with ``r + LN(y)`` to float32 rounding,
  not bit for bit.

Each pass reads and writes its tensors once instead of materialising the intermediate results of the separate
torch ops (docs/performance.md; measurements in benchmarks/RESULTS.md). The passes are compiled with numba
and taken outside autograd (prediction, evaluation) on float32 CPU tensors only;
everywhere else (autograd recording, other dtypes or devices, numba missing, :func:`set_fused_backend`
``"torch"``) the same functions run as the plain torch ops.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ltsgns_pyro.nn.dense import transformed

FusedBackend = Literal["auto", "compiled", "torch"]
_BACKENDS = ("auto", "compiled", "torch")
_backend: FusedBackend = "auto"

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; the torch path still works without it
    numba = None


def _compile(**flags):  # noqa: ANN202 - a decorator factory
    def wrap(fn):  # noqa: ANN001, ANN202
        if numba is None:  # pragma: no cover
            return None
        try:
            return numba.njit(cache=True, nogil=True, **flags)(fn)
        except RuntimeError:  # no writable cache location: compile afresh in each process
            return numba.njit(nogil=True, **flags)(fn)

    return wrap


@_compile()
def _gather_leaky_rows(pre, p_src, p_dst, src, dst, slope):  # pragma: no cover - compiled
    """``pre[e] = leaky(pre[e] + p_src[src[e]] + p_dst[dst[e]])`` in place (torch's ``x > 0 ? x : x·slope``)."""
    n, h = pre.shape
    for e in range(n):
        a, b = src[e], dst[e]
        for j in range(h):
            v = pre[e, j] + p_src[a, j] + p_dst[b, j]
            pre[e, j] = v if v > 0 else v * slope


@_compile(fastmath={"reassoc", "contract"})
def _residual_layer_norm_rows(y, res, gamma, beta, eps, out):  # pragma: no cover - compiled
    """``out[i] = res[i] + (y[i] − mean) / sqrt(var + eps) · gamma + beta`` row by row (biased variance)."""
    n, h = y.shape
    inv_h = np.float32(1.0) / np.float32(h)
    for i in range(n):
        s = np.float32(0.0)
        for j in range(h):
            s += y[i, j]
        m = s * inv_h
        v = np.float32(0.0)
        for j in range(h):
            d = y[i, j] - m
            v += d * d
        r = np.float32(1.0) / np.sqrt(v * inv_h + eps)
        for j in range(h):
            out[i, j] = res[i, j] + ((y[i, j] - m) * r * gamma[j] + beta[j])


@_compile()
def _concat_mean_rows(h, e, dst, inv_count, out):  # pragma: no cover - compiled
    """``out = [h, mean of e over dst]``: ``index_add_``'s additions in edge order, then the scaling."""
    n, k = h.shape
    for i in range(n):
        for j in range(k):
            out[i, j] = h[i, j]
            out[i, k + j] = 0.0
    for r in range(e.shape[0]):
        t = dst[r]
        for j in range(k):
            out[t, k + j] += e[r, j]
    for i in range(n):
        c = inv_count[i]
        for j in range(k):
            out[i, k + j] *= c


def set_fused_backend(backend: FusedBackend) -> None:
    """``"auto"`` (the compiled passes where they apply), ``"compiled"`` (the same; an error without numba),
    ``"torch"`` (always the plain torch ops)."""
    global _backend
    if backend not in _BACKENDS:
        raise ValueError(f"fused backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "compiled" and numba is None:
        raise RuntimeError("fused backend 'compiled' requested, but numba cannot be imported")
    _backend = backend


def effective_fused_backend() -> str:
    """What the passes use outside autograd on float32 CPU tensors here: ``"compiled"`` or ``"torch"``."""
    return "torch" if _backend == "torch" or numba is None else "compiled"


def fused_backend() -> FusedBackend:
    """The backend set by :func:`set_fused_backend` (``"auto"`` unless changed)."""
    return _backend


def _np(t: torch.Tensor) -> np.ndarray:
    """The tensor's memory as an array (no copy; detached, so a tensor that requires grad under no_grad works)."""
    return t.detach().numpy()


def _applies(*tensors: torch.Tensor) -> bool:
    if _backend == "torch" or numba is None:
        return False
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in tensors):
        return False
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors)) and not transformed(*tensors)


def _check_index(index: torch.Tensor, size: int, name: str) -> None:
    """The compiled loops do not check bounds: refuse what the torch ops would refuse, before any write."""
    if index.dim() != 1:
        raise ValueError(f"{name} must be 1-D, got shape {tuple(index.shape)}")
    if index.numel():
        lo, hi = torch.aminmax(index)
        if int(lo) < 0 or int(hi) >= size:
            raise IndexError(f"{name} out of range for {size} rows")


def _long(*indices: torch.Tensor) -> bool:
    return all(i.dtype == torch.long for i in indices)  # other index dtypes: the torch ops


def edge_preactivation(
    pre: torch.Tensor, p_src: torch.Tensor, p_dst: torch.Tensor, src: torch.Tensor, dst: torch.Tensor,
    negative_slope: float,
) -> torch.Tensor:
    """``LeakyReLU(pre + p_src[src] + p_dst[dst])`` for ``pre [E, H]``, ``p_* [N, H]``; may overwrite ``pre``."""
    if _applies(pre, p_src, p_dst) and pre.dim() == 2 and pre.is_contiguous() and _long(src, dst):
        if p_src.dim() != 2 or p_src.shape != p_dst.shape or p_src.shape[1] != pre.shape[1]:
            raise ValueError(f"p_src {tuple(p_src.shape)} and p_dst {tuple(p_dst.shape)} must be [N, {pre.shape[1]}]")
        if src.shape != dst.shape or src.shape[0] != pre.shape[0]:
            raise ValueError(f"src {tuple(src.shape)} and dst {tuple(dst.shape)} must be [{pre.shape[0]}]")
        _check_index(src, p_src.shape[0], "src")
        _check_index(dst, p_src.shape[0], "dst")
        _gather_leaky_rows(_np(pre), _np(p_src), _np(p_dst),  # strided views are fine here
                           _np(src.contiguous()), _np(dst.contiguous()), np.float32(negative_slope))
        return pre
    pre = pre.add_(p_src.index_select(0, src))  # in place: the linear map does not save its output
    return F.leaky_relu(pre.add_(p_dst.index_select(0, dst)), negative_slope)


def residual_layer_norm(res: torch.Tensor, y: torch.Tensor, norm: nn.LayerNorm) -> torch.Tensor:
    """``res + norm(y)`` for ``[rows, H]`` latents (MGN eqs. 1-2); compiled outside autograd (module docstring)."""
    if (
        norm.weight is None or norm.bias is None or not _applies(res, y, norm.weight, norm.bias)
        or y.dim() != 2 or res.shape != y.shape or tuple(norm.normalized_shape) != (y.shape[1],)
    ):
        return res + norm(y)
    out = torch.empty_like(y, memory_format=torch.contiguous_format)
    _residual_layer_norm_rows(_np(y.contiguous()), _np(res.contiguous()), _np(norm.weight),
                              _np(norm.bias), np.float32(norm.eps), _np(out))
    return out


def concat_mean_compiled(
    h: torch.Tensor, e: torch.Tensor, dst: torch.Tensor, inv_count: torch.Tensor
) -> torch.Tensor | None:
    """``[h, mean_{i->j} e_ij]`` -> ``[N, 2H]`` (the node MLP's input, MGN eq. 2) in one compiled pass, or None
    where the pass does not apply (then the caller concatenates ``h`` with ``mpn.scatter_mean``)."""
    if not _applies(h, e, inv_count) or h.dim() != 2 or e.dim() != 2 or e.shape[1] != h.shape[1] or not _long(dst):
        return None
    if inv_count.shape != h.shape[:1] or dst.shape != e.shape[:1]:
        raise ValueError(f"inv_count {tuple(inv_count.shape)} must be [{h.shape[0]}], dst {tuple(dst.shape)} "
                         f"must be [{e.shape[0]}]")
    _check_index(dst, h.shape[0], "dst")
    out = torch.empty(h.shape[0], 2 * h.shape[1], dtype=h.dtype)
    _concat_mean_rows(_np(h), _np(e), _np(dst), _np(inv_count), _np(out))
    return out


def warm_up() -> None:
    """Compile (or load from numba's cache) the passes for the array types the MPN gives them, so that the first
    prediction's timing does not include it (≈ 0.4 s with a warm cache, ≈ 1 s cold). A no-op without numba;
    changes no state (the kernels are called directly on scratch arrays)."""
    if numba is None:
        return
    f32 = np.float32
    h, e, out = np.zeros((3, 4), f32), np.zeros((5, 4), f32), np.zeros((3, 8), f32)
    idx = np.zeros(5, np.int64)
    _concat_mean_rows(h, e, idx, np.ones(3, f32), out)
    _gather_leaky_rows(e.copy(), h, h, idx, idx, f32(0.01))
    _residual_layer_norm_rows(e, e, np.ones(4, f32), np.zeros(4, f32), f32(1e-5), e.copy())
