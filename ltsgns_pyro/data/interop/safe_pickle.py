"""A restricted pickle reader for data files from other code bases (pickles are programs, not data).

``pickle.load`` runs whatever callables a file names, so a data file from elsewhere could run any command on
load. :func:`safe_load` reads a pickle with an unpickler whose ``find_class`` resolves only the names that
plain data pickles contain, each to an object chosen here (never by importing the module the file names):

* builtins containers and scalars (``dict``, ``list``, ``tuple``, ``str``, ``int``, ``float``, ``bool``,
  ``None``, ``bytes`` need no name at all), plus ``set``, ``frozenset``, ``bytearray``, ``complex`` and
  ``collections.OrderedDict``; ``_codecs.encode`` only with the ``latin1`` encoding (protocol 2 writes
  ``bytes`` through it);
* numpy arrays, dtypes and scalars as numpy 1.x (``numpy.core...``) and 2.x (``numpy._core...``) write them:
  ``multiarray._reconstruct``, ``multiarray.scalar``, ``numeric._frombuffer``, ``numpy.ndarray``,
  ``numpy.dtype``;
* torch tensors, decoded to numpy arrays without running any torch code: a pickled CPU tensor is
  ``torch._utils._rebuild_tensor_v2(torch.storage._load_from_bytes(b), offset, size, stride, ...)`` where ``b``
  is a legacy ``torch.save`` archive of one storage. ``_load_from_bytes`` would hand ``b`` to ``torch.load``
  (a full unpickler); here ``b`` is parsed by this same restricted reader (its pickled header and storage
  record, then the raw little-endian element bytes), and ``_rebuild_tensor_v2`` becomes a bounds-checked
  numpy view copied into a fresh array. Tensor subclasses, parameters, hooks and bfloat16 are refused.

Every other global is refused with :class:`UnsafePickleError` naming it, before anything it names is imported
or called. Persistent ids (other than inside a torch storage archive) are refused too. What this does not
guard against: a file that is simply very large (memory), which any reader of the data would face.
"""

from __future__ import annotations

import collections
import hashlib
import io
import os
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

try:  # numpy >= 2 (numpy.core is a deprecated alias there)
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]
    from numpy.core import numeric as _numeric  # type: ignore[no-redef]


class UnsafePickleError(pickle.UnpicklingError, ValueError):
    """A pickle names a class or function outside the allowed set, or is not a plain data pickle."""


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    """``_codecs.encode`` as protocol 2 uses it for ``bytes`` (``latin1`` only)."""
    if encoding != "latin1" or not isinstance(text, str):
        raise UnsafePickleError(f"_codecs.encode: only encode(str, 'latin1') is allowed, got encoding {encoding!r}")
    return text.encode("latin1")


# --- torch tensors, without torch -------------------------------------------------------------------------

_TORCH_MAGIC = 0x1950A86A20F9469CFC6C  # torch.serialization.MAGIC_NUMBER (legacy format)
_TORCH_PROTOCOL = 1001  # torch.serialization.PROTOCOL_VERSION
_TORCH_STORAGES = {
    "DoubleStorage": "<f8", "FloatStorage": "<f4", "HalfStorage": "<f2", "LongStorage": "<i8",
    "IntStorage": "<i4", "ShortStorage": "<i2", "CharStorage": "i1", "ByteStorage": "u1", "BoolStorage": "?",
    "ComplexDoubleStorage": "<c16", "ComplexFloatStorage": "<c8",
}


class _StorageType:
    """Stands for a ``torch.*Storage`` class named by a storage record: only its element dtype matters."""

    def __init__(self, name: str) -> None:
        self.name, self.dtype = name, np.dtype(_TORCH_STORAGES[name])


class _Storage:
    """The elements of one decoded torch storage, as a flat numpy array."""

    def __init__(self, array: np.ndarray) -> None:
        self.array = array


