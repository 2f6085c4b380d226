"""Read an untrusted pickle by interpreting its opcodes, building only plain data.

`load(path)` runs the pickle's opcodes (protocols 0-5, as `pickletools` names them) in Python. It can build only
dict, list, tuple, set, frozenset, str, bytes, bytearray, int, float, complex, bool, None, and numpy scalars and
arrays of plain numeric or bool dtypes (kinds b, i, u, f, c; any byte order). It never imports or calls anything the
file names: the few globals numpy's pickles use are recognised by name and the values are built here, from a dtype
this module makes out of a plain type string, with `np.frombuffer(...).reshape(...)`:

    numpy{,._core,.core}.multiarray._reconstruct + BUILD (1, shape, dtype, is_fortran, raw bytes)   an array
    numpy{,._core,.core}.multiarray.scalar (dtype, raw bytes)                                       a scalar
    numpy.dtype ('f8', align, copy) + BUILD (3, byte order, None, None, None, -1, -1, 0)           a dtype argument
    _codecs.encode (str, 'latin1')                                             how protocol 2 writes raw bytes
    numpy{._core,.core}.numeric._frombuffer (bytes, dtype, shape, order)       how protocol 5 writes arrays

Dtype and object state from the file is never applied (numpy's `dtype.__setstate__` accepts a state declaring
object fields, and a scalar built on it holds a pointer the file chose). Object, structured, void, subarray,
string and datetime dtypes are refused, and so is every other global, and BUILD on anything but a numpy dtype or
array being reconstructed. Everything refused raises `UnsafePickleError` naming the file, the byte offset of the
opcode and what was refused.

Two rules keep the result a finite tree-like graph: a container can be filled only until it is placed inside
another one (so no structure contains itself: recursive pickles are refused), and its nesting depth is tracked as
it is built. Dict keys and set members are limited to str, 64-bit int, bool and None, whose hashes a file cannot
make collide (an int or float key table can be made quadratic). Sizes are capped by `PickleLimits`.

This file holds the entry points, the caps and the machine (its loop runs the frequent opcodes inline); the
rarer opcodes are a table in safe_pickle_opcodes.py, and what a file may name and the placeholders built for it
are in safe_pickle_values.py.
"""

from __future__ import annotations

import gc
import math
import pickletools
import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sqs.data.files import read_capped
from sqs.data.safe_pickle_opcodes import _RARE
from sqs.data.safe_pickle_values import (_BYTEARRAY, _BYTES, _COMPLEX, _DTYPE, _ENCODE, _FROMBUFFER, _FROZENSET,
                                         _NDARRAY, _RECONSTRUCT, _SCALAR, _SET, _UNSET, _any_scalar, _ArgTuple,
                                         _Dtype, _Global, _PendingArray, _Refused, _short)


class UnsafePickleError(ValueError):
    """A pickle this reader refuses (or cannot parse); the message names the file, the byte offset and why."""


@dataclass(frozen=True)
class PickleLimits:
    """Caps on what one file may make this reader allocate.

    Sized from mmdet3d's nuScenes trainval infos (info_version 1.1, 28,130 train entries): the real keyframe's entry
    in ../shared/data/nuscenes-sample is 59 KB at protocol 2, 3,633 memo slots and 11.8 KB of string payload, so
    its train file (`bench/info_pickle.py` builds one) is ~1.7 GB with ~102 M memo slots and ~0.33 GB of payload;
    the caps leave 2-6x room. Arrays: v1.1 infos hold numpy scalars only, older ones (N, 7) boxes and 4x4
    matrices, so 2^24 elements (128 MiB of float64) per array is far above need. Nesting: a real entry is 7 deep.
    """

    max_file_bytes: int = 4 << 30  # the file read into memory
    max_total_bytes: int = 2 << 30  # str/bytes payloads plus array data built, summed over the file
    max_array_elements: int = 1 << 24  # per array
    max_string_bytes: int = 256 << 20  # per str/bytes (raw array data travels as one: 2^24 complex128)
    max_depth: int = 32  # container nesting
    max_memo: int = 1 << 28  # memo slots (8 bytes each)


