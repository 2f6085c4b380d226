"""The records of an MCAP recording, read with size caps: a damaged or hostile file cannot make the reader allocate
what it declares.

    read_records(f, limits=Limits()) -> iterator of Schema | Channel | Message | Metadata | MessageIndex | Skipped

The `mcap` package's `StreamReader` trusts the file's sizes: it reads a chunk's `data_length` bytes and decompresses
it to the chunk's `uncompressed_size` as declared (mcap/stream_reader.py `get_chunk_data_stream`, mcap/records.py
`Chunk.read`), and a string inside a record is read at whatever length the file gives. Here every record body is read
whole only when it is within `Limits.record_bytes()` and then parsed from memory (a bad length inside it can read
no further than its record); a chunk is decompressed only when it declares at most `Limits.chunk_bytes`, and into at
most one byte more than it declares; a message is kept only within `Limits.message_bytes`. What is over a cap is
stepped over without being held (still read, so the data section's CRC is still checked) and reported as a
`Skipped` record, so the rest of the recording is read.

The data section is read up to its DataEnd record; the summary after it repeats what the data section holds. A
framing error (an unexpected end of file, a chunk whose data does not decompress or fails its CRC, a record that
overruns its length) raises: the caller ends the recording there.
"""

from __future__ import annotations

import io
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import Channel, DataEnd, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError, read_magic

MiB = 1 << 20
MESSAGE_HEADER = 22  # channel id (2), sequence (4), log time (8), publish time (8)
_PARSED = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata,
           Opcode.MESSAGE_INDEX: MessageIndex, Opcode.DATA_END: DataEnd}


@dataclass(frozen=True)
class Limits:
    """Size caps, in bytes.

    nuScenes recordings in foxglove's layout hold 1600x900 JPEG images of 0.2-0.5 MB and LiDAR sweeps of about
    0.7 MB, in chunks of a few MB (the mcap writer's default chunk is 1 MiB of messages, closed after the message
    that crosses it). The defaults leave two orders of magnitude of room (a 64 MiB message is an uncompressed
    4K RGB frame several times over) while bounding what one hostile chunk can make a worker allocate.
    """

    chunk_bytes: int = 256 * MiB  # a chunk's decompressed records
    message_bytes: int = 64 * MiB  # one message's payload

    def record_bytes(self) -> int:
        """The largest record body read whole: a full chunk that did not compress (zstd's bound adds 1/128)."""
        return self.chunk_bytes + self.chunk_bytes // 128 + MiB


@dataclass
class Skipped:
    """A chunk or a message that was not read because of a cap, and what it held as far as the file says.

    `offset` is the record's byte offset in the file (for a message inside a chunk, the chunk's); `start_ns` and
    `end_ns` the log times it covers (a chunk's declared message range; a message's log time twice); `size` the
    bytes it declares (decompressed, for a chunk); `messages` channel id -> count, from a chunk's message indexes.
    """

    what: str  # "chunk", "message", or the name of another record over `Limits.record_bytes()`
    offset: int
    size: int
    limit: int
    start_ns: int = 0
    end_ns: int = 0
    channel_id: int = -1
    messages: dict[int, int] | None = None
    note: str = ""  # why, when not simply its declared size


def read_records(f: BinaryIO, limits: Limits = Limits()) -> Iterator:
    """The data section's records in file order, chunks opened into their records (see the module docstring)."""
    stream = ReadDataStream(f, calculate_crc=True)
    read_magic(stream)
    while True:
        crc_before = stream.checksum()
        offset = stream.count
        opcode, length = stream.read1(), stream.read8()
        if length > limits.record_bytes():
            yield from _step_over(stream, opcode, offset, length, limits)
            continue
        body = stream.read(length) if length else b""
        if len(body) != length:
            raise EndOfFile()
        if opcode == Opcode.CHUNK:
            yield from _chunk(body, offset, limits)
        elif opcode == Opcode.MESSAGE:
            yield _message(body, offset, limits)
        elif opcode in _PARSED:
            record = _PARSED[opcode].read(ReadDataStream(io.BytesIO(body)))
            if isinstance(record, DataEnd):
                if record.data_section_crc not in (0, crc_before):
                    raise CRCValidationError(expected=record.data_section_crc, actual=crc_before, record=record)
                return
            yield record
        # any other record (header, attachment, an unknown opcode) holds nothing a keyframe uses


def _step_over(stream: ReadDataStream, opcode: int, offset: int, length: int, limits: Limits) -> Iterator[Skipped]:
    """Read past a record too large to hold, keeping only its head (a chunk's or a message's fixed fields)."""
    head = stream.read(min(length, 36 if opcode == Opcode.CHUNK else MESSAGE_HEADER))
    left = length - len(head)
    while left:
        left -= len(stream.read(min(left, MiB)))
    if opcode == Opcode.CHUNK and len(head) == 36:
        start, end, size = (int.from_bytes(head[i:i + 8], "little") for i in (0, 8, 16))
        yield Skipped("chunk", offset, size, limits.chunk_bytes, start, end, messages={},
                      note=f"its record is {length} bytes, over the {limits.record_bytes()} a chunk may take")
    elif opcode == Opcode.MESSAGE and len(head) == MESSAGE_HEADER:
        yield _skipped_message(head, offset, length - MESSAGE_HEADER, limits)
    elif opcode in _PARSED:  # a schema, channel or metadata record that large is not one a reader can trust
        yield Skipped(Opcode(opcode).name.lower(), offset, length, limits.record_bytes())