def _load_storage_bytes(data: bytes) -> _Storage:
    """A legacy ``torch.save`` archive of one storage (what ``torch.storage._load_from_bytes`` receives),
    parsed without torch: four restricted pickles (magic number, protocol, system info, the storage record),
    the list of storage keys, then per key an int64 element count and the raw element bytes."""
    if not isinstance(data, (bytes, bytearray)):
        raise UnsafePickleError(f"torch storage: expected bytes, got {type(data).__name__}")
    stream = io.BytesIO(bytes(data))
    records: dict[str, tuple[_StorageType, int]] = {}

    def storage_record(pid: Any) -> str:
        # ("storage", type, key, location, numel[, view metadata]): views of a storage are not read
        if not (isinstance(pid, tuple) and len(pid) in (5, 6) and pid[0] == "storage" and pid[5:] in ((), (None,))):
            raise UnsafePickleError(f"torch storage: unexpected persistent id {pid!r}")
        _, stype, key, _location, numel = pid[:5]
        if not isinstance(stype, _StorageType) or not isinstance(key, str) or not isinstance(numel, int):
            raise UnsafePickleError(f"torch storage: malformed storage record {pid!r}")
        records[key] = (stype, numel)
        return key

    def load(persistent: Callable[[Any], Any] | None = None) -> Any:
        return _RestrictedUnpickler(stream, persistent=persistent, torch_nested=True).load()

    if load() != _TORCH_MAGIC or load() != _TORCH_PROTOCOL:
        raise UnsafePickleError("torch storage: not a legacy torch.save archive (magic number or protocol)")
    info = load()
    if not isinstance(info, dict) or info.get("little_endian") is not True:
        raise UnsafePickleError("torch storage: only little-endian archives are read")
    key = load(storage_record)
    keys = load()
    if not isinstance(key, str) or keys != [key]:
        raise UnsafePickleError(f"torch storage: expected one storage, got keys {keys!r}")
    stype, numel = records[key]
    count = int.from_bytes(stream.read(8), "little", signed=True)
    if count != numel or count < 0:
        raise UnsafePickleError(f"torch storage: {count} elements stored, the record announces {numel}")
    raw = stream.read(count * stype.dtype.itemsize)
    if len(raw) != count * stype.dtype.itemsize:
        raise UnsafePickleError("torch storage: truncated element bytes")
    return _Storage(np.frombuffer(raw, dtype=stype.dtype).copy())


def _rebuild_tensor(storage: Any, offset: Any, size: Any, stride: Any, requires_grad: Any = False,
                    backward_hooks: Any = None, metadata: Any = None) -> np.ndarray:
    """``torch._utils._rebuild_tensor_v2`` as a numpy array: a bounds-checked strided copy of the storage."""
    if not isinstance(storage, _Storage):
        raise UnsafePickleError(f"torch tensor: storage must be a decoded torch storage, got {type(storage).__name__}")
    if backward_hooks or metadata:
        raise UnsafePickleError("torch tensor: backward hooks and tensor metadata are not read")
    ints = (offset, *size, *stride)
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in ints) or len(size) != len(stride):
        raise UnsafePickleError(f"torch tensor: malformed offset/size/stride {offset!r}/{size!r}/{stride!r}")
    arr = storage.array
    if offset < 0 or min((*size, *stride), default=0) < 0:
        raise UnsafePickleError("torch tensor: negative offset, size or stride")
    if 0 not in size:
        last = offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
        if last >= arr.size:
            raise UnsafePickleError(f"torch tensor: element {last} outside its storage of {arr.size}")
    view = np.lib.stride_tricks.as_strided(
        arr[offset:] if arr.size else arr, shape=tuple(size), strides=tuple(s * arr.itemsize for s in stride)
    )
    return np.array(view, copy=True)


# --- the allowed names --------------------------------------------------------------------------------------

