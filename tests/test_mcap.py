"""MCAP: nuScenes layout -> recordings -> the same shards as the tables; damaged files; export for Foxglove."""

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer

from sqs.cli import main
from sqs.data import foxglove as fg
from sqs.data import mcap_reader, nuscenes
from sqs.data.geometry import transform
from sqs.data.ingest import MCAP_CACHE, ingest
from sqs.data.mcap_convert import convert_dataset
from sqs.data.mcap_export import ExportWriter
from sqs.data.shard import read_shard

IMAGE = (90, 160)  # synthetic camera images (H, W)
SHARD = (64, 176)  # shard images
KEYFRAMES = 3
CAMERAS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"]
SCHEMAS = {fg.TF_TOPIC: "foxglove.FrameTransform", fg.LIDAR_TOPIC: "foxglove.PointCloud",
           fg.ANNOTATIONS_TOPIC: "foxglove.SceneUpdate",
           **{fg.image_topic(c): "foxglove.CompressedImage" for c in CAMERAS},
           **{fg.calibration_topic(c): "foxglove.CameraCalibration" for c in CAMERAS}}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("synthetic")
    write_dataset(root, scenes=1, samples_per_scene=KEYFRAMES, seed=5, image_size=IMAGE)
    return root


@pytest.fixture(scope="module")
def recordings(synthetic, tmp_path_factory):
    """The synthetic scene as MCAP, in small chunks so that a cut file keeps whole keyframes before the cut."""
    out = tmp_path_factory.mktemp("mcap")
    convert_dataset(synthetic, out, chunk_size=128 * 1024)
    return out


def _ingest(source, fmt, out, root):
    return ingest(source, fmt, out, image_size=SHARD, shard_size=2, occupancy_root=root / "surroundocc" / "samples",
                  progress=False)


@pytest.fixture(scope="module")
def tables_ingest(ray_session, synthetic, tmp_path_factory):
    """The tables path's ingest, inside an ingest stage's folder layout (`<stage dir>/dataset/`)."""
    stage = tmp_path_factory.mktemp("stage")
    _ingest(synthetic, "nuscenes", stage / "dataset", synthetic)
    return stage


def _by_token(out: Path) -> dict:
    """token -> (arrays of its shard row, its samples.parquet row)."""
    rows = {}
    for r in pq.read_table(out / "samples.parquet").to_pylist():
        arrays, _ = read_shard(out / "shards" / r["shard"])
        rows[r["token"]] = ({k: v[r["row"]] for k, v in arrays.items()}, r)
    return rows


def _messages(path: Path) -> dict[str, list]:
    """topic -> decoded messages, read back with the mcap reader and the protobuf decoder."""
    by_topic = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append(msg)
    return by_topic


def test_converted_recording_has_the_converter_layout(synthetic, recordings, tmp_path, capsys):
    (path,) = sorted(recordings.glob("*.mcap"))
    assert path.name == "nuscenes-scene-0001.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    schemas = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id]
               for c in summary.channels}
    assert {t: s.name for t, s in schemas.items()} == SCHEMAS
    assert {s.encoding for s in schemas.values()} == {"protobuf"}
    assert {summary.channels[c].message_encoding for c in summary.channels} == {"protobuf"}
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    # /tf per keyframe: the ego pose at each of the 7 sensor times and the 7 calibrations
    assert counts == {t: KEYFRAMES * (14 if t == fg.TF_TOPIC else 1) for t in SCHEMAS}

    db = nuscenes.NuScenesTables(synthetic, "v1.0-mini")
    assert metadata[fg.SCENE_INFO]["name"] == "scene-0001"
    assert set(metadata[fg.SCENE_INFO]) == {"description", "name", "location", "vehicle", "date_captured"}
    lidar_times = {sd["timestamp"]: sd["sample_token"] for sd in db.tables["sample_data"].values()
                   if sd["filename"].startswith("samples/LIDAR_TOP")}
    assert metadata[fg.KEYFRAMES] == {str(t): token for t, token in lidar_times.items()}

    messages = _messages(path)
    cloud = messages[fg.LIDAR_TOPIC][0]
    assert [(f.name, f.offset) for f in cloud.fields] == [("x", 0), ("y", 4), ("z", 8), ("intensity", 12), ("ring", 16)]
    assert cloud.point_stride == 20 and cloud.frame_id == "lidar_top"
    info = messages[fg.calibration_topic("CAM_FRONT")][0]
    assert (info.width, info.height, len(info.K), len(info.P)) == (IMAGE[1], IMAGE[0], 9, 12)
    assert messages[fg.image_topic("CAM_BACK")][0].format == "jpeg"
    assert json.loads((recordings / "splits.json").read_text()) == {"train": ["scene-0001"]}

    # the command line writes the same recording
    assert main(["convert-mcap", "--source", str(synthetic), "--out", str(tmp_path / "cli")]) == 0
    assert "3 keyframes in 1 recordings" in capsys.readouterr().out
    assert {t: len(m) for t, m in _messages(tmp_path / "cli" / path.name).items()} == counts


