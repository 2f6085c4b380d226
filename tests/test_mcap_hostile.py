"""Hostile MCAP recordings: a chunk bomb, a chunk that lies about its size, a truncated message, a sweep with a wrong
point step. Each costs what it damaged, never the process, the memory or the other samples."""

import json
import shutil
import struct
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.reader import make_reader
from mcap.writer import Writer

from sqs.data import foxglove as fg
from sqs.data import mcap_reader
from sqs.data.ingest import ingest
from sqs.data.mcap_convert import convert_dataset
from sqs.data.mcap_records import Limits, decompress
from sqs.data.sample import BadInput, Sample

IMAGE = (36, 64)  # synthetic camera images (H, W)
SHARD = (32, 64)
KEYFRAMES = 3
BOMB = 2 ** 40  # the decompressed size the bomb chunk declares


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Two scenes as MCAP in small chunks (a keyframe spans several), and their keyframe tokens in time order."""
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("synthetic")
    write_dataset(root, scenes=2, samples_per_scene=KEYFRAMES, seed=7, image_size=IMAGE)
    out = tmp_path_factory.mktemp("mcap")
    convert_dataset(root, out, chunk_size=4096)
    files = sorted(out.glob("*.mcap"))
    tokens = {}
    for path in files:
        with open(path, "rb") as f:
            declared = {m.name: m.metadata for m in make_reader(f).iter_metadata()}[fg.KEYFRAMES]
        tokens[path.name] = [declared[k] for k in sorted(declared, key=int)]
    return out, files, tokens


def _chunks(path: Path):
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {i: c.topic for i, c in summary.channels.items()}
    return [(c, {topics[i] for i in c.message_index_offsets}) for c in summary.chunk_indexes]


def _patch_chunk_size(path: Path, offset: int, size: int) -> None:
    """Overwrite the `uncompressed_size` a chunk declares, and the data section CRC that covers it."""
    data = bytearray(path.read_bytes())
    assert data[offset] == 0x06  # a chunk record
    data[offset + 25:offset + 33] = struct.pack("<Q", size)  # opcode, length, start, end, then the size
    data_end = _footer(data) - 13  # the DataEnd record: opcode, length, crc
    assert data[data_end] == 0x0F
    data[data_end + 9:data_end + 13] = struct.pack("<I", zlib.crc32(bytes(data[:data_end])))
    path.write_bytes(bytes(data))


def _footer(data: bytearray) -> int:
    """The summary start the footer gives (where the DataEnd record ends)."""
    return struct.unpack("<Q", data[-8 - 20:-8 - 12])[0]


def _lidar_chunk(path: Path, keyframe: int):
    """The chunk holding the LiDAR message of the `keyframe`-th keyframe."""
    return [c for c, topics in _chunks(path) if fg.LIDAR_TOPIC in topics][keyframe]


def _rewrite(src: Path, dst: Path, edit) -> None:
    """Copy a recording message by message (small chunks), passing each payload through edit(topic, log time,
    index among that topic's messages, bytes)."""
    counts = {}
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        writer = Writer(g, chunk_size=4096)
        writer.start()
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], channel.metadata)
            n = counts.setdefault(channel.topic, 0)
            counts[channel.topic] += 1
            writer.add_message(channels[channel.id], message.log_time, edit(channel.topic, n, message.data),
                               message.publish_time, message.sequence)
        writer.finish()


