"""A least-recently-used cache bounded in bytes (the lazy task set's trajectory and graph cache, docs/spec.md §2)."""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

import numpy as np
import torch


def nbytes(obj: Any) -> int:
    """Bytes held by the arrays in ``obj``: tensors, numpy arrays, dataclasses, tuples/lists and dicts of them."""
    if isinstance(obj, torch.Tensor):
        return obj.element_size() * obj.numel()
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return sum(nbytes(getattr(obj, f.name)) for f in dataclasses.fields(obj))
    if isinstance(obj, (tuple, list)):
        return sum(nbytes(v) for v in obj)
    if isinstance(obj, dict):
        return sum(nbytes(v) for v in obj.values())
    return 0


class ByteLRU:
    """Maps keys to values; the values' total :func:`nbytes` never exceeds ``limit_bytes``.

    Inserting evicts least recently used entries until the new one fits; a value larger than the whole
    limit is returned by :meth:`get_or_make` but not stored. ``limit_bytes=0`` disables caching.
    """

    def __init__(self, limit_bytes: int, size_of: Callable[[Any], int] = nbytes) -> None:
        if limit_bytes < 0:
            raise ValueError(f"ByteLRU.limit_bytes: must be >= 0, got {limit_bytes}")
        self.limit_bytes = int(limit_bytes)
        self._size_of = size_of
        self._items: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self.bytes = 0
        self.peak_bytes = 0
        self.hits = 0
        self.misses = 0
        self.evictions = 0

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._items

    def get(self, key: Hashable, default: Any = None) -> Any:
        """The cached value of ``key`` (now the most recently used), or ``default`` (counted as a miss)."""
        item = self._items.get(key)
        if item is None:
            self.misses += 1
            return default
        self._items.move_to_end(key)
        self.hits += 1
        return item[0]

    def put(self, key: Hashable, value: Any) -> None:
        """Store ``value`` under ``key``, evicting least recently used entries; not stored if it exceeds the limit."""
        size = self._size_of(value)
        if key in self._items:
            self.bytes -= self._items.pop(key)[1]
        if size > self.limit_bytes:
            return
        while self.bytes + size > self.limit_bytes:
            _, (_, old) = self._items.popitem(last=False)
            self.bytes -= old
            self.evictions += 1
        self._items[key] = (value, size)
        self.bytes += size
        self.peak_bytes = max(self.peak_bytes, self.bytes)

    def get_or_make(self, key: Hashable, make: Callable[[], Any]) -> Any:
        """The cached value of ``key``, or ``make()`` (then cached if it fits)."""
        missing = object()
        value = self.get(key, missing)
        if value is missing:
            value = make()
            self.put(key, value)
        return value

    def discard(self, key: Hashable) -> None:
        """Drop the entry of ``key`` if there is one."""
        item = self._items.pop(key, None)
        if item is not None:
            self.bytes -= item[1]

    def clear(self) -> None:
        """Drop every entry (statistics are kept)."""
        self._items.clear()
        self.bytes = 0

    def info(self) -> dict[str, int]:
        """``entries, bytes, peak_bytes, limit_bytes, hits, misses, evictions``."""
        return dict(
            entries=len(self),
            bytes=self.bytes,
            peak_bytes=self.peak_bytes,
            limit_bytes=self.limit_bytes,
            hits=self.hits,
            misses=self.misses,
            evictions=self.evictions,
        )
