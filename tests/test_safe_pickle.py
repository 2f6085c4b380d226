"""sqs.data.safe_pickle: the real info file reads as pickle.load reads it; hand-assembled hostile pickles are refused
by name and offset, without a signal, within a time and a memory bound."""

import pickle
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from sqs.data.safe_pickle import PickleLimits, UnsafePickleError, load, loads

SAMPLE_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-sample"
PKL = SAMPLE_DIR / "n015-2018-07-24-11-22-45+0800.pkl"
REPO = Path(__file__).resolve().parents[1]


# -- hand-assembled opcodes (pickletools names) ------------------------------------------------------------------

P2 = b"\x80\x02"  # PROTO 2
MARK, TUPLE, TUPLE1, TUPLE2, TUPLE3, REDUCE, BUILD, STOP = b"(", b"t", b"\x85", b"\x86", b"\x87", b"R", b"b", b"."
NONE, TRUE, FALSE, EMPTY_LIST, EMPTY_DICT, APPEND = b"N", b"\x88", b"\x89", b"]", b"}", b"a"


def glob(module, name):
    return b"c" + f"{module}\n{name}\n".encode()


def text(s):
    raw = s.encode()
    return b"X" + struct.pack("<I", len(raw)) + raw


def raw_bytes(b):
    return b"B" + struct.pack("<I", len(b)) + b


def num(i):
    return b"J" + struct.pack("<i", i)


def dtype(code, state):
    """numpy.dtype(code, False, True) + BUILD state, as numpy pickles a dtype."""
    return glob("numpy", "dtype") + text(code) + FALSE + TRUE + TUPLE3 + REDUCE + state + BUILD


PLAIN_F8_STATE = MARK + num(3) + text("<") + NONE + NONE + NONE + num(-1) + num(-1) + num(0) + TUPLE


def reconstruct(shape, code, data):
    """numpy's _reconstruct(ndarray, (0,), b'b') + BUILD (1, shape, dtype, False, data)."""
    dims = MARK + b"".join(num(n) if n < 2**31 else b"\x8a\x08" + struct.pack("<q", n) for n in shape) + TUPLE
    return (glob("numpy._core.multiarray", "_reconstruct") + glob("numpy", "ndarray") + num(0) + TUPLE1
            + raw_bytes(b"b") + TUPLE3 + REDUCE
            + MARK + num(1) + dims + dtype(code, PLAIN_F8_STATE) + FALSE + raw_bytes(data) + TUPLE + BUILD)


def refused(data, *phrases, limits=PickleLimits()):
    with pytest.raises(UnsafePickleError) as e:
        loads(data, "hostile.pkl", limits)
    message = str(e.value)
    assert message.startswith("hostile.pkl: ") and "\n" not in message
    for phrase in phrases:
        assert phrase in message, message
    return message


def same(a, b, path="root"):
    """Equal values of the same types all the way down (arrays: dtype, shape, layout, values)."""
    assert type(a) is type(b), (path, type(a), type(b))
    if isinstance(a, dict):
        assert list(a) == list(b), path
        for k in a:
            same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.shape == b.shape and a.dtype.newbyteorder("=") == b.dtype.newbyteorder("="), path
        assert a.flags.f_contiguous == b.flags.f_contiguous and a.flags.writeable, path
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b or (a != a and b != b), (path, a, b)


# -- what it reads -------------------------------------------------------------------------------------------------

@pytest.mark.skipif(not PKL.exists(), reason="the real nuScenes sample is not beside the repository")
def test_the_real_info_file_reads_exactly_as_pickle_load_reads_it():
    ours = load(PKL)
    with open(PKL, "rb") as f:
        theirs = pickle.load(f)
    same(ours, theirs)
    inst = ours["data_list"][0]["instances"][0]
    assert type(inst["num_lidar_pts"]) is np.int64 and type(inst["bbox_3d_isvalid"]) is np.bool_
    assert len(ours["data_list"][0]["instances"]) == 69


@pytest.mark.parametrize("protocol", range(6))
def test_every_protocol_builds_the_allowed_types(protocol):
    shared = [1, 2]
    value = {
        "plain": [0, -1, 255, 65536, -2**31, 2**62, 2.5, float("inf"), 1 - 2j, None, True, "é€", b"", b"\x00raw",
                  bytearray(b"ba"), (1, "t"), {3, "s"}, frozenset({4}), shared, shared, [[[]]]],
        "arrays": [np.arange(6, dtype=">f4").reshape(2, 3), np.asfortranarray(np.arange(6.0).reshape(2, 3)),
                   np.array(3.5), np.zeros((0, 3)), np.array([True, False]), np.arange(4, dtype=np.uint16),
                   np.array([1 + 2j], dtype=np.complex64), np.array([-7], dtype=np.int8)],
        "scalars": [np.float32(1.5), np.float64(-0.0), np.int64(-3), np.bool_(True), np.uint8(7),
                    np.complex128(1j), np.float16(2), np.int16(-2)],
    }
    data = pickle.dumps(value, protocol=protocol)
    ours = loads(data)
    same(ours, pickle.loads(data))
    assert ours["plain"][-3] is ours["plain"][-2]  # a shared reference stays shared


