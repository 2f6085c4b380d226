"""Damaged JPEGs and LiDAR sweeps are refused with their reason, in bounded memory, and ingest quarantines exactly
their samples while every other sample lands.

The damaged files are built here from the real keyframe's JPEGs in ../shared/data/nuscenes-sample (and from small
cv2-encoded images where real data is not needed); nothing binary is committed.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from sqs.data.images import MAX_SIDE, decode_jpeg, jpeg_size
from sqs.data.lidar import load_sweep

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-sample"
REAL_JPEGS = sorted(SAMPLE_DIR.glob("*.jpg"))
EOI = b"\xff\xd9"
needs_real = pytest.mark.skipif(not REAL_JPEGS, reason="the real nuScenes sample is not beside the repository")


def _segment(data: bytes, marker: int) -> int:
    """Offset of the first marker segment `marker` (0xC0 = baseline frame header, 0xDA = start of scan)."""
    i = 2
    while data[i + 1] != marker:
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return i


def cut_to_a_third(data: bytes) -> bytes:
    return data[:len(data) // 3] + EOI


def zero_2kb_of_scan(data: bytes) -> bytes:
    """2048 zero bytes in the middle of the entropy-coded data (it starts after the start-of-scan segment)."""
    sos = _segment(data, 0xDA)
    start = sos + 2 + int.from_bytes(data[sos + 2:sos + 4], "big")
    middle = (start + len(data)) // 2
    out = bytearray(data)
    out[middle - 1024:middle + 1024] = bytes(2048)
    return bytes(out)


def frame_size(h: int, w: int):
    def patch(data: bytes) -> bytes:
        sof = _segment(data, 0xC0)
        out = bytearray(data)
        out[sof + 5:sof + 9] = h.to_bytes(2, "big") + w.to_bytes(2, "big")
        return bytes(out)
    return patch


def random_bytes(data: bytes) -> bytes:
    return np.random.default_rng(0).bytes(len(data))


def empty(data: bytes) -> bytes:
    return b""


def png_named_jpg(data: bytes) -> bytes:
    return cv2.imencode(".png", np.full((16, 16, 3), 128, np.uint8))[1].tobytes()


# kind -> (damage, the phrase the refusal must give, whether it applies to a real 1600x900 file)
DAMAGED = {
    "cut to a third, EOI put back": (cut_to_a_third, "premature end of data", True),
    "2 KB of scan data zeroed": (zero_2kb_of_scan, "premature end of data", True),
    "frame header 65000x65000": (frame_size(65000, 65000), "65000x65000; each side must be in 1..16384", False),
    "frame header 0x0": (frame_size(0, 0), "0x0; each side must be in 1..16384", False),
    "random bytes": (random_bytes, "no start-of-image marker", True),
    "empty file": (empty, "empty JPEG file", True),
    "PNG named .jpg": (png_named_jpg, "no start-of-image marker", True),
}


def _tiny_jpeg() -> bytes:
    """A 16x16 baseline JPEG."""
    return cv2.imencode(".jpg", np.random.default_rng(1).integers(0, 256, (16, 16, 3), dtype=np.uint8))[1].tobytes()


def _damaged(kind: str) -> bytes:
    damage, _, on_real = DAMAGED[kind]
    return damage(REAL_JPEGS[0].read_bytes() if on_real else _tiny_jpeg())


@needs_real
@pytest.mark.parametrize("kind", list(DAMAGED))
@pytest.mark.parametrize("min_scale", [1.0, 0.44, 0.22])  # full size; ingest's scales for 256x704 and 128x352
def test_each_damaged_kind_is_refused_with_its_reason(kind, min_scale):
    with pytest.raises(ValueError, match=DAMAGED[kind][1]):
        decode_jpeg(_damaged(kind), min_scale)


@needs_real
def test_the_damage_is_what_fooled_cv2():
    """Without strict decoding the cut and zeroed files decode (partly grey), so the cases above test something."""
    for kind in ("cut to a third, EOI put back", "2 KB of scan data zeroed"):
        image = cv2.imdecode(np.frombuffer(_damaged(kind), np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
        assert image is not None and image.shape == (450, 800, 3), kind


def test_header_limits_and_the_tables_size():
    good = _tiny_jpeg()
    assert jpeg_size(good) == (16, 16) and jpeg_size(good, expected=(16, 16)) == (16, 16)
    with pytest.raises(ValueError, match="image is 16x16, the tables say 32x16"):
        decode_jpeg(good, expected=(16, 32))
    assert jpeg_size(frame_size(MAX_SIDE, 1)(good)) == (MAX_SIDE, 1)  # the limit itself is allowed
    with pytest.raises(ValueError, match="says 16385x1;"):
        jpeg_size(frame_size(1, MAX_SIDE + 1)(good))
    # A header that claims a size its data does not have never reaches the decoder's buffer as a bigger image.
    with pytest.raises(ValueError, match="corrupt JPEG"):
        decode_jpeg(frame_size(64, 64)(good))


@needs_real
@pytest.mark.parametrize("min_scale, factor", [(1.0, 1), (0.44, 2), (0.22, 4), (0.1, 8)])
def test_a_good_file_decodes_as_cv2_did(min_scale, factor):
    """Same size as libjpeg's DCT scaling (ceil(full / factor)) and the same pixels as cv2.imdecode gave.

    Tolerance: at most 1 grey level anywhere and a mean under 0.01 (measured: identical, 0 and 0, with
    simplejpeg 1.9.0 and opencv-python-headless 5.1; both use libjpeg-turbo's accurate DCT and smooth upsampling).
    """
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}[factor]
    for path in REAL_JPEGS[:2]:
        data = path.read_bytes()
        image, h, w = decode_jpeg(data, min_scale)
        assert (h, w) == (900, 1600)
        assert image.shape == (math.ceil(900 / factor), math.ceil(1600 / factor), 3) and image.dtype == np.uint8
        before = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), flag), cv2.COLOR_BGR2RGB)
        diff = np.abs(image.astype(int) - before.astype(int))
        assert diff.max() <= 1 and diff.mean() < 0.01, (path.name, diff.max(), diff.mean())


_UNDER_A_MEMORY_LIMIT = """
import json, resource, sys
import numpy as np
from sqs.data.images import decode_jpeg

def vm_bytes():
    for line in open("/proc/self/status"):
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024

limit = vm_bytes() + (512 << 20)  # what the interpreter has mapped so far, plus 512 MiB
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
try:
    np.empty(65000 * 65000 * 3, np.uint8)
    control = "allocated"
except MemoryError:
    control = "MemoryError"
results = {"control": control}
for path in sys.argv[1:]:
    try:
        image, _, _ = decode_jpeg(open(path, "rb").read())
        results[path] = ["decoded", list(image.shape)]
    except Exception as e:
        results[path] = [type(e).__name__, str(e)]
print(json.dumps(results))
"""


@needs_real
def test_every_damaged_kind_is_refused_in_bounded_time_and_memory(tmp_path):
    """One subprocess under RLIMIT_AS (512 MiB above its imports): every kind is a ValueError, no signal, no hang."""
    files = {}
    for i, kind in enumerate(DAMAGED):
        files[kind] = tmp_path / f"{i}.jpg"
        files[kind].write_bytes(_damaged(kind))
    files["good"] = tmp_path / "good.jpg"
    files["good"].write_bytes(REAL_JPEGS[0].read_bytes())
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-c", _UNDER_A_MEMORY_LIMIT, *map(str, files.values())],
                         capture_output=True, text=True, timeout=120, env=env)
    assert run.returncode == 0, f"exit {run.returncode} (negative: killed by a signal)\n{run.stderr[-2000:]}"
    results = json.loads(run.stdout.strip().splitlines()[-1])
    assert results["control"] == "MemoryError"  # the limit would stop a decoder that allocated what a header claims
    assert results[str(files["good"])] == ["decoded", [900, 1600, 3]]
    for kind, (_, phrase, _) in DAMAGED.items():
        error, reason = results[str(files[kind])]
        assert error == "ValueError" and phrase in reason, (kind, error, reason)


# ---- LiDAR sweeps


def _sweep(tmp_path, name: str, points: np.ndarray) -> Path:
    path = tmp_path / f"{name}.pcd.bin"
    np.asarray(points, np.float32).tofile(path)
    return path


def test_bad_sweeps_are_refused_with_their_reason(tmp_path):
    good = np.random.default_rng(0).uniform(-50, 50, (100, 5)).astype(np.float32)
    path = _sweep(tmp_path, "good", good)
    assert np.array_equal(load_sweep(path), good)
    cases = {
        "empty LiDAR sweep": b"",
        "truncated LiDAR sweep: 1993 bytes": path.read_bytes()[:-7],
        "not a whole number": path.read_bytes() + b"\0\0",  # a tail of less than one float is not ignored
        r"no finite point \(all 100 have NaN or inf\)": np.full((100, 5), np.nan, np.float32).tobytes(),
        "3 points beyond 10000 m": np.where(np.arange(100)[:, None] < 3, 3e7, good).astype(np.float32).tobytes(),
        "not float32 points": np.random.default_rng(1).uniform(-50, 50, (100, 5)).tobytes(),  # float64 points
    }
    for phrase, raw in cases.items():
        bad = tmp_path / "bad.pcd.bin"
        bad.write_bytes(raw)
        with pytest.raises(ValueError, match=phrase):
            load_sweep(bad)
    with pytest.raises(ValueError, match="larger than 1000 bytes"):
        load_sweep(path, max_bytes=1000)


def test_some_non_finite_points_are_dropped_the_rest_kept(tmp_path):
    points = np.random.default_rng(0).uniform(-50, 50, (100, 5)).astype(np.float32)
    points[[3, 50], 0] = np.nan
    points[7, 4] = np.inf
    kept = load_sweep(_sweep(tmp_path, "some", points))
    assert kept.shape == (97, 5) and np.array_equal(kept, np.delete(points, [3, 7, 50], axis=0))


@needs_real
def test_the_real_sweep_is_accepted():
    (path,) = SAMPLE_DIR.glob("*.pcd.bin")
    points = load_sweep(path)
    assert points.shape == (34688, 5) and np.abs(points[:, :3]).max() < 200


# ---- ingest: each damaged file quarantines its sample, every other sample lands


def _keyframe_files(root: Path) -> list[tuple[str, dict[str, Path]]]:
    """(sample token, {channel: file}) of every keyframe of a nuScenes-layout dataset, by token."""
    table = lambda name: json.loads((root / "v1.0-mini" / f"{name}.json").read_text())  # noqa: E731
    channel_of_sensor = {s["token"]: s["channel"] for s in table("sensor")}
    channel = {c["token"]: channel_of_sensor[c["sensor_token"]] for c in table("calibrated_sensor")}
    files: dict[str, dict[str, Path]] = {}
    for sd in table("sample_data"):
        if sd["is_key_frame"]:
            files.setdefault(sd["sample_token"], {})[channel[sd["calibrated_sensor_token"]]] = root / sd["filename"]
    return sorted(files.items())


def test_ingest_quarantines_each_damaged_file_and_lands_the_rest(ray_session, tmp_path):
    from sqs.data.ingest import SKIPPED, ingest
    from sqs.data.synthetic import write_dataset

    root = tmp_path / "data"
    write_dataset(root, scenes=2, samples_per_scene=7, seed=5, image_size=(180, 320))
    samples = _keyframe_files(root)
    assert len(samples) == 14
    expected = {}  # token -> (file, field, phrase)
    for (token, files), kind in zip(samples, DAMAGED):
        channel = ["CAM_FRONT", "CAM_BACK_LEFT", "CAM_FRONT_RIGHT"][len(expected) % 3]
        path = files[channel]
        damage, phrase, _ = DAMAGED[kind]
        path.write_bytes(damage(path.read_bytes()))  # the sample's own 320x180 file, damaged
        expected[token] = (path, f"{channel}.image", phrase)
    sweep_cases = {
        "truncated LiDAR sweep": lambda raw: raw[:-7],
        "empty LiDAR sweep": lambda raw: b"",
        "no finite point": lambda raw: np.full(len(raw) // 4, np.nan, np.float32).tobytes(),
    }
    for (token, files), (phrase, damage) in zip(samples[len(DAMAGED):], sweep_cases.items()):
        path = files["LIDAR_TOP"]
        path.write_bytes(damage(path.read_bytes()))
        expected[token] = (path, "lidar_path", phrase)
    assert len(expected) == 10

    out = tmp_path / "out"
    summary = ingest(root, "nuscenes", out, image_size=(64, 176), shard_size=4, progress=False)
    quarantine = pq.read_table(out / "quarantine.parquet").to_pylist()
    assert len(quarantine) == len(expected) and summary.quarantined == len(expected)
    by_sample = {q["sample"]: q for q in quarantine}
    for token, (path, field, phrase) in expected.items():
        q = by_sample[token]
        assert Path(q["file"]).resolve() == path.resolve() and q["field"] == field, q
        assert phrase in q["reason"] and q["action"] == SKIPPED, q
    landed = [r["token"] for r in pq.read_table(out / "samples.parquet").to_pylist()]
    assert sorted(landed) == sorted(t for t, _ in samples if t not in expected) and summary.samples == 4