DEFAULT_LIMITS = PickleLimits()


_PLAIN_CODE = re.compile(r"(b1|[iu][1248]|f(2|4|8|16)|c(8|16|32))")
_CONTAINERS = frozenset({list, dict, set, frozenset, tuple})
_SPECIAL = frozenset({_Global, _Dtype, _PendingArray, _ArgTuple})
_NOT_LEAF = _CONTAINERS | _SPECIAL
_KEY_TYPES = frozenset({str, int, bool, type(None)})
_STR = frozenset({str})
_INT64 = 1 << 63

_unpack_d = struct.Struct(">d").unpack_from
_unpack_I = struct.Struct("<I").unpack_from
_unpack_Q = struct.Struct("<Q").unpack_from
_NAMES = {ord(op.code): op.name for op in pickletools.opcodes}  # opcode byte -> name, for messages


def load(path: str | Path, limits: PickleLimits = DEFAULT_LIMITS):
    """The value pickled in the file at `path`, built as described in the module; raises `UnsafePickleError`."""
    path = Path(path)
    try:  # a regular file only (a FIFO would block, /dev/zero never end), refused by size before it is read
        data = read_capped(path, limits.max_file_bytes, "pickle")
    except ValueError as e:
        raise UnsafePickleError(f"{path}: {e}") from None
    return loads(data, str(path), limits)


def loads(data: bytes, name: str = "<bytes>", limits: PickleLimits = DEFAULT_LIMITS):
    """The value pickled in `data`; `name` is the file named in errors."""
    if len(data) > limits.max_file_bytes:
        raise UnsafePickleError(f"{name}: {len(data)} bytes is over the {limits.max_file_bytes}-byte limit")
    # What this builds holds no reference cycles (a container cannot be placed inside itself), so the cyclic
    # collector would only rescan the growing result, again and again: a quarter of the time on a large file.
    collecting = gc.isenabled()
    gc.disable()
    try:
        return _Machine(bytes(data), name, limits).run()
    finally:
        if collecting:
            gc.enable()