# -- what it refuses -------------------------------------------------------------------------------------------

def _run_isolated(data: bytes, timeout=60) -> subprocess.CompletedProcess:
    """Read `data` in a child limited to 2 GiB of address space; a 1 TiB allocation would show as MemoryError."""
    code = textwrap.dedent(f"""
        import resource, sys
        resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))
        sys.path.insert(0, {str(REPO)!r})
        from sqs.data.safe_pickle import loads, UnsafePickleError
        try:
            value = loads(sys.stdin.buffer.read(), "hostile.pkl")
            print("LOADED", repr(value)[:200])
        except UnsafePickleError as e:
            print("REFUSED", e)
    """)
    result = subprocess.run([sys.executable, "-c", code], input=data, capture_output=True, timeout=timeout)
    assert result.returncode >= 0, f"killed by signal {-result.returncode}: {result.stderr.decode()[-500:]}"
    return result


def _refused_isolated(data: bytes, *phrases):
    result = _run_isolated(data)
    out = result.stdout.decode()
    assert result.returncode == 0 and out.startswith("REFUSED hostile.pkl: byte "), (out, result.stderr.decode())
    for phrase in phrases:
        assert phrase in out, out
    return out


def test_a_dtype_state_declaring_an_object_field_never_reaches_numpy():
    """The issue's segfault: dtype.__setstate__ given an object field, then `scalar` with a pointer the file chose."""
    object_dtype = glob("numpy", "dtype") + text("O8") + FALSE + TRUE + TUPLE3 + REDUCE
    fields = EMPTY_DICT + text("a") + object_dtype + num(0) + TUPLE2 + b"s"
    state = MARK + num(3) + text("|") + NONE + MARK + text("a") + TUPLE + fields + num(8) + num(1) + num(27) + TUPLE
    forged = P2 + glob("numpy.core.multiarray", "scalar") + dtype("V8", state) + raw_bytes(b"\x41" * 8) + TUPLE2
    forged += REDUCE + STOP
    _refused_isolated(forged, "(REDUCE): dtype 'V8' refused")
    # The same state on a plain code: refused at BUILD, the state is never applied.
    plain_fields = EMPTY_DICT + text("a") + num(0) + b"s"
    state = MARK + num(3) + text("|") + NONE + MARK + text("a") + TUPLE + plain_fields + num(8) + num(1) + num(27)
    refused(P2 + dtype("f8", state + TUPLE) + STOP, "(BUILD): dtype state", "declares fields")
    subarray = MARK + num(3) + text("|") + dtype("f4", PLAIN_F8_STATE) + MARK + num(2) + TUPLE + TUPLE2
    subarray += NONE + NONE + num(8) + num(4) + num(0) + TUPLE
    refused(P2 + dtype("f8", subarray) + STOP, "(BUILD): dtype state")
    refused(P2 + dtype("V8", subarray) + STOP, "(REDUCE): dtype 'V8' refused")


@pytest.mark.parametrize("shape", [(1 << 40,), (10**6, 10**6)], ids=["1TiB", "1e12-elements"])
def test_a_huge_array_is_refused_before_anything_is_allocated(shape):
    out = _refused_isolated(P2 + reconstruct(shape, "u1", b"\x00" * 8) + STOP, "(BUILD)", "over the limit of")
    assert "elements" in out and "MemoryError" not in out


def test_a_lying_array_length_and_a_small_element_cap_are_refused():
    refused(P2 + reconstruct((3,), "f8", b"\x00" * 8) + STOP, "needs 24 bytes, the file holds 8")
    ok = P2 + reconstruct((2,), "f8", b"\x00" * 16) + STOP
    assert loads(ok).tolist() == [0.0, 0.0]
    refused(ok, "over the limit of 1 elements", limits=PickleLimits(max_array_elements=1))


@pytest.mark.parametrize("value, phrase", [
    (np.zeros(2, dtype=[("a", "f4"), ("b", "i4")]), "dtype 'V8' refused"),
    (np.array([1, "a"], dtype=object), "dtype 'O8' refused"),
    (np.array(["2020-01-01"], dtype="M8[D]"), "dtype 'M8' refused"),
    (np.array(["ab"]), "dtype 'U2' refused"),
    (np.dtype("f8"), "the result is a numpy global or dtype"),
])
def test_non_numeric_dtypes_are_refused(value, phrase):
    refused(pickle.dumps(value, protocol=2), phrase)


@pytest.mark.parametrize("module, name", [("os", "system"), ("posix", "system"), ("builtins", "eval"),
                                          ("builtins", "getattr"), ("subprocess", "Popen")])
def test_a_reduce_to_code_is_refused_and_runs_nothing(tmp_path, module, name):
    marker = tmp_path / "owned"
    data = P2 + glob(module, name) + text(f"touch {marker}") + TUPLE1 + REDUCE + STOP
    _refused_isolated(data, f"byte 2 (GLOBAL): refusing to unpickle {module}.{name}")
    assert not marker.exists()


