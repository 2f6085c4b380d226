"""The rarer opcodes of sqs/data/safe_pickle.py's machine, one function each: (machine, position after the opcode
byte) -> position after its argument, in the table `_RARE` by opcode byte. The frequent opcodes are inlined in
the machine's loop; an opcode in neither is refused. The caps on the text and long arguments these read are here
too; the caps on what a file builds are `PickleLimits`.
"""

from __future__ import annotations

import codecs
import struct
from typing import TYPE_CHECKING

from sqs.data.safe_pickle_values import _GLOBALS, _UNSET, _Dtype, _PendingArray, _Refused

if TYPE_CHECKING:
    from sqs.data.safe_pickle import _Machine

_MAX_LONG_BYTES = 64  # LONG1/LONG4 payload: numpy int64 values need 9
_MAX_LINE = 1 << 16  # protocol-0 text arguments (numbers, global names)
_unpack_i = struct.Struct("<i").unpack_from
_unpack_H = struct.Struct("<H").unpack_from


def _line(m: _Machine, pos: int) -> tuple[bytes, int]:
    end = m.data.find(b"\n", pos, pos + _MAX_LINE)
    if end < 0:
        raise _Refused("text argument without a newline (truncated or too long)")
    return m.data[pos:end], end + 1


def _push(m: _Machine, value):
    m.stack.append(value)


def _op_proto(m, pos):
    if m.data[pos] > 5:
        raise _Refused(f"protocol {m.data[pos]} is newer than 5")
    return pos + 1


def _op_frame(m, pos):
    if pos + 8 > len(m.data):
        raise _Refused("truncated FRAME")
    return pos + 8  # a buffering hint: the opcodes follow in line


def _op_binint(m, pos):
    _push(m, _unpack_i(m.data, pos)[0])
    return pos + 4


def _op_binint2(m, pos):
    _push(m, _unpack_H(m.data, pos)[0])
    return pos + 2


def _op_long(m, pos, size_bytes):
    n = int.from_bytes(m.data[pos:pos + size_bytes], "little", signed=size_bytes == 4)
    pos += size_bytes
    if n < 0 or n > _MAX_LONG_BYTES or pos + n > len(m.data):
        raise _Refused(f"a long integer of {n} bytes (limit {_MAX_LONG_BYTES})")
    _push(m, int.from_bytes(m.data[pos:pos + n], "little", signed=True))
    return pos + n


def _op_int(m, pos):
    text, pos = _line(m, pos)
    _push(m, {b"00": False, b"01": True}[text] if text in (b"00", b"01") else int(text))
    return pos


def _op_long_text(m, pos):
    text, pos = _line(m, pos)
    _push(m, int(text[:-1] if text.endswith(b"L") else text))
    return pos


def _op_float(m, pos):
    text, pos = _line(m, pos)
    _push(m, float(text))
    return pos


def _sized(m, pos, size_bytes: int) -> tuple[bytes, int]:
    """The payload of a length-prefixed str/bytes opcode, checked against the caps before it is sliced."""
    data = m.data
    if pos + size_bytes > len(data):
        raise _Refused("truncated length")
    n = int.from_bytes(data[pos:pos + size_bytes], "little", signed=size_bytes == 4 and data[pos - 1] == 0x54)
    pos += size_bytes
    if n < 0:
        raise _Refused(f"negative length {n}")
    if n > m.limits.max_string_bytes or pos + n > len(data):
        m._too_long(n, len(data) - pos)
    m._count(n)
    return data[pos:pos + n], pos + n


def _op_text_str(m, pos):
    """Protocol 0 STRING: a quoted repr, read as pickle.load does by default (escape-decoded, ASCII)."""
    text, pos = _line(m, pos)
    if len(text) < 2 or text[0] != text[-1] or text[:1] not in (b"'", b'"'):
        raise _Refused("STRING argument is not quoted")
    m._count(len(text))
    _push(m, codecs.escape_decode(text[1:-1])[0].decode("ascii"))
    return pos


def _op_unicode(m, pos):
    text, pos = _line(m, pos)
    m._count(len(text))
    _push(m, text.decode("raw-unicode-escape"))
    return pos


def _bin(size_bytes: int, make):
    def op(m, pos):
        raw, pos = _sized(m, pos, size_bytes)
        _push(m, make(raw))
        return pos
    return op


def _op_empty(make):
    def op(m, pos):
        value = make()
        if type(value) is not tuple:
            m.open[id(value)] = 1
        _push(m, value)
        return pos
    return op


def _op_tuple_n(n: int):
    def op(m, pos):
        stack = m.stack
        if len(stack) < n or (m.marks and len(stack) - n < m.marks[-1]):
            raise _Refused("stack underflow")
        items = stack[len(stack) - n:]
        del stack[len(stack) - n:]
        _push(m, m._tuple(items))
        return pos
    return op


def _op_tuple(m, pos):
    _push(m, m._tuple(m._pop_mark()))
    return pos


def _op_list(m, pos):
    items = m._pop_mark()
    _push(m, m._new_container(list(items), items))
    return pos


