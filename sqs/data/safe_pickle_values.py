"""What an untrusted pickle may name, and what sqs/data/safe_pickle.py builds for it: the few numpy globals (and
builtins) recognised by name, never imported, and the placeholders that stand for a dtype or an array until its
BUILD, or for a REDUCE argument. The names keep their leading underscore: they are shared only by the reader's
three files (safe_pickle.py, this, safe_pickle_opcodes.py), never a public interface.
"""

from __future__ import annotations

import struct

import numpy as np


class _Refused(Exception):
    """Raised inside the machine; `run` adds the file, offset and opcode."""


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


class _Global:
    """A numpy global named by the file, recognised by name; never the real function."""

    def __init__(self, name: str):
        self.name = name

    def __repr__(self):
        return self.name


_RECONSTRUCT, _SCALAR, _DTYPE, _NDARRAY, _ENCODE, _FROMBUFFER = (
    _Global(n) for n in ("_reconstruct", "scalar", "dtype", "ndarray", "_codecs.encode", "_frombuffer"))
_SET, _FROZENSET, _COMPLEX, _BYTEARRAY, _BYTES = (
    _Global(n) for n in ("set", "frozenset", "complex", "bytearray", "bytes"))
_BUILTINS = {"set": _SET, "frozenset": _FROZENSET, "complex": _COMPLEX, "bytearray": _BYTEARRAY, "bytes": _BYTES}
_GLOBALS = {
    # protocols below 4 (set, frozenset), below 5 (bytearray) and all (complex) spell these as a call
    **{(module, name): g for module in ("builtins", "__builtin__") for name, g in _BUILTINS.items()},
    ("numpy.core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy._core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy.core.multiarray", "scalar"): _SCALAR,
    ("numpy._core.multiarray", "scalar"): _SCALAR,
    ("numpy", "dtype"): _DTYPE,
    ("numpy", "ndarray"): _NDARRAY,
    ("_codecs", "encode"): _ENCODE,
    ("numpy.core.numeric", "_frombuffer"): _FROMBUFFER,
    ("numpy._core.numeric", "_frombuffer"): _FROMBUFFER,
}


class _Dtype:
    """`numpy.dtype(type string)` awaiting its BUILD; holds a dtype made here once the byte order is known, and
    `make(raw bytes) -> numpy scalar`, which checks the length."""

    def __init__(self, code: str):
        self.code = code
        self.dtype: np.dtype | None = None
        self.make = None

    def finish(self, dtype: np.dtype) -> None:
        self.dtype = dtype
        code = _STRUCT_CODES.get((dtype.kind, dtype.itemsize))
        if dtype.kind == "b":
            self.make = _bool_scalar
        elif code:  # 20x faster than np.frombuffer(raw, dtype)[0], the same value
            unpack = struct.Struct({"|": "="}.get(dtype.byteorder, dtype.byteorder) + code).unpack
            scalar = dtype.type
            self.make = lambda raw: scalar(unpack(raw)[0])
        else:
            self.make = lambda raw: _any_scalar(raw, dtype)


_STRUCT_CODES = {("i", 1): "b", ("i", 2): "h", ("i", 4): "i", ("i", 8): "q", ("u", 1): "B", ("u", 2): "H",
                 ("u", 4): "I", ("u", 8): "Q", ("f", 4): "f", ("f", 8): "d"}


def _bool_scalar(raw) -> np.bool_:
    if raw == b"\x01":
        return np.True_
    if raw == b"\x00":
        return np.False_
    raise _Refused(f"a bool scalar needs one byte 0 or 1, got {_short(raw)}")


def _any_scalar(raw, dtype: np.dtype):
    if type(raw) is not bytes or len(raw) != dtype.itemsize:
        raise _Refused(f"a {dtype} scalar needs {dtype.itemsize} raw bytes, got {_short(raw)}")
    return np.frombuffer(raw, dtype)[0]


class _PendingArray:
    """`_reconstruct(ndarray, (0,), b'b')` awaiting its BUILD; the memo keeps this object, so it holds the array."""

    def __init__(self):
        self.array: np.ndarray | None = None


class _ArgTuple(tuple):
    """A tuple holding numpy globals or dtypes: an argument for REDUCE/BUILD, never a value in the result."""


class _Unset:
    pass


_UNSET = _Unset()