def _damaged_folder(recordings, tmp_path) -> tuple[Path, dict[str, str]]:
    """Scene 1 with a truncated CAM_FRONT message in keyframe 0 and a sweep of the wrong point step in keyframe 1;
    scene 2 with a 2^40-byte chunk bomb where keyframe 1's sweep was. {token: field of its quarantine record}."""
    out, (first, second), tokens = recordings
    folder = tmp_path / "hostile"
    folder.mkdir()
    shutil.copy(out / "splits.json", folder)

    def edit(topic, n, data):
        if topic == fg.image_topic("CAM_FRONT") and n == 0:
            return data[:len(data) // 2]
        if topic == fg.LIDAR_TOPIC and n == 1:
            cloud = PointCloud.FromString(data)
            cloud.point_stride = 10  # divides the data, but fields at offsets 0..16 of 4 bytes need 20
            return cloud.SerializeToString()
        return data

    _rewrite(first, folder / first.name, edit)
    shutil.copy(second, folder / second.name)
    _patch_chunk_size(folder / second.name, _lidar_chunk(second, 1).chunk_start_offset, BOMB)
    a, b = tokens[first.name], tokens[second.name]
    return folder, {a[0]: "mcap.message", a[1]: "LIDAR_TOP.points", b[1]: "mcap.keyframe"}


def test_hostile_recordings_cost_only_what_they_damaged(ray_session, recordings, tmp_path):
    out_dir, (first, second), tokens = recordings
    folder, expected = _damaged_folder(recordings, tmp_path)
    out = tmp_path / "out"
    summary = ingest(folder, "mcap", out, image_size=SHARD, shard_size=2, progress=False)
    landed = {r["token"] for r in pq.read_table(out / "samples.parquet").to_pylist()}
    assert landed == {tokens[first.name][2], tokens[second.name][0], tokens[second.name][2]}
    quarantine = pq.read_table(out / "quarantine.parquet").to_pylist()
    by_sample = {q["sample"]: q for q in quarantine if q["sample"]}
    assert {t: q["field"] for t, q in by_sample.items()} == expected
    a, b = tokens[first.name], tokens[second.name]
    assert "/cam_front/image_rect_compressed message at log time" in by_sample[a[0]]["reason"]
    assert "does not decode: DecodeError" in by_sample[a[0]]["reason"]
    assert "20 bytes, cannot override to smaller itemsize of 10" in by_sample[a[1]]["reason"]
    chunk = _lidar_chunk(second, 1)
    assert f"in the chunk at byte {chunk.chunk_start_offset}" in by_sample[b[1]]["reason"]
    (lost,) = [q for q in quarantine if not q["sample"]]
    assert (lost["file"], lost["field"]) == (str(folder / second.name), f"mcap.chunk@{chunk.chunk_start_offset}")
    reason = lost["reason"]
    assert f"it declares {BOMB} bytes decompressed, over the {Limits().chunk_bytes}-byte cap" in reason
    t = chunk.message_start_time / 1e9
    assert f"logged {t:.6f} to {t:.6f} s" in reason and "/lidar_top 1" in reason and b[1] in reason
    assert (summary.samples, summary.quarantined) == (3, 4)


BOMB_SCRIPT = textwrap.dedent("""
    import io, json, resource, sys
    import zstandard
    from sqs.data import mcap_reader
    from sqs.data.mcap_records import decompress

    size = int(open("/proc/self/status").read().split("VmSize:")[1].split()[0]) * 1024
    resource.setrlimit(resource.RLIMIT_AS, (size + 768 * 2**20, resource.RLIM_INFINITY))
    # zstd frames that really hold 1 GiB (with and without their header saying so) in chunks declaring 1000 bytes
    real_bomb = []
    for header_size in (2**30, -1):
        buf = io.BytesIO()
        w = zstandard.ZstdCompressor().stream_writer(buf, size=header_size, closefd=False)
        for _ in range(1024):
            w.write(bytes(2**20))
        w.flush(zstandard.FLUSH_FRAME)
        assert zstandard.frame_content_size(buf.getvalue()) == header_size
        real_bomb.append(decompress("zstd", buf.getvalue(), 1000))
    items = list(mcap_reader.read_samples(sys.argv[1], sys.argv[2]))
    print(json.dumps({"real_bomb": real_bomb == [None, None],
                      "samples": [s.token for s in items if hasattr(s, "cameras")],
                      "bad": [[b.sample, b.field, b.reason] for b in items if not hasattr(b, "cameras")]}))
""")


def test_a_chunk_bomb_is_not_allocated_under_a_memory_limit(recordings, tmp_path):
    out, (_, second), tokens = recordings
    bomb = tmp_path / second.name
    shutil.copy(second, bomb)
    chunk = _lidar_chunk(second, 1)
    _patch_chunk_size(bomb, chunk.chunk_start_offset, BOMB)
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", BOMB_SCRIPT, str(bomb), str(tmp_path / "cache")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]  # not killed by a signal, no MemoryError
    assert time.perf_counter() - started < 60
    result = json.loads(done.stdout)
    assert result["real_bomb"]  # decompressing stopped one byte past the declared size
    b = tokens[second.name]
    assert result["samples"] == [b[0], b[2]]
    fields = {field: (sample, reason) for sample, field, reason in result["bad"]}
    assert set(fields) == {f"mcap.chunk@{chunk.chunk_start_offset}", "mcap.keyframe"}
    assert fields["mcap.keyframe"][0] == b[1]
    assert f"declares {BOMB} bytes" in fields[f"mcap.chunk@{chunk.chunk_start_offset}"][1]


def test_a_chunk_that_decompresses_to_more_than_it_declares_is_skipped(recordings, tmp_path):
    out, (first, _), tokens = recordings
    path = tmp_path / first.name
    shutil.copy(first, path)
    chunk, _ = [(c, t) for c, t in _chunks(first) if fg.ANNOTATIONS_TOPIC in t][2]  # keyframe 2's boxes
    _patch_chunk_size(path, chunk.chunk_start_offset, chunk.uncompressed_size - 1)
    items = list(mcap_reader.read_samples(path, tmp_path / "cache"))
    a = tokens[first.name]
    assert [s.token for s in items if isinstance(s, Sample)] == a[:2]
    bad = {b.field: b for b in items if isinstance(b, BadInput)}
    assert set(bad) == {f"mcap.chunk@{chunk.chunk_start_offset}", "mcap.keyframe"}
    assert (f"it decompresses to more than the {chunk.uncompressed_size - 1} bytes it declares"
            in bad[f"mcap.chunk@{chunk.chunk_start_offset}"].reason)
    assert "/markers/annotations 1" in bad[f"mcap.chunk@{chunk.chunk_start_offset}"].reason
    assert bad["mcap.keyframe"].sample == a[2]


def test_messages_over_the_cap_are_skipped_and_name_their_keyframes(recordings, tmp_path):
    out, (first, _), tokens = recordings
    items = list(mcap_reader.read_samples(first, tmp_path / "cache", limits=Limits(message_bytes=200_000)))
    bad = [b for b in items if isinstance(b, BadInput)]
    assert {b.sample for b in bad} == set(tokens[first.name])  # every sweep (~0.6 MB here) is over this cap
    assert all(b.field == "mcap.keyframe" and "/lidar_top message" in b.reason and "is 6" in b.reason
               and "over the 200000-byte cap; not read" in b.reason for b in bad), bad


def test_decompress_checks_the_declared_size_both_ways():
    import lz4.frame
    import zstandard

    data = bytes(range(256)) * 40
    for name, packed in [("zstd", zstandard.ZstdCompressor().compress(data)), ("lz4", lz4.frame.compress(data)),
                         ("", data)]:
        assert decompress(name, packed, len(data)) == data
        assert decompress(name, packed, len(data) - 1) is None
        with pytest.raises(ValueError, match="decompresses to"):
            decompress(name, packed, len(data) + 1)
    for damaged in (b"\x28\xb5\x2f\xfd" + bytes(20), zstandard.ZstdCompressor().compress(data)[:100]):
        with pytest.raises(ValueError):  # a broken frame is damage (the recording ends there), not a skipped chunk
            decompress("zstd", damaged, len(data))


def test_records_over_the_record_cap_are_stepped_over_and_the_rest_is_read(tmp_path):
    from mcap.records import Message, Metadata

    from sqs.data.mcap_records import Skipped, read_records

    path = tmp_path / "flat.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, use_chunking=False)
        writer.start()
        schema = writer.register_schema("raw", "", b"")
        channel = writer.register_channel("/big", "", schema)
        writer.add_metadata("huge", {"k": "v" * (3 << 20)})
        writer.add_message(channel, 5_000, bytes(3 << 20), 5_000)
        writer.add_message(channel, 6_000, b"small", 6_000)
        writer.finish()
    with open(path, "rb") as f:
        records = [r for r in read_records(f, Limits(chunk_bytes=1 << 20)) if isinstance(r, (Skipped, Message,
                                                                                            Metadata))]
    meta, big, small = records
    assert (meta.what, big.what) == ("metadata", "message")
    assert (big.channel_id, big.start_ns, big.size) == (channel, 5_000, 3 << 20)
    assert isinstance(small, Message) and small.data == b"small" and small.log_time == 6_000