def test_mcap_ingest_equals_the_tables_ingest(ray_session, synthetic, recordings, tables_ingest, tmp_path):
    out = tmp_path / "from_mcap"
    summary = _ingest(recordings, "mcap", out, synthetic)
    assert (summary.samples, summary.quarantined) == (KEYFRAMES, 0)
    assert not (out / MCAP_CACHE).exists()  # the extracted images and sweeps are gone once the shards are written
    tables, mcap = _by_token(tables_ingest / "dataset"), _by_token(out)
    assert set(mcap) == set(tables)
    for token, (a, row_a) in tables.items():
        b, row_b = mcap[token]
        assert np.array_equal(a["images"], b["images"]), token
        np.testing.assert_allclose(b["depth"].astype(np.float32), a["depth"].astype(np.float32), rtol=1e-3, atol=1e-3)
        assert (b["depth"] > 0).any()
        for name in ("intrinsics", "cam2lidar", "lidar2ego", "ego2global"):
            np.testing.assert_allclose(b[name], a[name], atol=1e-6, err_msg=f"{token} {name}")
        assert np.array_equal(a["occupancy"], b["occupancy"]) and a["timestamps"] == b["timestamps"]
        for column in ("box_center", "box_size", "box_yaw", "box_velocity"):
            np.testing.assert_allclose(np.array(row_b[column], dtype=float), np.array(row_a[column], dtype=float),
                                       atol=1e-9, err_msg=f"{token} {column}")
        for column in ("scene", "split", "timestamp", "box_label", "box_category", "box_token", "box_num_lidar_pts"):
            assert row_a[column] == row_b[column], (token, column)