def _message(body: bytes, offset: int, limits: Limits) -> Message | Skipped:
    if len(body) < MESSAGE_HEADER:
        raise ValueError(f"message record at byte {offset} has {len(body)} bytes, fewer than its header")
    if len(body) - MESSAGE_HEADER > limits.message_bytes:
        return _skipped_message(body, offset, len(body) - MESSAGE_HEADER, limits)
    return Message.read(ReadDataStream(io.BytesIO(body)), len(body))


def _skipped_message(head: bytes, offset: int, size: int, limits: Limits) -> Skipped:
    log_ns = int.from_bytes(head[6:14], "little")
    return Skipped("message", offset, size, limits.message_bytes, log_ns, log_ns,
                   channel_id=int.from_bytes(head[0:2], "little"))


def _chunk(body: bytes, offset: int, limits: Limits) -> Iterator:
    """A chunk's records, or one `Skipped` when it declares more than the cap."""
    head = ReadDataStream(io.BytesIO(body))
    start, end, size, crc = head.read8(), head.read8(), head.read8(), head.read4()
    compression = head.read_prefixed_string()
    data_length = head.read8()
    if data_length > len(body) - head.count:
        raise ValueError(f"chunk at byte {offset} declares {data_length} bytes of data in a "
                         f"{len(body) - head.count}-byte remainder")
    if size > limits.chunk_bytes:
        yield Skipped("chunk", offset, size, limits.chunk_bytes, start, end, messages={})
        return
    data = decompress(compression, memoryview(body)[head.count:head.count + data_length], size)
    if data is None:
        yield Skipped("chunk", offset, size, limits.chunk_bytes, start, end, messages={},
                      note=f"it decompresses to more than the {size} bytes it declares")
        return
    if crc and zlib.crc32(data) != crc:
        raise ValueError(f"chunk at byte {offset}: CRC {zlib.crc32(data):#x} of its records, declared {crc:#x}")
    yield from _chunk_records(data, offset, limits)


def _chunk_records(data: bytes, offset: int, limits: Limits) -> Iterator:
    """Schema, Channel and Message records of one decompressed chunk (`offset`: the chunk's, for messages)."""
    view, at = memoryview(data), 0
    while at < len(data):
        if at + 9 > len(data):
            raise ValueError(f"chunk at byte {offset}: a record header is cut by the chunk's end")
        opcode, length = data[at], int.from_bytes(view[at + 1:at + 9], "little")
        body = view[at + 9:at + 9 + length]
        if len(body) != length:
            raise ValueError(f"chunk at byte {offset}: a record of {length} bytes overruns the chunk")
        at += 9 + length
        if opcode == Opcode.MESSAGE:
            yield _message(bytes(body), offset, limits)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            yield _PARSED[opcode].read(ReadDataStream(io.BytesIO(body)))


def decompress(compression: str, data, size: int) -> bytes | None:
    """A chunk's `data` decompressed: exactly `size` bytes, None when it would give more (the output is cut one byte
    past `size`, so a chunk that lies about its size costs no more memory than an honest one of that size); a
    ValueError when it gives fewer or is not `compression`'s format."""
    if compression == "":
        out = bytes(data)
    elif compression == "zstd":
        import zstandard

        try:
            declared = zstandard.frame_content_size(data)
            if declared == size:  # the frame's own header agrees: one allocation of `size`, zstd checks the rest
                out = zstandard.ZstdDecompressor().decompress(data)
            elif declared > size:  # the header admits more than the chunk declares (-1: unknown, stream it)
                return None
            else:
                reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=False)
                out = _read_up_to(reader, size + 1)
        except zstandard.ZstdError as e:
            raise ValueError(f"zstd: {e}") from None
    elif compression == "lz4":
        import lz4.frame

        try:
            out = lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=size + 1)
        except RuntimeError as e:  # lz4 reports corrupt frames as RuntimeError
            raise ValueError(f"lz4: {e}") from None
    else:
        raise UnsupportedCompressionError(compression)
    if len(out) > size:
        return None
    if len(out) < size:
        raise ValueError(f"chunk decompresses to {len(out)} bytes, it declares {size}")
    return out


def _read_up_to(reader, n: int) -> bytes:
    parts, got = [], 0
    while got < n:
        part = reader.read(min(n - got, 16 * MiB))
        if not part:
            break
        parts.append(part)
        got += len(part)
    return b"".join(parts)