def _op_dict(m, pos):
    items = m._pop_mark()
    if len(items) % 2:
        raise _Refused("DICT with an odd number of items")
    _push(m, m._new_container(dict(zip(items[::2], items[1::2])), items, keys=items[::2]))
    return pos


def _op_frozenset(m, pos):
    items = m._pop_mark()
    m._check_keys(items)
    _push(m, m._new_container(frozenset(items), items))
    return pos


def _op_additems(m, pos):
    items = m._pop_mark()
    m._fill(m.stack[-1], set, items, keys=items)
    m.stack[-1].update(items)
    return pos


def _op_append(m, pos):
    item = m.stack.pop()
    m._fill(m.stack[-1], list, [item])
    m.stack[-1].append(item)
    return pos


def _op_setitem(m, pos):
    value = m.stack.pop()
    key = m.stack.pop()
    m._fill(m.stack[-1], dict, [key, value], keys=[key])
    m.stack[-1][key] = value
    return pos


def _op_pop(m, pos):
    if m.marks and m.marks[-1] == len(m.stack):
        m.marks.pop()  # POP of an empty marked region drops the mark, as pickle does
    else:
        m.stack.pop()
    return pos


def _op_pop_mark(m, pos):
    m._pop_mark()
    return pos


def _op_dup(m, pos):
    _push(m, m.stack[-1])
    return pos


def _op_get(m, pos):
    text, pos = _line(m, pos)
    index = int(text)
    if index < 0:
        raise _Refused(f"memo index {index}")
    v = m.memo[index]
    if type(v) is _PendingArray or v is _UNSET:
        v = m._memo_value(v)
    _push(m, v)
    return pos


def _op_put(m, pos):
    text, pos = _line(m, pos)
    index = int(text)
    if index < 0:
        raise _Refused(f"memo index {index}")
    m._put(index, m.stack[-1])
    return pos


def _op_memoize(m, pos):
    m._put(len(m.memo), m.stack[-1])
    return pos


def _global(m: _Machine, module: str, name: str):
    value = _GLOBALS.get((module, name))
    if value is None:
        module, name = (text.encode("unicode_escape").decode("ascii")[:200] for text in (module, name))
        raise _Refused(f"refusing to unpickle {module}.{name}: only numpy arrays, numpy scalars and builtin "
                       "containers, strings and numbers are allowed")
    _push(m, value)


def _op_global(m, pos):
    module, pos = _line(m, pos)
    name, pos = _line(m, pos)
    _global(m, module.decode("utf-8", "replace"), name.decode("utf-8", "replace"))
    return pos


def _op_stack_global(m, pos):
    name = m.stack.pop()
    module = m.stack.pop()
    if type(module) is not str or type(name) is not str:
        raise _Refused("STACK_GLOBAL needs two strings")
    _global(m, module, name)
    return pos


def _op_build(m, pos):
    state = m.stack.pop()
    target = m.stack[-1]
    if type(target) is _Dtype:
        m._build_dtype(target, state)
    elif type(target) is _PendingArray:
        m.stack[-1] = m._build_array(target, state)
    else:
        raise _Refused(f"BUILD on a {type(target).__name__}: file state is applied only to numpy dtypes and arrays")
    return pos


def _op_binstring(size_bytes):
    return _bin(size_bytes, lambda raw: raw.decode("ascii"))


_RARE = {
    0x80: _op_proto,
    0x95: _op_frame,
    0x4A: _op_binint,
    0x4D: _op_binint2,
    0x8A: lambda m, pos: _op_long(m, pos, 1),
    0x8B: lambda m, pos: _op_long(m, pos, 4),
    0x49: _op_int,
    0x4C: _op_long_text,
    0x46: _op_float,
    0x53: _op_text_str,
    0x54: _op_binstring(4),  # BINSTRING
    0x55: _op_binstring(1),  # SHORT_BINSTRING
    0x42: _bin(4, bytes),  # BINBYTES
    0x43: _bin(1, bytes),  # SHORT_BINBYTES
    0x8E: _bin(8, bytes),  # BINBYTES8
    0x96: _bin(8, bytearray),  # BYTEARRAY8
    0x56: _op_unicode,
    0x8D: _bin(8, lambda raw: raw.decode("utf-8", "surrogatepass")),  # BINUNICODE8
    0x29: _op_empty(tuple),
    0x8F: _op_empty(set),
    0x74: _op_tuple,
    0x85: _op_tuple_n(1),
    0x87: _op_tuple_n(3),
    0x6C: _op_list,
    0x64: _op_dict,
    0x91: _op_frozenset,
    0x90: _op_additems,
    0x61: _op_append,
    0x73: _op_setitem,
    0x30: _op_pop,
    0x31: _op_pop_mark,
    0x32: _op_dup,
    0x67: _op_get,
    0x70: _op_put,
    0x94: _op_memoize,
    0x63: _op_global,
    0x93: _op_stack_global,
    0x62: _op_build,
}
# Refused by omission: INST, OBJ, NEWOBJ, NEWOBJ_EX (build instances of a class), EXT1/2/4 (the copyreg registry),
# PERSID, BINPERSID (persistent ids), NEXT_BUFFER, READONLY_BUFFER (out-of-band buffers).