def _rewrite_like_the_old_converter(src: Path, dst: Path, drop=lambda topic, log_ns: False) -> None:
    """Upper-case topics and frames (files from before the converter's "lowercase" commit), plus sweeps and
    camera frames between keyframes with their own ego poses and no annotation update, as a full recording has;
    without the messages `drop(topic, log time)` names."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    classes = {c.DESCRIPTOR.full_name: c for c in (CameraCalibration, CompressedImage, FrameTransform, PointCloud,
                                                    SceneUpdate)}
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        metadata = list(reader.iter_metadata())
        writer = Writer(g)
        for m in metadata:
            writer.add_metadata(m.name, m.metadata)
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            msg = classes[schema.name].FromString(decoded.SerializeToString())
            for name in ("frame_id", "parent_frame_id", "child_frame_id"):
                if hasattr(msg, name):
                    setattr(msg, name, getattr(msg, name).upper())
            topic = channel.topic.upper() if channel.topic != fg.ANNOTATIONS_TOPIC else channel.topic
            if drop(topic, message.log_time):
                continue
            writer.write_message(topic, msg, message.log_time, message.log_time)
            if topic.endswith(("/IMAGE_RECT_COMPRESSED", "/LIDAR_TOP")):  # a frame between keyframes
                extra = type(msg).FromString(msg.SerializeToString())
                t_ns = msg.timestamp.ToNanoseconds() + 150_000_000
                extra.timestamp.FromNanoseconds(t_ns)
                writer.write_message(topic, extra, t_ns, t_ns)
                ego = fg.frame_transform("MAP", "BASE_LINK", t_ns, [1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0])
                writer.write_message("/TF", ego, t_ns, t_ns)
        writer.finish()


def test_reader_matches_topics_in_any_case_and_skips_frames_between_keyframes(synthetic, recordings, tmp_path):
    (path,) = sorted(recordings.glob("*.mcap"))
    (tmp_path / "old").mkdir()
    _rewrite_like_the_old_converter(path, tmp_path / "old" / path.name)
    read = list(mcap_reader.read_samples(tmp_path / "old", tmp_path / "cache"))
    expected = list(nuscenes.read_samples(synthetic, "v1.0-mini"))
    assert [type(s).__name__ for s in read] == ["Sample"] * KEYFRAMES
    for a, b in zip(expected, read):
        assert (b.token, b.timestamp) == (a.token, a.timestamp)
        assert [c.timestamp for c in b.cameras] == [c.timestamp for c in a.cameras]
        for ca, cb in zip(a.cameras, b.cameras):
            np.testing.assert_allclose(cb.cam2lidar, ca.cam2lidar, atol=1e-9)
            assert Path(cb.path).read_bytes() == Path(ca.path).read_bytes()
        np.testing.assert_allclose(b.boxes.centers, a.boxes.centers, atol=1e-9)

    # a keyframe without one of its images is quarantined, naming the sample, the recording and the camera
    second = expected[1].timestamp * 1000

    def drop(topic, log_ns):
        return topic == "/CAM_BACK/IMAGE_RECT_COMPRESSED" and log_ns == second

    _rewrite_like_the_old_converter(path, tmp_path / "old" / path.name, drop)
    read = list(mcap_reader.read_samples(tmp_path / "old", tmp_path / "cache"))
    assert [s.token for s in read if hasattr(s, "cameras")] == [expected[0].token, expected[2].token]
    (bad,) = [s for s in read if not hasattr(s, "cameras")]
    assert (bad.sample, bad.file, bad.field) == (expected[1].token, str(tmp_path / "old" / path.name), "CAM_BACK.image")
    assert bad.reason.startswith("no image within 0.100 s of the LiDAR sweep")


def test_truncated_recording_names_the_file_and_the_loss_and_keeps_the_rest(ray_session, synthetic, recordings,
                                                                             tables_ingest, tmp_path):
    (path,) = sorted(recordings.glob("*.mcap"))
    data = path.read_bytes()
    cut = tmp_path / "cut" / path.name
    cut.parent.mkdir()
    cut.write_bytes(data[:int(0.6 * len(data))])
    out = tmp_path / "out"
    summary = _ingest(cut.parent, "mcap", out, synthetic)
    kept = summary.samples
    assert 1 <= kept < KEYFRAMES
    (loss,) = pq.read_table(out / "quarantine.parquet").to_pylist()
    assert (loss["file"], loss["field"], loss["action"]) == (str(cut), "mcap", "sample skipped")
    assert loss["reason"].startswith("truncated or corrupt after message ")
    assert f"{KEYFRAMES - kept} of {KEYFRAMES} keyframes lost" in loss["reason"]
    tables = _by_token(tables_ingest / "dataset")
    for token, (arrays, _) in _by_token(out).items():  # what survived is intact
        assert np.array_equal(arrays["images"], tables[token][0]["images"])
        np.testing.assert_allclose(arrays["depth"].astype(np.float32), tables[token][0]["depth"].astype(np.float32),
                                   rtol=1e-3, atol=1e-3)

    # a corrupt chunk (it fails to decompress, or its CRC) ends the recording the same way; a file that is not
    # MCAP at all reads nothing
    damaged = bytearray(data)
    damaged[len(data) // 2:len(data) // 2 + 64] = bytes(64)
    cut.write_bytes(bytes(damaged))
    *samples, bad = mcap_reader.read_samples(cut, tmp_path / "cache")
    assert 1 <= len(samples) < KEYFRAMES and bad.file == str(cut)
    assert f"{KEYFRAMES - len(samples)} of {KEYFRAMES} keyframes lost" in bad.reason
    cut.write_bytes(b"not an mcap file")
    (bad,) = mcap_reader.read_samples(cut, tmp_path / "cache")
    assert bad.reason.startswith("no message could be read: InvalidMagic")


def test_pose_track_is_exact_at_its_poses_and_slerps_between():
    track = mcap_reader.PoseTrack()
    q0, q1 = fg.yaw_quaternion(0.2), fg.yaw_quaternion(0.8)
    track.add(1_000, np.array([0.0, 0.0, 0.0]), q0)
    track.add(3_000, np.array([2.0, 4.0, 0.0]), q1)
    assert np.array_equal(track.at(3_000), transform(q1, [2.0, 4.0, 0.0]))
    np.testing.assert_allclose(track.at(2_000), transform(fg.yaw_quaternion(0.5), [1.0, 2.0, 0.0]), atol=1e-12)
    np.testing.assert_allclose(track.at(4_000), transform(fg.yaw_quaternion(1.1), [3.0, 6.0, 0.0]), atol=1e-12)
    with pytest.raises(ValueError, match="no ego pose within"):
        track.at(3_000 + mcap_reader.MAX_POSE_GAP_NS + 1)
    np.testing.assert_allclose(mcap_reader.slerp(q0, -q1, 0.5), fg.yaw_quaternion(0.5), atol=1e-12)  # short way


def test_export_of_an_ingest_stage_reads_back(tables_ingest, tmp_path, capsys):
    out = tmp_path / "export.mcap"
    assert main(["export-mcap", str(tables_ingest), "--out", str(out)]) == 0
    assert f"{KEYFRAMES} samples of 1 scenes" in capsys.readouterr().out
    messages = _messages(out)
    per_sample = {fg.TF_TOPIC: 2 + len(CAMERAS), fg.ANNOTATIONS_TOPIC: 1, "/occupancy": 1}
    for c in CAMERAS:
        for suffix in ("image_rect_compressed", "camera_info", "lidar_depth"):
            per_sample[f"/{c.lower()}/{suffix}"] = 1
    assert {t: len(m) for t, m in messages.items()} == {t: KEYFRAMES * n for t, n in per_sample.items()}

    rows = _by_token(tables_ingest / "dataset")
    first = min(rows.values(), key=lambda v: v[1]["timestamp"])
    arrays, row = first
    assert len(messages[fg.ANNOTATIONS_TOPIC][0].entities) == len(row["box_label"])
    occupied = int(((arrays["occupancy"] > 0) & (arrays["occupancy"] < 255)).sum())
    assert len(messages["/occupancy"][0].entities[0].cubes) == occupied > 0
    assert [m.child_frame_id for m in messages[fg.TF_TOPIC][:3]] == ["base_link", "lidar_top", "cam_front"]
    info = messages[fg.calibration_topic("CAM_FRONT")][0]
    np.testing.assert_allclose(np.reshape(info.K, (3, 3)), arrays["intrinsics"][0])
    with open(out, "rb") as f:
        names = {m.name for m in make_reader(f).iter_metadata()}
    assert names == {"sqs-export", "sqs-scenes"}

    assert main(["export-mcap", str(tmp_path), "--out", str(tmp_path / "x.mcap")]) == 1
    assert "no ingest output here" in capsys.readouterr().err


@pytest.mark.parametrize("verb", ["convert-mcap", "export-mcap"])
def test_mcap_verbs_have_help_and_check_their_arguments(verb, capsys):
    with pytest.raises(SystemExit) as done:
        main([verb, "--help"])
    assert done.value.code == 0 and capsys.readouterr().out.startswith(f"usage: sqs {verb}")
    with pytest.raises(SystemExit) as done:
        main([verb])
    assert done.value.code == 2


def test_prediction_builders_take_arrays_and_read_back(tmp_path):
    rng = np.random.default_rng(0)
    G, K, H, W = 50, 4, 8, 12
    means, scales = rng.normal(size=(G, 3)), rng.uniform(0.1, 1.0, (G, 3))
    quats, colors, opacities = rng.normal(size=(G, 4)), rng.uniform(0, 1, (G, 3)), rng.uniform(0, 1, G)
    cameras = CAMERAS[:2]
    labels = rng.integers(0, 17, (20, 20, 4)).astype(np.uint8)
    path = tmp_path / "predictions.mcap"
    with ExportWriter(path) as w:
        w.rendered(5, cameras, rng.uniform(0, 1, (2, H, W, 3)), rng.uniform(0, 60, (2, H, W)))
        w.gaussians(5, means, scales, quats, colors, opacities)
        w.gaussians(5, means, scales, quats, colors, opacities, as_points=True)
        w.detections(5, rng.normal(size=(K, 3)), np.ones((K, 3)), np.zeros(K), ["car"] * K, rng.uniform(0, 1, K))
        w.occupancy(5, labels, topic="/occupancy/predicted")
    messages = _messages(path)
    assert {t: len(m) for t, m in messages.items()} == {
        "/cam_front/rendered_rgb": 1, "/cam_front/rendered_depth": 1, "/cam_front_right/rendered_rgb": 1,
        "/cam_front_right/rendered_depth": 1, "/gaussians": 1, "/gaussians/points": 1, "/markers/detections": 1,
        "/occupancy/predicted": 1}

    spheres = messages["/gaussians"][0].entities[0].spheres
    assert len(spheres) == G
    s = spheres[7]  # the numpy-built wire bytes say what the protobuf fields would
    q = quats[7] / np.linalg.norm(quats[7])
    assert [s.pose.orientation.w, s.pose.orientation.x, s.pose.orientation.y, s.pose.orientation.z] == list(q)
    assert [s.size.x, s.size.y, s.size.z] == list(2 * scales[7]) and s.color.a == opacities[7]
    assert [s.pose.position.x, s.pose.position.y, s.pose.position.z] == list(means[7])
    cloud = messages["/gaussians/points"][0]
    points = np.frombuffer(cloud.data, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                                              ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])
    np.testing.assert_allclose(points["x"], means[:, 0], rtol=1e-6)
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "red", "green", "blue", "alpha"]
    detections = messages["/markers/detections"][0]
    assert len(detections.entities) == K and detections.deletions[0].type == 1  # delete-all, then the new boxes
    assert {kv.key for kv in detections.entities[0].metadata} == {"label", "score"}
    cubes = messages["/occupancy/predicted"][0].entities[0].cubes
    assert len(cubes) == int(((labels > 0) & (labels < 17)).sum())
    depth = messages["/cam_front/rendered_depth"][0]
    assert depth.format == "png" and messages["/cam_front/rendered_rgb"][0].format == "jpeg"

    empty = fg.occupancy_entity(np.zeros((4, 4, 2), np.uint8), "lidar_top", 0)
    assert len(empty.cubes) == 0 and fg.depth_colours(np.zeros((2, 3)), 50.0).max() == 0