def _allowed() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {}
    for mod in ("builtins", "__builtin__"):
        for name, obj in (("set", set), ("frozenset", frozenset), ("bytearray", bytearray), ("complex", complex)):
            allowed[mod, name] = obj
    allowed["collections", "OrderedDict"] = collections.OrderedDict
    allowed["_codecs", "encode"] = _latin1_encode
    for prefix in ("numpy.core", "numpy._core"):
        allowed[f"{prefix}.multiarray", "_reconstruct"] = _multiarray._reconstruct
        allowed[f"{prefix}.multiarray", "scalar"] = _multiarray.scalar
        allowed[f"{prefix}.numeric", "_frombuffer"] = _numeric._frombuffer
    allowed["numpy", "ndarray"] = np.ndarray
    allowed["numpy", "dtype"] = np.dtype
    allowed["torch._utils", "_rebuild_tensor_v2"] = _rebuild_tensor
    allowed["torch.storage", "_load_from_bytes"] = _load_storage_bytes
    return allowed


_ALLOWED = _allowed()
_NESTED_ONLY = {("torch", name) for name in _TORCH_STORAGES}  # storage classes: only inside a storage archive


class _RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose globals come from :data:`_ALLOWED` only (see the module docstring)."""

    def __init__(self, file: BinaryIO, *, persistent: Callable[[Any], Any] | None = None,
                 torch_nested: bool = False) -> None:
        super().__init__(file, encoding="latin1")  # Python 2 str of numpy's array bytes, as numpy advises
        self._persistent = persistent
        self._torch_nested = torch_nested

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _NESTED_ONLY and self._torch_nested:
            return _StorageType(name)
        if self._torch_nested and module.startswith("torch"):
            raise UnsafePickleError(f"refused {module}.{name} inside a torch storage archive")
        if (module, name) in _ALLOWED:
            return _ALLOWED[module, name]
        hint = ""
        if module.split(".")[0] == "torch":
            hint = " (torch: plain CPU tensors are read; subclasses, parameters and other objects are not)"
        raise UnsafePickleError(f"refused global {module}.{name}: not a plain data type{hint}")

    def persistent_load(self, pid: Any) -> Any:
        if self._persistent is None:
            raise UnsafePickleError(f"refused persistent id {pid!r}: plain data pickles have none")
        return self._persistent(pid)


class _HashingReader(io.RawIOBase):
    """A read-only file wrapper that feeds every byte it passes on into a SHA-256."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.sha256 = hashlib.sha256()

    def readable(self) -> bool:
        return True

    def readinto(self, buf: Any) -> int:
        n = self._f.readinto(buf)
        if n:
            self.sha256.update(memoryview(buf)[:n])
        return n or 0


def safe_load(path: str | os.PathLike) -> tuple[Any, str]:
    """The object pickled in ``path``, read with the restricted unpickler, and the file's SHA-256 (hex).

    The hash is computed over the very bytes the unpickler reads (one pass, no second read of the file).
    Raises :class:`UnsafePickleError` (a ``pickle.UnpicklingError``) naming any refused class, and
    ``ValueError`` for a file that is not a pickle or has bytes after its end.
    """
    path = Path(path)
    with open(path, "rb") as raw:
        head = raw.read(2)
        raw.seek(0)
        if head == b"PK":
            raise ValueError(f"{path}: a zip archive, not a pickle (a torch.save file?); it is not read")
        reader = _HashingReader(raw)
        buffered = io.BufferedReader(reader)
        try:
            obj = _RestrictedUnpickler(buffered).load()
        except UnsafePickleError as e:
            raise UnsafePickleError(f"{path}: {e}") from None
        except Exception as e:  # whatever a malformed file makes the opcodes or the allowed callables raise
            raise ValueError(f"{path}: not a readable pickle: {type(e).__name__}: {e}") from None
        extra = len(buffered.read())  # bytes after STOP (read ahead or still in the file), hashed on the way
    if extra:
        raise ValueError(f"{path}: {extra} bytes after the end of the pickle (concatenated or corrupt file)")
    return obj, reader.sha256.hexdigest()
