r"""The project's one seeding scheme: SplitMix64 key derivation, and counter-based normals from it.

**Derivation.** :func:`derive_seed` ``(k0, k1, ..., kn)`` is ``mix(...mix(mix(k0) ^ k1)... ^ kn)`` with ``mix``
the SplitMix64 finaliser (64-bit wrap-around; negative keys are taken modulo 2^64); the result, masked to 63
bits, seeds ``numpy.random.default_rng`` or ``torch.Generator``. Every seeded draw in the project derives its
seed this way from the user's base seed and named integer keys (split, trajectory, epoch, a stream
constant), so no two uses share a stream by accident and no magic multipliers are needed.
:func:`task_normal` uses the same derivation, vectorised over task ids.

SEMTRUX draws its samples from a per-task stream so that the result for a task does not depend on which
other tasks share its batch: a batched update over ``B`` tasks equals ``B`` single-task updates with the
same seeds, bit for bit in the random draws. The generator is SplitMix64 (Steele et al. 2014) applied to
a hashed counter, vectorised in ``int64`` torch arithmetic (wrap-around multiplication, logical shifts
emulated with masks); normals come from the Box–Muller transform. Statistical quality is that of
SplitMix64, ample for Monte-Carlo estimates of a few thousand numbers per task and step.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["derive_seed", "task_normal"]

_MASK64 = (1 << 64) - 1


def _signed(c: int) -> int:
    c &= _MASK64
    return c - (1 << 64) if c >= (1 << 63) else c


_GOLDEN = _signed(0x9E3779B97F4A7C15)
_M1 = _signed(0xBF58476D1CE4E5B9)
_M2 = _signed(0x94D049BB133111EB)


def _lsr(x: Tensor, s: int) -> Tensor:
    """Logical right shift of int64 (torch's ``>>`` is arithmetic)."""
    return (x >> s) & ((1 << (64 - s)) - 1)


def _mix(x: Tensor) -> Tensor:
    """SplitMix64 finaliser: a bijective avalanche of 64-bit integers (in place on one new tensor)."""
    z = x + _GOLDEN
    for shift, mult in ((30, _M1), (27, _M2)):
        z ^= _lsr(z, shift)
        z *= mult
    z ^= _lsr(z, 31)
    return z


def _mix_int(x: int) -> int:
    """:func:`_mix` on one Python integer (unsigned 64-bit arithmetic)."""
    z = (x + 0x9E3779B97F4A7C15) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def derive_seed(*keys: int) -> int:
    """A 63-bit seed derived from integer keys: ``mix(...mix(mix(k0) ^ k1)... ^ kn)`` (see the module docstring)."""
    if not keys:
        raise ValueError("derive_seed: needs at least one key")
    k = _mix_int(int(keys[0]) & _MASK64)
    for key in keys[1:]:
        k = _mix_int(k ^ (int(key) & _MASK64))
    return k & ((1 << 63) - 1)


def _uniform(bits: Tensor) -> Tensor:
    """Map int64 bits to float64 uniforms in the open interval (0, 1)."""
    return (_lsr(bits, 11).to(torch.float64) + 0.5) * (1.0 / (1 << 53))


_COUNTERS: dict[int, Tensor] = {}


def _mixed_counter(n: int) -> Tensor:
    """``_mix(arange(n))``, computed once per length (a read-only constant of every draw of that size)."""
    if n not in _COUNTERS:
        if len(_COUNTERS) > 64:
            _COUNTERS.clear()
        _COUNTERS[n] = _mix(torch.arange(n, dtype=torch.long))
    return _COUNTERS[n]


def task_normal(seed: int, task_ids: Tensor, steps: Tensor, stream: int, shape: tuple[int, ...]) -> Tensor:
    """Standard normals ``[B, *shape]`` (float64), row ``b`` a function of ``(seed, task_ids[b], steps[b], stream)``.

    Args:
        seed: global seed.
        task_ids: ``LongTensor [B]`` task ids.
        steps: ``LongTensor [B]`` per-task counters (e.g. the SEMTRUX iteration).
        stream: small integer separating independent uses (initialisation, sampling, ...).
        shape: per-task shape of the output.
    """
    n = math.prod(shape)
    with torch.no_grad():  # the key is derive_seed(seed, task_id, step * 0x1000 + stream), vectorised
        key = _mix(torch.full_like(task_ids, _signed(seed), dtype=torch.long))
        key = _mix(key ^ task_ids.long())
        key = _mix(key ^ (steps.long() * 0x1000 + int(stream)))
        bits = _mix(key.unsqueeze(-1) + _mixed_counter(2 * ((n + 1) // 2)))  # [B, 2m]
        u = _uniform(bits)
        m = u.shape[-1] // 2
        u1, u2 = u[..., :m], u[..., m:]
        r = torch.sqrt(-2.0 * torch.log(u1))
        out = torch.cat([r * torch.cos(2 * math.pi * u2), r * torch.sin(2 * math.pi * u2)], dim=-1)[..., :n]
    return out.reshape(task_ids.shape[0], *shape)