class _Machine:
    """One load: the stack, the stack positions of pending MARKs, the memo (a list: pickles number it from 0), the
    depth of each open container, and the running payload total."""

    def __init__(self, data: bytes, name: str, limits: PickleLimits):
        self.data, self.name, self.limits = data, name, limits
        self.stack: list = []
        self.marks: list[int] = []
        self.memo: list = []
        self.open: dict[int, int] = {}  # id -> depth of containers not yet placed inside another
        self.walked: dict[int, tuple[object, int]] = {}  # id -> (container, depth) of placed ones seen again
        self.total = 0

    # -- the loop ------------------------------------------------------------------------------------------------

    def run(self):
        self.at = (0, 0)
        try:
            return self._loop()
        except UnsafePickleError:
            raise
        except _Refused as e:
            raise UnsafePickleError(f"{self.name}: {self._where()}: {e}") from None
        except (IndexError, KeyError, TypeError, ValueError, struct.error, UnicodeError, OverflowError,
                MemoryError, AttributeError) as e:
            if self.at[1] >= len(self.data):
                raise UnsafePickleError(f"{self.name}: byte {self.at[1]}: the file ends before STOP "
                                        "(truncated)") from None
            detail = f"{type(e).__name__}: {e}".replace("\n", " ")[:300]
            raise UnsafePickleError(f"{self.name}: {self._where()}: malformed or truncated pickle ({detail})") from None

    def _where(self) -> str:
        op, pos = self.at
        return f"byte {pos} ({_NAMES.get(op, f'unknown opcode {op:#04x}')})"

    def _loop(self):
        """Interpret opcodes until STOP. The frequent ones are inlined here (a trainval info file runs ~10^8 of
        them); the rest go through `_RARE`."""
        data, stack, memo, limits = self.data, self.stack, self.memo, self.limits
        end = len(data)
        if end == 0:
            raise UnsafePickleError(f"{self.name}: empty file")
        max_str = min(limits.max_string_bytes, limits.max_total_bytes)
        rare = _RARE
        max_memo = limits.max_memo
        open_ = self.open
        pos = start = op = 0
        try:
            while True:
                start = pos
                op = data[pos]
                pos += 1
                if op == 0x72 or op == 0x71:  # LONG_BINPUT, BINPUT
                    if op == 0x72:
                        i = _unpack_I(data, pos)[0]
                        pos += 4
                    else:
                        i = data[pos]
                        pos += 1
                    if i == len(memo) < max_memo:
                        memo.append(stack[-1])
                    else:
                        self._put(i, stack[-1])
                elif op == 0x68 or op == 0x6A:  # BINGET, LONG_BINGET
                    if op == 0x68:
                        v = memo[data[pos]]
                        pos += 1
                    else:
                        v = memo[_unpack_I(data, pos)[0]]
                        pos += 4
                    if type(v) is _PendingArray or v is _UNSET:
                        v = self._memo_value(v)
                    stack.append(v)
                elif op == 0x47:  # BINFLOAT
                    stack.append(_unpack_d(data, pos)[0])
                    pos += 8
                elif op == 0x58 or op == 0x8C:  # BINUNICODE, SHORT_BINUNICODE
                    if op == 0x58:
                        n = _unpack_I(data, pos)[0]
                        pos += 4
                    else:
                        n = data[pos]
                        pos += 1
                    if n > max_str or pos + n > end:
                        self._too_long(n, end - pos)
                    self.total += n
                    stack.append(data[pos:pos + n].decode("utf-8", "surrogatepass"))
                    pos += n
                elif op == 0x52:  # REDUCE
                    args = stack.pop()
                    func = stack[-1]
                    if (func is _SCALAR and type(args) is _ArgTuple and len(args) == 2 and type(args[0]) is _Dtype
                            and args[0].make):
                        stack[-1] = args[0].make(args[1])  # the numpy scalar of (dtype, raw bytes)
                    elif (func is _ENCODE and type(args) is tuple and len(args) == 2 and type(args[0]) is str
                          and args[1] == "latin1"):
                        self.total += len(args[0])
                        stack[-1] = args[0].encode("latin-1")  # how protocol 2 spells bytes
                    else:
                        stack[-1] = self._reduce(func, args)
                elif op == 0x86:  # TUPLE2
                    b = stack.pop()
                    a = stack[-1]
                    if type(a) in _NOT_LEAF or type(b) in _NOT_LEAF:
                        stack[-1] = _ArgTuple((a, b)) if type(a) is _Dtype and type(b) is bytes else self._tuple([a, b])
                    else:
                        stack[-1] = (a, b)
                elif op == 0x28:  # MARK
                    self.marks.append(len(stack))
                elif op == 0x65:  # APPENDS
                    items = self._pop_mark()
                    target = stack[-1]
                    # Most batches are numbers into a list still being filled: checked in C, nothing to track.
                    if not (type(target) is list and id(target) in open_ and _NOT_LEAF.isdisjoint(map(type, items))):
                        self._fill(target, list, items)
                    target.extend(items)
                elif op == 0x75:  # SETITEMS
                    items = self._pop_mark()
                    target = stack[-1]
                    keys = items[::2]
                    if not (type(target) is dict and id(target) in open_ and _NOT_LEAF.isdisjoint(map(type, items))
                            and _STR.issuperset(map(type, keys))):
                        self._fill(target, dict, items, keys=keys)
                    target.update(zip(keys, items[1::2]))
                elif op == 0x4B:  # BININT1
                    stack.append(data[pos])
                    pos += 1
                elif op == 0x5D:  # EMPTY_LIST
                    v = []
                    open_[id(v)] = 1
                    stack.append(v)
                elif op == 0x7D:  # EMPTY_DICT
                    v = {}
                    open_[id(v)] = 1
                    stack.append(v)
                elif op == 0x88:  # NEWTRUE
                    stack.append(True)
                elif op == 0x89:  # NEWFALSE
                    stack.append(False)
                elif op == 0x4E:  # NONE
                    stack.append(None)
                elif op == 0x2E:  # STOP
                    return self._result()
                else:
                    handler = rare.get(op)
                    if handler is None:
                        raise _Refused("opcode not allowed" if op in _NAMES else "unknown opcode")
                    pos = handler(self, pos)
        finally:
            self.at = (op, start)

    # -- memo, marks, containers -----------------------------------------------------------------------------

    def _put(self, index: int, value) -> None:
        memo = self.memo
        if index < len(memo):
            memo[index] = value
            return
        if index >= self.limits.max_memo:
            raise _Refused(f"memo index {index} is over the limit of {self.limits.max_memo}")
        if index > len(memo):
            memo.extend([_UNSET] * (index - len(memo)))
        memo.append(value)

    def _memo_value(self, v):
        if v is _UNSET:
            raise _Refused("memo slot read before it was written")
        if v.array is None:
            raise _Refused("array used before its BUILD")
        return v.array

    def _pop_mark(self) -> list:
        if not self.marks:
            raise _Refused("no MARK to pop to")
        k = self.marks.pop()
        stack = self.stack
        if k > len(stack):
            raise _Refused("stack underflow below the MARK")
        items = stack[k:]
        del stack[k:]
        return items

    def _fill(self, target, kind: type, items: list, keys: list | None = None) -> None:
        """Check that `items` may go into `target` (a `kind` still open) and update its depth; closes the items."""
        if type(target) is not kind:
            raise _Refused(f"cannot add items to a {type(target).__name__}")
        depth = self.open.get(id(target))
        if depth is None:
            raise _Refused(f"{kind.__name__} changed after it was placed inside another container "
                           "(a recursive or rewritten structure)")
        self.open[id(target)] = max(depth, self._depth(items, target))
        if keys is not None:
            self._check_keys(keys)

    def _depth(self, items, target=None) -> int:
        """1 + the deepest of `items`, closing those that are open containers."""
        types = set(map(type, items))
        if not types.isdisjoint(_SPECIAL):
            bad = next(t for t in types if t in _SPECIAL)
            raise _Refused(f"a numpy global or dtype used as a value ({bad.__name__.strip('_')})")
        if types.isdisjoint(_CONTAINERS):
            return 1
        deepest = 0
        open_ = self.open
        for v in items:
            if type(v) in _CONTAINERS:
                if v is target:
                    raise _Refused("a container placed inside itself (recursive structure)")
                d = open_.pop(id(v), None)
                if d is None:
                    d = self._placed_depth(v)
                if d > deepest:
                    deepest = d
        if deepest + 1 > self.limits.max_depth:
            raise _Refused(f"containers nested deeper than {self.limits.max_depth}")
        return deepest + 1

    def _placed_depth(self, root) -> int:
        """Depth of a container already placed elsewhere (a shared reference): its subtree can no longer change."""
        walked = self.walked
        if id(root) in walked:
            return walked[id(root)][1]
        todo, busy = [(root, False)], set()
        while todo:
            obj, done = todo.pop()
            kids = [c for c in (obj.values() if type(obj) is dict else obj) if type(c) in _CONTAINERS]
            if type(obj) is dict:
                kids += [c for c in obj if type(c) in _CONTAINERS]
            if done:
                busy.discard(id(obj))
                d = 1 + max((walked[id(c)][1] if id(c) in walked else self.open.get(id(c), 1) for c in kids),
                            default=0)
                if d > self.limits.max_depth:
                    raise _Refused(f"containers nested deeper than {self.limits.max_depth}")
                walked[id(obj)] = (obj, d)
                continue
            if id(obj) in walked:
                continue
            busy.add(id(obj))
            todo.append((obj, True))
            for c in kids:
                if id(c) in busy:
                    raise _Refused("a container placed inside itself (recursive structure)")
                if id(c) not in walked:
                    todo.append((c, False))
        return walked[id(root)][1]

    def _check_keys(self, keys) -> None:
        types = set(map(type, keys))
        if not types <= _KEY_TYPES:
            bad = next(t for t in types if t not in _KEY_TYPES)
            raise _Refused(f"dict key or set member of type {bad.__name__} (allowed: str, int, bool, None)")
        if int in types:
            for k in keys:
                if type(k) is int and not -_INT64 <= k < _INT64:
                    raise _Refused(f"dict key or set member {k} is outside the 64-bit range")

    def _tuple(self, items: list):
        types = set(map(type, items))
        if not types.isdisjoint(_SPECIAL):
            return _ArgTuple(items)
        t = tuple(items)
        if not types.isdisjoint(_CONTAINERS):
            self.open[id(t)] = self._depth(items)
        return t

    def _new_container(self, value, items: list, keys: list | None = None):
        if items:
            self.open[id(value)] = self._depth(items)
        else:
            self.open[id(value)] = 1
        if keys is not None:
            self._check_keys(keys)
        return value

    def _count(self, n: int) -> None:
        self.total += n
        if self.total > self.limits.max_total_bytes:
            raise _Refused(f"over the limit of {self.limits.max_total_bytes} bytes of strings and arrays")

    def _too_long(self, n: int, left: int):
        if n > self.limits.max_string_bytes:
            raise _Refused(f"a string of {n} bytes is over the limit of {self.limits.max_string_bytes}")
        if n > left:
            raise _Refused(f"a string declares {n} bytes but only {left} remain (truncated file)")
        raise _Refused(f"over the limit of {self.limits.max_total_bytes} bytes of strings and arrays")

    def _result(self):
        if len(self.stack) != 1 or self.marks:
            raise _Refused(f"STOP with {len(self.stack)} values on the stack")
        if self.total > self.limits.max_total_bytes:
            raise _Refused(f"over the limit of {self.limits.max_total_bytes} bytes of strings and arrays")
        value = self.stack[0]
        if type(value) in _SPECIAL:
            raise _Refused(f"the result is a numpy global or dtype ({type(value).__name__.strip('_')})")
        return value

    # -- numpy -----------------------------------------------------------------------------------------------

    def _reduce(self, func, args):
        if type(args) not in (tuple, _ArgTuple):
            raise _Refused(f"REDUCE arguments are a {type(args).__name__}, not a tuple")
        if func is _SCALAR:
            return self._scalar(*args)
        if func is _ENCODE:
            return self._encode(*args)
        if func is _DTYPE:
            return self._new_dtype(*args)
        if func is _RECONSTRUCT:
            cls, shape, code = args
            if cls is not _NDARRAY or shape != (0,) or code != b"b":
                raise _Refused(f"_reconstruct{args!r} is not how numpy pickles an ndarray")
            return _PendingArray()
        if func is _FROMBUFFER:
            raw, dtype, shape, order = args
            if type(raw) not in (bytes, bytearray) or order not in ("C", "F"):
                raise _Refused("_frombuffer needs raw bytes and order 'C' or 'F'")
            return self._array(raw, dtype, shape, order == "F")
        if func is _SET or func is _FROZENSET:
            return self._set(func, args)
        if func is _COMPLEX:
            if not all(type(x) in (float, int) for x in args) or len(args) > 2:
                raise _Refused(f"complex{_short(args)}: only numbers")
            return complex(*args)
        if func is _BYTEARRAY:
            return self._bytearray(args)
        if func is _BYTES and args == ():
            return b""  # protocols 0-2 write empty bytes as bytes()
        if type(func) is _Global:
            raise _Refused(f"REDUCE of numpy.{func.name} is not how numpy pickles arrays or scalars")
        raise _Refused(f"REDUCE of a {type(func).__name__}: only numpy's reconstructors can be called")

    def _set(self, func, args):
        items = list(args[0]) if args else []
        if len(args) > 1 or (args and type(args[0]) is not list):
            raise _Refused(f"{func.name}{_short(args)}: expected one list of members")
        self._check_keys(items)
        value = (set if func is _SET else frozenset)(items)
        return self._new_container(value, items)

    def _bytearray(self, args):
        if not args:
            return bytearray()
        if len(args) == 1 and type(args[0]) is bytes:
            return bytearray(args[0])
        if len(args) == 2 and type(args[0]) is str and args[1] in ("latin-1", "latin1"):
            self._count(len(args[0]))
            return bytearray(args[0].encode("latin-1"))
        raise _Refused(f"bytearray{_short(args)}: expected bytes or a latin-1 str")

    def _new_dtype(self, code, align=False, copy=True):
        if type(code) is not str or not _PLAIN_CODE.fullmatch(code):
            raise _Refused(f"dtype {code!r} refused: only bool, int, uint, float and complex dtypes are allowed "
                           "(no object, structured, void, string or datetime)")
        if type(align) is not bool or align or type(copy) is not bool:
            raise _Refused(f"dtype{(code, align, copy)!r}: unexpected arguments")
        return _Dtype(code)

    def _build_dtype(self, d: _Dtype, state) -> None:
        if d.dtype is not None:
            raise _Refused("dtype built twice")
        plain = (type(state) is tuple and len(state) == 8 and state[0] == 3 and state[1] in ("<", ">", "|", "=")
                 and state[2:5] == (None, None, None) and state[5:] == (-1, -1, 0))
        if not plain:
            raise _Refused(f"dtype state {_short(state)} refused: it declares fields, a subarray, metadata or "
                           "flags; only a plain byte order is accepted")
        order = "" if state[1] == "|" else state[1]
        d.finish(np.dtype(order + d.code))

    def _plain_dtype(self, d) -> np.dtype:
        if type(d) is not _Dtype or d.dtype is None:
            raise _Refused(f"expected a numpy dtype (pickled as numpy.dtype + BUILD), got {type(d).__name__}")
        return d.dtype

    def _scalar(self, dtype, raw):
        return _any_scalar(raw, self._plain_dtype(dtype))

    def _encode(self, text, encoding):
        if type(text) is not str or encoding not in ("latin1", "latin-1"):
            raise _Refused(f"_codecs.encode{_short((text, encoding))}: only str to latin1 bytes is allowed")
        self._count(len(text))
        return text.encode("latin-1")

    def _build_array(self, pending: _PendingArray, state) -> np.ndarray:
        if pending.array is not None:
            raise _Refused("array built twice")
        if type(state) not in (tuple, _ArgTuple) or len(state) != 5 or state[0] != 1:
            raise _Refused(f"ndarray state {_short(state)} is not (1, shape, dtype, is_fortran, data)")
        _, shape, dtype, fortran, raw = state
        if type(fortran) is not bool:
            raise _Refused("ndarray state: is_fortran is not a bool")
        if type(raw) not in (bytes, bytearray):
            raise _Refused(f"ndarray data is a {type(raw).__name__}, not raw bytes (an object array?)")
        pending.array = self._array(raw, dtype, shape, fortran)
        return pending.array

    def _array(self, raw, dtype, shape, fortran: bool) -> np.ndarray:
        dt = self._plain_dtype(dtype)
        if type(shape) is not tuple or not all(type(n) is int and n >= 0 for n in shape):
            raise _Refused(f"array shape {_short(shape)} is not a tuple of non-negative ints")
        count = math.prod(shape)
        if count > self.limits.max_array_elements:
            raise _Refused(f"array of shape {shape} ({count} elements) is over the limit of "
                           f"{self.limits.max_array_elements} elements")
        if len(raw) != count * dt.itemsize:
            raise _Refused(f"array of shape {shape} and dtype {dt} needs {count * dt.itemsize} bytes, "
                           f"the file holds {len(raw)}")
        self._count(count * dt.itemsize)
        if dt.kind == "b" and count and np.frombuffer(raw, np.uint8).max() > 1:
            raise _Refused("bool array with bytes other than 0 and 1")
        order = "F" if fortran else "C"
        if count == 0:
            return np.empty(shape, dt, order=order)
        return np.frombuffer(raw, dt).reshape(shape, order=order).copy(order="K")
