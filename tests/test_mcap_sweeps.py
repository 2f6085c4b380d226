"""MCAP recordings with `--sweeps` (issue 32, item 10): every camera frame between a recording's keyframes reaches
the frame store, the same frames, poses and pixels as the tables' ingest of the scene the recording was made from;
a frame that cannot be used costs that frame only."""

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer

from sqs.data import foxglove as fg
from sqs.data import mcap_reader, nuscenes
from sqs.data.frame_store import FRAMES_DIR, FrameStore
from sqs.data.ingest import SWEEP_SKIPPED, ingest
from sqs.data.mcap_convert import convert_dataset
from sqs.data.synthetic.scene import SWEEPS_PER_INTERVAL

IMAGE = (72, 128)  # synthetic cameras (H, W)
SHARD = (48, 128)  # a crop only: the source JPEG bytes are kept
KEYFRAMES = 3


@pytest.fixture(scope="module")
def sweeps_root(tmp_path_factory):
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("sweeps")
    write_dataset(root, scenes=1, samples_per_scene=KEYFRAMES, seed=5, image_size=IMAGE, sweeps=True)
    return root


@pytest.fixture(scope="module")
def recording_dir(sweeps_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("mcap")
    summary = convert_dataset(sweeps_root, out, sweeps=True)
    (counts,) = summary["messages"].values()
    # every camera's frames: a keyframe each, and the sweeps between them
    assert counts[fg.image_topic("CAM_FRONT")] == KEYFRAMES + (KEYFRAMES - 1) * SWEEPS_PER_INTERVAL
    return out


def test_the_converter_writes_camera_sweeps_only_when_asked(sweeps_root, tmp_path):
    (counts,) = convert_dataset(sweeps_root, tmp_path)["messages"].values()
    assert counts[fg.image_topic("CAM_FRONT")] == KEYFRAMES


def test_a_recordings_sweeps_are_the_tables_sweeps(sweeps_root, recording_dir, tmp_path):
    tables = list(nuscenes.read_samples(sweeps_root, "v1.0-mini", sweeps=True))
    read = list(mcap_reader.read_samples(recording_dir, tmp_path / "cache", sweeps=True))
    assert [type(s).__name__ for s in read] == ["Sample"] * KEYFRAMES
    assert [len(s.sweeps) for s in read] == [len(s.sweeps) for s in tables] == \
        [0] + [6 * SWEEPS_PER_INTERVAL] * (KEYFRAMES - 1)
    for a, b in zip(tables, read):
        assert b.token == a.token and not b.notes
        # each keyframe's own images, though a 12 Hz camera's next frame may be nearer its LiDAR in time
        assert [(c.channel, c.timestamp) for c in b.cameras] == [(c.channel, c.timestamp) for c in a.cameras]
        for ca, cb in zip(a.sweeps, b.sweeps):  # nearest first, camera by camera, as the prev chain walks
            assert (cb.channel, cb.timestamp, cb.width, cb.height) == (ca.channel, ca.timestamp, ca.width, ca.height)
            np.testing.assert_allclose(cb.cam2lidar, ca.cam2lidar, atol=1e-9, err_msg=f"{a.token} {ca.path}")
            np.testing.assert_allclose(cb.intrinsics, ca.intrinsics, atol=1e-12)
            assert Path(cb.path).read_bytes() == Path(ca.path).read_bytes()
        assert {c.path for c in b.sweeps}.isdisjoint(c.path for c in b.cameras)
    # without `sweeps`, the same recording gives keyframes only, as before
    assert all(not s.sweeps for s in mcap_reader.read_samples(recording_dir, tmp_path / "cache2"))


def test_mcap_ingest_with_sweeps_stores_every_camera_frame_as_the_tables_ingest_does(ray_session, sweeps_root,
                                                                                     recording_dir, tmp_path):
    ingest(sweeps_root, "nuscenes", tmp_path / "tables", image_size=SHARD, sweeps=True, progress=False)
    summary = ingest(recording_dir, "mcap", tmp_path / "mcap", image_size=SHARD, sweeps=True, progress=False)
    assert summary.samples == KEYFRAMES and summary.quarantined == 0
    (a,) = sorted((tmp_path / "tables" / FRAMES_DIR).glob("*.zarr"))
    (b,) = sorted((tmp_path / "mcap" / FRAMES_DIR).glob("*.zarr"))
    ta, tb = FrameStore(a), FrameStore(b)
    assert len(tb) == len(ta) == KEYFRAMES + (KEYFRAMES - 1) * SWEEPS_PER_INTERVAL and tb.cameras == ta.cameras
    assert tb.present.all() and np.array_equal(tb.timestamps, ta.timestamps)
    assert np.array_equal(tb.group["is_key_frame"][...], ta.group["is_key_frame"][...])
    np.testing.assert_allclose(tb.cam2global, ta.cam2global, atol=1e-9)
    np.testing.assert_allclose(tb.intrinsics, ta.intrinsics, atol=1e-12)
    for row in range(len(ta)):
        rows = np.full(len(ta.cameras), row)
        assert np.array_equal(tb.images(rows), ta.images(rows)), row
    # the shards point at the same rows
    rows_a = pq.read_table(tmp_path / "tables" / "samples.parquet").to_pylist()
    rows_b = pq.read_table(tmp_path / "mcap" / "samples.parquet").to_pylist()
    assert [r["token"] for r in rows_b] == [r["token"] for r in rows_a]
    assert not (tmp_path / "mcap" / "mcap_cache").exists()  # the extracted frames are gone once stored


def _rewrite(src: Path, dst: Path, change) -> None:
    """`src` message by message into `dst`, each image message passed through `change(channel topic, msg)`."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    classes = {c.DESCRIPTOR.full_name: c for c in (CameraCalibration, CompressedImage, FrameTransform, PointCloud,
                                                    SceneUpdate)}
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        writer = Writer(g)
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            msg = classes[schema.name].FromString(decoded.SerializeToString())
            if schema.name == "foxglove.CompressedImage":
                change(channel.topic, msg)
            writer.write_message(channel.topic, msg, message.log_time, message.publish_time)
        writer.finish()


def test_a_sweep_that_cannot_be_used_costs_that_frame_only(ray_session, sweeps_root, recording_dir, tmp_path):
    tables = list(nuscenes.read_samples(sweeps_root, "v1.0-mini", sweeps=True))
    victim = next(c for c in tables[1].sweeps if c.channel == "CAM_BACK")

    def change(topic, msg):
        if topic == fg.image_topic("CAM_BACK") and msg.timestamp.ToNanoseconds() == victim.timestamp * 1000:
            msg.format = "png"

    (path,) = sorted(recording_dir.glob("*.mcap"))
    (tmp_path / "src").mkdir()
    _rewrite(path, tmp_path / "src" / path.name, change)
    read = list(mcap_reader.read_samples(tmp_path / "src", tmp_path / "cache", sweeps=True))
    assert [type(s).__name__ for s in read] == ["Sample"] * KEYFRAMES
    assert len(read[1].sweeps) == len(tables[1].sweeps) - 1
    (note,) = read[1].notes
    assert (note.sample, note.file, note.field) == (tables[1].token, str(tmp_path / "src" / path.name),
                                                    "CAM_BACK.sweep")
    assert note.reason == f"frame at {victim.timestamp} us: image format 'png', expected jpeg"

    summary = ingest(tmp_path / "src", "mcap", tmp_path / "out", image_size=SHARD, sweeps=True, progress=False)
    assert summary.samples == KEYFRAMES
    (record,) = summary.quarantine
    assert (record["sample"], record["field"], record["action"]) == (tables[1].token, "CAM_BACK.sweep",
                                                                     SWEEP_SKIPPED)
    (store,) = sorted((tmp_path / "out" / FRAMES_DIR).glob("*.zarr"))
    frames = FrameStore(store)
    back = frames.cameras.index("CAM_BACK")
    assert victim.timestamp not in frames.timestamps[:, back]  # the frame is not stored; the others are
    assert frames.present[:, [i for i in range(len(frames.cameras)) if i != back]].all()


def test_convert_mcap_takes_sweeps_on_the_command_line(sweeps_root, tmp_path, capsys):
    from sqs.cli import main

    assert main(["convert-mcap", "--source", str(sweeps_root), "--out", str(tmp_path), "--sweeps"]) == 0
    (path,) = sorted(tmp_path.glob("*.mcap"))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    counts = {topics[i]: n for i, n in summary.statistics.channel_message_counts.items()}
    assert counts[fg.image_topic("CAM_BACK")] == KEYFRAMES + (KEYFRAMES - 1) * SWEEPS_PER_INTERVAL