def test_reduce_of_os_system_as_pickle_writes_it_names_the_global_and_offset():
    class Evil:
        def __reduce__(self):
            import os
            return (os.system, ("echo owned",))

    data = pickle.dumps({"data_list": [Evil()]}, protocol=4)
    offset = data.index(b"\x93")  # STACK_GLOBAL
    refused(data, f"byte {offset} (STACK_GLOBAL): refusing to unpickle posix.system")


@pytest.mark.parametrize("make", [
    lambda: (lambda x: (x.append(x), x)[1])([]),
    lambda: (lambda d: (d.update(me=d), d)[1])({}),
    lambda: (lambda t: (t[0].append(t), t)[1])(([],)),
], ids=["list", "dict", "tuple-list"])
def test_a_recursive_structure_is_refused_promptly(make):
    for protocol in (2, 5):
        refused(pickle.dumps(make(), protocol=protocol), "recursive")


def test_a_container_changed_after_it_was_placed_is_refused():
    # [a, a'] where a is re-fetched from the memo and appended to after being placed in the outer list
    data = P2 + EMPTY_LIST + EMPTY_LIST + b"q\x00" + APPEND + b"h\x00" + num(1) + APPEND + b"0" + STOP
    refused(data, "(APPEND)", "changed after it was placed")


def test_nesting_deeper_than_the_cap_is_refused():
    deep = []
    for _ in range(40):
        deep = [deep]
    refused(pickle.dumps(deep, protocol=2), "nested deeper than 32")
    assert loads(pickle.dumps(deep, protocol=2), limits=PickleLimits(max_depth=64)) == deep
    tuples = ()
    for _ in range(40):
        tuples = (tuples,)
    refused(pickle.dumps(tuples, protocol=2), "nested deeper than 32")


def test_a_huge_declared_string_with_a_short_file_is_refused_in_bounded_memory():
    data = P2 + b"\x8d" + struct.pack("<Q", 1 << 40) + b"short" + STOP  # BINUNICODE8 claiming 1 TiB
    _refused_isolated(data, "(BINUNICODE8)", "over the limit")
    small = P2 + text("x" * 100) + STOP
    refused(small, "(BINUNICODE)", "100 bytes is over the limit of 10", limits=PickleLimits(max_string_bytes=10))
    refused(P2 + b"\x8d" + struct.pack("<Q", 50) + b"short" + STOP, "only 6 remain (truncated")


def test_memo_and_total_byte_caps():
    refused(P2 + NONE + b"r" + struct.pack("<I", 2**31) + STOP, "(LONG_BINPUT)", "memo index 2147483648")
    refused(P2 + b"h\x05" + STOP, "(BINGET)")
    two = P2 + MARK + text("a" * 60) + text("b" * 60) + b"l" + STOP
    assert loads(two) == ["a" * 60, "b" * 60]
    refused(two, "bytes of strings and arrays", limits=PickleLimits(max_total_bytes=100))


@pytest.mark.skipif(not PKL.exists(), reason="the real nuScenes sample is not beside the repository")
def test_truncated_and_empty_files_are_refused(tmp_path):
    data = PKL.read_bytes()
    for cut in (1, 2, len(data) // 3, len(data) - 1):
        refused(data[:cut], "truncated")
    empty = tmp_path / "empty.pkl"
    empty.write_bytes(b"")
    with pytest.raises(UnsafePickleError, match="empty.pkl: empty file"):
        load(empty)


@pytest.mark.parametrize("data, phrase", [
    (P2 + glob("builtins", "dict") + b")" + REDUCE + STOP, "refusing to unpickle builtins.dict"),
    (P2 + EMPTY_DICT + EMPTY_DICT + BUILD + STOP, "BUILD on a dict"),
    (P2 + b"\xff" + STOP, "unknown opcode 0xff"),
    (P2 + MARK + b"i" + b"os\nsystem\n" + STOP, "(INST): opcode not allowed"),
    (P2 + b"P" + b"id\n" + STOP, "(PERSID): opcode not allowed"),
    (P2 + b"\x82\x01" + STOP, "(EXT1): opcode not allowed"),
    (P2 + b"\x97" + STOP, "(NEXT_BUFFER): opcode not allowed"),
    (P2 + glob("numpy", "ndarray") + STOP, "the result is a numpy global"),
    (P2 + EMPTY_LIST + glob("numpy", "ndarray") + APPEND + STOP, "numpy global or dtype used as a value"),
    (P2 + EMPTY_DICT + EMPTY_LIST + num(1) + b"s" + STOP, "dict key or set member of type list"),
    (P2 + EMPTY_DICT + b"G" + struct.pack(">d", 1.5) + num(1) + b"s" + STOP, "dict key or set member of type float"),
    (P2 + b"\x80\x06" + STOP, "protocol 6"),
    (P2 + NONE + NONE + STOP, "STOP with 2 values"),
])
def test_other_refusals_name_what_was_refused(data, phrase):
    refused(data, phrase)
