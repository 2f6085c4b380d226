"""Read MCAP recordings in foxglove's nuScenes layout into keyframe `Sample`s (`sqs ingest --format mcap`).

    read_samples(source, cache, occupancy_root=None, cameras=None) -> iterator of Sample | BadInput

`source` is a folder of `*.mcap` files (searched recursively) or one file. Topics and frame ids are matched
case-insensitively (the converter lower-cased them in 2026; older files have `/CAM_FRONT/...`, `/LIDAR_TOP`).

Keyframes. A keyframe is a `/lidar_top` message; where the recording has `/markers/annotations`, only the LiDAR
messages logged at the same log time as an annotation update are keyframes (the converter logs a keyframe's
messages at its LiDAR time and writes one annotation update per keyframe; sweeps between keyframes have none).
Each camera's image is the one logged at the keyframe's LiDAR log time (the converter's), else the one nearest in its
own `timestamp` to the LiDAR's, within `MAX_CAMERA_GAP_NS`, with the intrinsics of that camera's nearest
`camera_info`.

Camera sweeps. With `sweeps`, each keyframe also carries its cameras' frames between the previous keyframe's image
and its own, nearest first, each with the intrinsics of its nearest `camera_info` and its cam2lidar through the ego
pose at its own time, as nuScenes' `prev` chain gives them (sqs/data/nuscenes.py); the recording's first keyframe
gets none, so ingest's frame store holds every camera frame from the first keyframe to the last. A frame that
cannot be used (not a JPEG, no ego pose near it, not extracted) is noted on its keyframe and left out; the keyframe
is kept and the loader pads from the frames that exist.

Poses. `map -> base_link` transforms on `/tf` make the ego track; the pose at a time is the stored one when a
transform has that exact timestamp, else translation linear and rotation slerp between its neighbours (or
extrapolated from the two nearest), and an error when the nearest is further than `MAX_POSE_GAP_NS`. The converter
writes no ego pose at a keyframe camera's time, so this interpolation is what rebuilds the devkit's chain
camera -> ego(t_cam) -> global -> ego(t_lidar) -> LiDAR; `base_link -> <sensor>` transforms give the calibrations.
The sample's LiDAR frame is the point cloud's `frame_id`.

Labels. Boxes come from the keyframe's annotation update (cubes in the `map` frame, size x/y/z = length, width,
height); velocities from the same entity id in the neighbouring keyframes, by the devkit's rule. The entity's
`category`, `token` and `num_lidar_pts` metadata are used when present; without them the box token is
`<entity id>@<LiDAR us>` and num_lidar_pts is -1 (unknown). Sample tokens come from the `sqs-keyframes` metadata
(`sqs convert-mcap` writes it), else `<scene>@<LiDAR us>`; splits from `<source>/splits.json` (the tables'
format), else the devkit's mini lists, else "unknown".

Feeding ingest. A recording's keyframe JPEGs (and camera sweeps) and LiDAR sweeps are extracted into `cache/<recording>/<CHANNEL>/<us>.jpg`
and `.../LIDAR_TOP/<us>.pcd.bin` (written whole, then renamed), and the Samples point at those files, so the rest
of ingest reads them exactly as it reads a nuScenes tree. The reader makes two passes over a recording: the first
decodes everything but keeps only times and small messages; the second extracts just the matched images and
sweeps (a recording with sweeps holds ten times more sensor data than its keyframes use).

Damage. MCAP is read as a stream (a truncated file has no summary to seek with), with chunk CRCs checked, by
`sqs.data.mcap_records` with size caps (`Limits`: 256 MiB per decompressed chunk, 64 MiB per message). A read that
fails midway (truncation, a corrupt chunk, a bad CRC) ends the recording there: everything before it is used, and
one `BadInput` for the file says after which message it failed and how many declared keyframes are lost. What
costs less than the rest of the file is isolated and the read goes on:
- a chunk over the cap (or decompressing to more than it declares) is not decompressed: one `BadInput` names its
  byte offset, the size, its log-time range and its messages per topic (from the message indexes after it), and the
  declared keyframes in that range;
- a message over the cap, on an undefined channel, or that does not decode marks its log time damaged: the keyframe
  logged at that time (the converter logs all of a keyframe's messages at its LiDAR time) is quarantined naming it;
- a sweep that cannot be turned into points quarantines the keyframes that use it;
- a keyframe listed in `sqs-keyframes` that never appears gets its own `BadInput` saying why, as far as known.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message, MessageIndex, Metadata, Schema
from mcap_protobuf.decoder import DecoderFactory

from sqs.data import foxglove as fg
from sqs.data.card import NUSCENES_CAMERAS
from sqs.data.files import check_regular, open_regular
from sqs.data.geometry import invert, transform, unit_quaternion
from sqs.data.mcap_records import Limits, Skipped, read_records
from sqs.data.nuscenes import CATEGORY_TO_DETECTION, MAX_VELOCITY_GAP_S, read_splits
from sqs.data.sample import BadInput, BadInputError, Boxes, Camera, Sample

MAX_CAMERA_GAP_NS = 100_000_000  # an image further than this from the LiDAR sweep belongs to another keyframe
MAX_POSE_GAP_NS = 250_000_000  # half the keyframe interval: interpolating further than this is guessing
LIDAR = "LIDAR_TOP"
UNKNOWN_LIDAR_PTS = -1


def read_samples(source: str | Path, cache: str | Path, occupancy_root: str | Path | None = None,
                 cameras: list[str] | None = None, limits: Limits = Limits(),
                 sweeps: bool = False) -> Iterator[Sample | BadInput]:
    """Every keyframe of every recording under `source`, in file order then time order; see the module docstring.

    Images and sweeps are extracted under `cache`; `occupancy_root` holds SurroundOcc files named
    `<log>__LIDAR_TOP__<us>.pcd.bin.npy`, found by their LiDAR timestamp. `limits` caps decompressed chunk and
    message sizes (`sqs.data.mcap_records.Limits`). `sweeps`: each keyframe also carries its cameras' frames back to
    the previous keyframe's (the module's "Camera sweeps").
    """
    source = Path(source)
    files = [source] if source.is_file() else sorted(source.rglob("*.mcap"))
    if not files:
        raise FileNotFoundError(f"{source}: no .mcap recordings")
    base = source.parent if source.is_file() else source
    splits = read_splits(base / "splits.json")
    occupancy = _occupancy_index(occupancy_root) if occupancy_root else None
    for path in files:
        try:  # a FIFO named *.mcap would block the read for ever, /dev/zero never end: that file is quarantined
            check_regular(path, "MCAP recording")
        except ValueError as e:
            yield BadInput("", str(path), "mcap", f"{e}; recording skipped")
            continue
        folder = Path(cache) / path.relative_to(base).with_suffix("")
        yield from read_recording(path, folder, list(cameras or NUSCENES_CAMERAS), splits, occupancy,
                                  Path(occupancy_root) if occupancy_root else None, limits, sweeps)


def _occupancy_index(root: str | Path) -> dict[int, str]:
    """LiDAR timestamp (us) -> SurroundOcc file, from names `<log>__LIDAR_TOP__<us>.pcd.bin.npy`."""
    index = {}
    for p in Path(root).glob("*.npy"):
        stamp = p.name.split("__")[-1].split(".")[0]
        if stamp.isdigit():
            index[int(stamp)] = str(p)
    return index


# --- the first pass: what a recording holds ---------------------------------------------------------------------

@dataclass
class SensorMessage:
    """Where one image or sweep is in the stream, and its sensor time; `problem` says why it cannot be used."""

    ordinal: int  # the message's position in the file, counting every message from 0
    stamp_ns: int  # the message's own `timestamp` (the sensor's time)
    log_ns: int
    frame: str  # lower-case frame id
    problem: str = ""


class PoseTrack:
    """Timed poses of one child frame in one parent frame, looked up at any time (see the module docstring)."""

    def __init__(self):
        self.poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # t_ns -> (translation (3,), rotation w,x,y,z)
        self._times = None

    def add(self, t_ns: int, translation: np.ndarray, rotation: np.ndarray) -> None:
        """A pose at `t_ns`; a second one at the same instant (the converter repeats none) is ignored."""
        self.poses.setdefault(int(t_ns), (translation, rotation))
        self._times = None

    def __len__(self) -> int:
        return len(self.poses)

    def times(self) -> np.ndarray:
        if self._times is None:
            self._times = np.array(sorted(self.poses), dtype=np.int64)
        return self._times

    def nearest(self, t_ns: int) -> np.ndarray:
        """(4, 4) the stored pose nearest in time (for calibrations, which do not move)."""
        times = self.times()
        i = int(np.argmin(np.abs(times - t_ns)))
        return transform(self.poses[int(times[i])][1], self.poses[int(times[i])][0])

    def at(self, t_ns: int, max_gap_ns: int = MAX_POSE_GAP_NS) -> np.ndarray:
        """(4, 4) child -> parent at `t_ns`: exact at a stored time, else interpolated (or extrapolated) from the two
        nearest; ValueError when no pose lies within `max_gap_ns`."""
        times = self.times()
        if t_ns in self.poses:
            translation, rotation = self.poses[t_ns]
            return transform(rotation, translation)
        gap = int(np.min(np.abs(times - t_ns)))
        if gap > max_gap_ns:
            raise ValueError(f"no ego pose within {max_gap_ns / 1e9:.3f} s of t={t_ns / 1e9:.6f} s "
                             f"(nearest is {gap / 1e9:.3f} s away)")
        if len(times) == 1:
            translation, rotation = self.poses[int(times[0])]
            return transform(rotation, translation)
        i = int(np.clip(np.searchsorted(times, t_ns), 1, len(times) - 1))  # times[i-1] < t < times[i] inside
        t0, t1 = int(times[i - 1]), int(times[i])
        (p0, q0), (p1, q1) = self.poses[t0], self.poses[t1]
        a = (t_ns - t0) / (t1 - t0)
        return transform(slerp(q0, q1, a), p0 + a * (p1 - p0))


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (w, x, y, z) at fraction `a` (outside [0, 1] extrapolates)."""
    q0, q1 = unit_quaternion(q0), unit_quaternion(q1)
    dot = float(q0 @ q1)
    if dot < 0:  # q and -q are one rotation: take the short way round
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: the linear path is exact to rounding and avoids dividing by sin(0)
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)


@dataclass
class Recording:
    """The first pass over one file: times and small messages, not the images or sweeps themselves."""

    path: Path
    info: dict[str, str] = field(default_factory=dict)  # scene-info metadata
    declared: dict[int, str] = field(default_factory=dict)  # LiDAR us -> sample token, from sqs-keyframes
    lidar: list[SensorMessage] = field(default_factory=list)
    images: dict[str, list[SensorMessage]] = field(default_factory=dict)  # channel -> messages
    calibrations: dict[str, list[tuple[int, np.ndarray, int, int]]] = field(default_factory=dict)  # (t, K, w, h)
    ego: PoseTrack = field(default_factory=PoseTrack)
    sensors: dict[str, PoseTrack] = field(default_factory=dict)  # lower-case frame -> base_link <- frame
    annotations: dict[int, list] = field(default_factory=dict)  # log time -> SceneEntity list
    has_annotations: bool = False
    messages: int = 0
    topics: dict[int, str] = field(default_factory=dict)  # channel id -> topic
    damaged: dict[int, str] = field(default_factory=dict)  # log time -> why a message logged then is unusable
    lost_chunks: list[Skipped] = field(default_factory=list)  # chunks over the size cap, not decompressed
    failure: str = ""  # why the read stopped early, "" when the file was read to its end
    ignored: list[str] = field(default_factory=list)  # topics of the layout whose schema was not the expected one
    last: str = ""  # the last message read: topic and log time


def _topic_kinds(cameras: list[str]) -> dict[str, tuple[str, str, str]]:
    """lower-case topic -> (kind, channel, expected schema)."""
    kinds = {fg.TF_TOPIC: ("tf", "", ""), fg.LIDAR_TOPIC: ("lidar", LIDAR, "foxglove.PointCloud"),
             fg.ANNOTATIONS_TOPIC: ("annotations", "", "foxglove.SceneUpdate")}
    for channel in cameras:
        kinds[fg.image_topic(channel)] = ("image", channel, "foxglove.CompressedImage")
        kinds[fg.calibration_topic(channel)] = ("calibration", channel, "foxglove.CameraCalibration")
    return kinds


def _stream(path: Path, kinds: dict, rec: Recording | None = None, wanted: set[int] | None = None,
            limits: Limits = Limits()):
    """Yield (ordinal, kind, channel, log time ns, decoded message) for the messages on `kinds`' topics (only the
    `wanted` ordinals, if given), in file order.

    Metadata records go into `rec`. One message that cannot be used (over the size cap, on a channel no record
    defines, or failing to decode) is noted in `rec.damaged` at its log time and the read goes on; so is a chunk over
    the cap (`rec.lost_chunks`, with the message counts of the message indexes that follow it). A read that fails
    stops the iteration and is recorded in `rec.failure`: the record reader raises whatever the damaged bytes
    provoke (EndOfFile, struct.error, a zstd error, a CRC mismatch), and all of them mean the same thing here.
    """
    schemas, channels, decoders = {}, {}, {}
    factory = DecoderFactory()
    ordinal = 0
    lost = None  # the chunk just skipped: the message indexes after it say what it held
    note = rec.damaged.setdefault if rec is not None else (lambda t, reason: None)
    with open_regular(path, "MCAP recording") as f:
        try:
            for record in read_records(f, limits):
                if isinstance(record, MessageIndex):
                    if lost is not None:
                        lost.messages[record.channel_id] = len(record.records)
                    continue
                lost = None
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    if rec is not None:
                        rec.topics[record.id] = record.topic
                elif isinstance(record, Metadata) and rec is not None:
                    _metadata(rec, record)
                elif isinstance(record, Skipped) and record.what not in ("chunk", "message"):
                    if rec is not None:
                        rec.ignored.append(f"{record.what} record at byte {record.offset} is {record.size} bytes, "
                                           f"over the {record.limit}-byte cap; not read")
                elif isinstance(record, Skipped) and record.what == "chunk":
                    lost = record
                    if rec is not None:
                        rec.lost_chunks.append(record)
                elif isinstance(record, (Skipped, Message)):
                    item = _message_item(record, channels, schemas, decoders, factory, kinds, rec, note,
                                         wanted is None or ordinal in wanted)
                    if item is not None:
                        yield (ordinal, *item)
                    if rec is not None:
                        topic = channels[record.channel_id].topic if record.channel_id in channels else "?"
                        rec.messages, rec.last = ordinal + 1, f"{topic}, log time {_log_ns(record) / 1e9:.6f} s"
                    ordinal += 1
        except Exception as e:  # noqa: BLE001 - see the docstring: any failure means the rest is unreadable
            if rec is not None:
                rec.failure = "unexpected end of file" if isinstance(e, EndOfFile) else f"{type(e).__name__}: {e}"


def _log_ns(record: Message | Skipped) -> int:
    return record.log_time if isinstance(record, Message) else record.start_ns


def _message_item(record, channels, schemas, decoders, factory, kinds, rec, note, wanted: bool):
    """(kind, channel, log time, decoded message) of one message, or None: not on a layout topic, not wanted, or
    unusable (then noted at its log time)."""
    channel = channels.get(record.channel_id)
    t = _log_ns(record)
    if channel is None:
        note(t, f"message at log time {t / 1e9:.6f} s on channel id {record.channel_id}, which no channel record "
                f"defines (it may have been in a chunk that was not read)")
        return None
    kind = kinds.get(channel.topic.lower())
    if kind is None:
        return None
    if channel.id not in decoders:
        decoders[channel.id] = _decoder(factory, channel, schemas.get(channel.schema_id), kind, rec)
    decode = decoders[channel.id]
    if decode is None:  # a topic of the layout with another schema: ignored, and noted once by `_decoder`
        return None
    if kind[0] == "annotations" and rec is not None:
        rec.has_annotations = True
        rec.annotations.setdefault(t, [])  # an unusable update still marks its keyframe: it is then quarantined
    if isinstance(record, Skipped):
        note(t, f"{channel.topic} message at log time {t / 1e9:.6f} s is {record.size} bytes, over the "
                f"{record.limit}-byte cap; not read")
        return None
    if not wanted:
        return None
    try:
        return kind[0], kind[1], record.log_time, decode(record.data)
    except Exception as e:  # noqa: BLE001 - a damaged payload provokes any protobuf error
        note(t, f"{channel.topic} message at log time {t / 1e9:.6f} s does not decode: {type(e).__name__}: {e}")
        return None


def _decoder(factory: DecoderFactory, channel: Channel, schema: Schema | None, kind: tuple, rec: Recording | None):
    """The protobuf decoder of a channel, or None (noted in `rec.ignored`) when its schema is not the expected one."""
    name = schema.name if schema is not None else ""
    expected = (kind[2],) if kind[2] else ("foxglove.FrameTransform", "foxglove.FrameTransforms")
    decode = factory.decoder_for(channel.message_encoding, schema) if name in expected else None
    if decode is None and rec is not None:
        rec.ignored.append(f"topic {channel.topic} has schema {name or 'none'!r} "
                           f"({channel.message_encoding}), expected {' or '.join(expected)} (protobuf); ignored")
    return decode


def _metadata(rec: Recording, record: Metadata) -> None:
    if record.name == fg.SCENE_INFO:
        rec.info = dict(record.metadata)
    elif record.name == fg.KEYFRAMES:
        rec.declared = {int(k): v for k, v in record.metadata.items() if k.isdigit()}
        if len(rec.declared) < len(record.metadata):
            rec.ignored.append(f"{fg.KEYFRAMES} metadata: {len(record.metadata) - len(rec.declared)} keys are not "
                               f"LiDAR timestamps in microseconds; ignored")


def index_recording(path: Path, cameras: list[str], limits: Limits = Limits()) -> Recording:
    """The first pass: sensor message times, calibrations, poses and annotations of one file."""
    rec = Recording(path)
    for ordinal, kind, channel, log_ns, msg in _stream(path, _topic_kinds(cameras), rec, limits=limits):
        try:
            _index_message(rec, ordinal, kind, channel, log_ns, msg)
        except Exception as e:  # noqa: BLE001 - one message's surprise costs its keyframe, not the recording
            rec.damaged.setdefault(log_ns, f"{kind} message at log time {log_ns / 1e9:.6f} s: {type(e).__name__}: {e}")
    return rec


def _index_message(rec: Recording, ordinal: int, kind: str, channel: str, log_ns: int, msg) -> None:
    """Add one decoded message of the first pass to `rec`."""
    if kind == "tf":
        for tf in (msg.transforms if hasattr(msg, "transforms") else [msg]):
            _add_transform(rec, tf)
    elif kind == "image":
        problem = "" if msg.format.lower() in ("jpeg", "jpg") else f"image format {msg.format!r}, expected jpeg"
        rec.images.setdefault(channel, []).append(SensorMessage(
            ordinal, msg.timestamp.ToNanoseconds(), log_ns, (msg.frame_id or channel).lower(), problem))
    elif kind == "calibration":
        rec.calibrations.setdefault(channel, []).append(
            (msg.timestamp.ToNanoseconds(), np.asarray(msg.K, dtype=np.float64), msg.width, msg.height))
    elif kind == "lidar":
        try:
            _point_dtype(msg)
            problem = ""
        except ValueError as e:
            problem = str(e)
        rec.lidar.append(SensorMessage(ordinal, msg.timestamp.ToNanoseconds(), log_ns,
                                       (msg.frame_id or LIDAR).lower(), problem))
    elif kind == "annotations":
        rec.has_annotations = True
        rec.annotations[log_ns] = list(msg.entities)


def _quat(q, field: str) -> np.ndarray:
    """A Foxglove quaternion as unit w, x, y, z; the all-zero default of an unset field is the identity. ValueError
    naming `field` when it is not finite."""
    wxyz = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
    return unit_quaternion(wxyz, field) if np.any(wxyz) else np.array([1.0, 0.0, 0.0, 0.0])


def _add_transform(rec: Recording, tf) -> None:
    parent, child = tf.parent_frame_id.lower(), tf.child_frame_id.lower()
    translation = np.array([tf.translation.x, tf.translation.y, tf.translation.z], dtype=np.float64)
    t_ns = tf.timestamp.ToNanoseconds()
    field = f"FrameTransform {parent} -> {child} rotation"
    if parent == fg.MAP_FRAME and child == fg.EGO_FRAME:
        rec.ego.add(t_ns, translation, _quat(tf.rotation, field))
    elif parent == fg.EGO_FRAME:
        rec.sensors.setdefault(child, PoseTrack()).add(t_ns, translation, _quat(tf.rotation, field))


_NUMPY_TYPES = {v: k for k, v in fg.NUMERIC_TYPES.items()}


def _point_dtype(msg) -> np.dtype:
    """The numpy dtype of one point of a PointCloud; ValueError if it lacks float x, y, z."""
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.type in _NUMPY_TYPES:
            names.append(f.name.lower())
            formats.append(_NUMPY_TYPES[f.type])
            offsets.append(f.offset)
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"point cloud fields {[f.name for f in msg.fields]} lack x, y, z")
    if msg.point_stride <= 0 or len(msg.data) % msg.point_stride:
        raise ValueError(f"point cloud of {len(msg.data)} bytes is not a whole number of "
                         f"{msg.point_stride}-byte points")
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_stride})


def sweep_points(msg) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, ring of a PointCloud in its frame (intensity and ring 0 when absent)."""
    records = np.frombuffer(msg.data, dtype=_point_dtype(msg))
    points = np.zeros((len(records), 5), dtype=np.float32)
    for i, name in enumerate(("x", "y", "z", "intensity", "ring")):
        if name in records.dtype.names:
            points[:, i] = records[name]
    if msg.HasField("pose"):  # the cloud's origin in its frame; identity for the converter
        p = msg.pose
        T = transform(_quat(p.orientation, f"point cloud {msg.frame_id!r} pose.orientation"),
                      [p.position.x, p.position.y, p.position.z])
        if not np.allclose(T, np.eye(4)):
            points[:, :3] = points[:, :3] @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
    return points


# --- keyframes -> samples ---------------------------------------------------------------------------------------

def read_recording(path: Path, cache: Path, cameras: list[str], splits: dict[str, str],
                   occupancy: dict[int, str] | None = None, occupancy_root: Path | None = None,
                   limits: Limits = Limits(), sweeps: bool = False) -> list[Sample | BadInput]:
    """One recording's keyframes as Samples (their files extracted under `cache`, with `sweeps` their camera sweeps
    too), and what could not be used."""
    rec = index_recording(path, cameras, limits)
    scene = rec.info.get("name") or path.stem
    annotated = set(rec.annotations)
    keyframes = [m for m in rec.lidar if not rec.has_annotations or m.log_ns in annotated]
    velocities = _velocities(rec, keyframes)
    out: list[Sample | BadInput] = []
    wanted: dict[int, Path] = {}
    needed_by: dict[int, list[tuple[int, str]]] = {}  # message ordinal -> (index in `out`, field)
    for k, lidar in enumerate(keyframes):
        stamp_us = lidar.stamp_ns // 1000
        token = rec.declared.get(stamp_us) or f"{scene}@{stamp_us}"
        try:
            sample, files = _sample(rec, lidar, token, scene, cameras, cache, velocities)
        except BadInputError as e:
            out.append(e.bad)
            continue
        except Exception as e:  # noqa: BLE001 - one keyframe's surprise must not end the run
            out.append(BadInput(token, str(path), "sample", f"{type(e).__name__}: {e}"))
            continue
        sample.split = splits.get(scene, "unknown")
        if occupancy is not None:  # a missing file is quarantined by ingest as "file not found", naming this pattern
            expected = occupancy_root / f"*__{LIDAR}__{stamp_us}.pcd.bin.npy"
            sample.occupancy_path = occupancy.get(stamp_us) or str(expected)
        if sweeps and k > 0:  # as nuScenes: none before the recording's first keyframe
            files.update(_add_sweeps(rec, sample, lidar, keyframes[k - 1], cache))
        for ordinal, (file, name) in files.items():
            wanted[ordinal] = file
            needed_by.setdefault(ordinal, []).append((len(out), name))
        out.append(sample)
    for ordinal, reason in _extract(rec, cameras, wanted, limits).items():
        for i, name in needed_by[ordinal]:
            if isinstance(out[i], Sample) and name.endswith(".sweep"):  # costs the sweep only
                out[i].sweeps = [c for c in out[i].sweeps if c.path != str(wanted[ordinal])]
                out[i].notes.append(BadInput(out[i].token, str(path), name, reason))
            elif isinstance(out[i], Sample):
                out[i] = BadInput(out[i].token, str(path), name, reason)
    out += [BadInput("", str(path), "mcap", note) for note in rec.ignored]
    out += _losses(rec, out, keyframes)
    if rec.failure or not rec.messages:
        out.append(_damage(rec, out))
    return out


def _losses(rec: Recording, out: list, keyframes: list[SensorMessage]) -> list[BadInput]:
    """What chunks over the cap and unusable messages cost, beyond the keyframes already quarantined for them: one
    record per chunk, one per declared keyframe that never appeared (unless the read failed: `_damage` counts
    those), one for unusable messages outside any keyframe."""
    path = str(rec.path)
    bad = [BadInput("", path, f"mcap.chunk@{c.offset}", _chunk_loss(rec, c)) for c in rec.lost_chunks]
    named = {item.token if isinstance(item, Sample) else item.sample for item in out}
    for stamp_us, token in ([] if rec.failure else sorted(rec.declared.items())):
        if token not in named:
            t = stamp_us * 1000
            chunk = next((c for c in rec.lost_chunks if c.start_ns <= t <= c.end_ns), None)
            why = (rec.damaged.get(t) or (chunk and f"its messages were in the chunk at byte {chunk.offset}, which "
                                                    f"was not read") or "the recording has no keyframe at that time")
            bad.append(BadInput(token, path, "mcap.keyframe", f"keyframe declared at {stamp_us} us is missing: {why}"))
    used = {m.log_ns for m in keyframes} | {t * 1000 for t in rec.declared}
    other = [reason for t, reason in sorted(rec.damaged.items()) if t not in used]
    if other:
        bad.append(BadInput("", path, "mcap.message",
                            f"{len(other)} unusable message(s) outside any keyframe; the first: {other[0]}"))
    return bad


def _chunk_loss(rec: Recording, c: Skipped) -> str:
    why = c.note or f"it declares {c.size} bytes decompressed, over the {c.limit}-byte cap"
    counts = ", ".join(f"{rec.topics.get(i, f'channel {i}')} {n}" for i, n in sorted((c.messages or {}).items()))
    inside = [token for t, token in sorted(rec.declared.items()) if c.start_ns <= t * 1000 <= c.end_ns]
    return (f"chunk at byte {c.offset} not decompressed: {why}; lost its messages logged {c.start_ns / 1e9:.6f} to "
            f"{c.end_ns / 1e9:.6f} s ({counts or 'no message index follows it'}); declared keyframes in that time: "
            f"{', '.join(inside) or 'none'}")


class _Unusable(Exception):
    """A part of a keyframe that cannot be used, as (field, reason); `_sample` makes it a BadInput."""


def _sample(rec: Recording, lidar: SensorMessage, token: str, scene: str, cameras: list[str], cache: Path,
            velocities: dict) -> tuple[Sample, dict[int, Path]]:
    """The keyframe at `lidar` and the files to extract for it ({message ordinal: (cache path, field)}); BadInputError
    naming the sample, the recording and the field when a part is missing or unusable."""
    try:
        if lidar.log_ns in rec.damaged:  # a message of this keyframe (logged at its LiDAR time) is unusable
            raise _Unusable("mcap.message", rec.damaged[lidar.log_ns])
        if lidar.problem:
            raise _Unusable(f"{LIDAR}.points", lidar.problem)
        lidar2ego = _calibration(rec, lidar.frame, lidar.stamp_ns, LIDAR)
        ego2global = _ego_pose(rec, lidar.stamp_ns, LIDAR)
        global2lidar = invert(ego2global @ lidar2ego)
        stamp_us = lidar.stamp_ns // 1000
        files = {lidar.ordinal: (cache / LIDAR / f"{stamp_us}.pcd.bin", f"{LIDAR}.points")}
        cams = []
        for channel in cameras:
            image, camera = _camera(rec, channel, lidar, global2lidar, cache)
            files[image.ordinal] = (Path(camera.path), f"{channel}.image")
            cams.append(camera)
        try:
            boxes = _boxes(rec.annotations.get(lidar.log_ns, []), global2lidar, velocities, stamp_us)
        except ValueError as e:
            raise _Unusable("markers/annotations", str(e)) from None
    except _Unusable as e:
        raise BadInputError(BadInput(token, str(rec.path), *e.args)) from None
    sample = Sample(token=token, scene=scene, timestamp=stamp_us, split="unknown",
                    lidar_path=str(files[lidar.ordinal][0]), lidar2ego=lidar2ego, ego2global=ego2global,
                    cameras=cams, boxes=boxes)
    return sample, files


def _calibration(rec: Recording, frame: str, t_ns: int, channel: str) -> np.ndarray:
    """(4, 4) sensor -> ego of `frame` (its base_link -> frame transform nearest in time)."""
    if frame not in rec.sensors:
        raise _Unusable(f"{channel}.calibration", f"no base_link -> {frame} transform on /tf")
    return rec.sensors[frame].nearest(t_ns)


def _ego_pose(rec: Recording, t_ns: int, channel: str) -> np.ndarray:
    """(4, 4) ego -> global at `t_ns`, interpolated on the ego track."""
    if not len(rec.ego):
        raise _Unusable(f"{channel}.ego_pose", "no map -> base_link transform on /tf")
    try:
        return rec.ego.at(t_ns)
    except ValueError as e:
        raise _Unusable(f"{channel}.ego_pose", str(e)) from None


def _camera(rec: Recording, channel: str, lidar: SensorMessage, global2lidar: np.ndarray,
            cache: Path) -> tuple[SensorMessage, Camera]:
    """The keyframe's image of `channel` (`_keyframe_image`), with its intrinsics and cam2lidar through the ego poses."""
    image = _keyframe_image(rec.images.get(channel, []), lidar)
    if image is None:
        raise _Unusable(f"{channel}.image", f"no image within {MAX_CAMERA_GAP_NS / 1e9:.3f} s of the LiDAR sweep "
                                            f"at t={lidar.stamp_ns / 1e9:.6f} s")
    if image.problem:
        raise _Unusable(f"{channel}.image", image.problem)
    return image, _frame(rec, channel, image, global2lidar, cache)


def _frame(rec: Recording, channel: str, image: SensorMessage, global2lidar: np.ndarray, cache: Path) -> Camera:
    """The Camera of one image message: the intrinsics of its nearest camera_info, cam2lidar through the ego pose at
    its own time; the file it is extracted to."""
    calibrations = rec.calibrations.get(channel)
    if not calibrations:
        raise _Unusable(f"{channel}.camera_info", f"no {fg.calibration_topic(channel)} message")
    _, K, width, height = min(calibrations, key=lambda c: abs(c[0] - image.stamp_ns))
    if K.shape != (9,) or not np.isfinite(K).all():
        raise _Unusable(f"{channel}.camera_info", f"expected 9 finite K values, got {K.tolist()}")
    cam2global = _ego_pose(rec, image.stamp_ns, channel) @ _calibration(rec, image.frame, image.stamp_ns, channel)
    stamp_us = image.stamp_ns // 1000
    return Camera(channel=channel, path=str(cache / channel / f"{stamp_us}.jpg"), timestamp=stamp_us,
                  intrinsics=K.reshape(3, 3), cam2lidar=global2lidar @ cam2global, width=int(width),
                  height=int(height))


def _add_sweeps(rec: Recording, sample: Sample, lidar: SensorMessage, previous: SensorMessage,
                cache: Path) -> dict[int, tuple[Path, str]]:
    """Append to `sample.sweeps` each camera's frames after the previous keyframe's image (the keyframe whose LiDAR is
    `previous`) and before this keyframe's, nearest first, as nuScenes' `prev` chain gives them; returns the
    files to extract ({message ordinal: (cache path, field)}). A frame that cannot be used is noted on the sample and
    left out (the loader pads from the frames that exist); the keyframe is kept."""
    global2lidar = invert(sample.ego2global @ sample.lidar2ego)
    files = {}
    for cam in sample.cameras:
        messages = rec.images.get(cam.channel, [])
        before, own = _keyframe_image(messages, previous), _keyframe_image(messages, lidar)
        start_ns = before.stamp_ns if before is not None else previous.stamp_ns
        between = [m for m in messages if start_ns < m.stamp_ns < own.stamp_ns]
        for image in sorted(between, key=lambda m: -m.stamp_ns):
            field = f"{cam.channel}.sweep"
            try:
                if image.problem:
                    raise _Unusable(field, image.problem)
                sweep = _frame(rec, cam.channel, image, global2lidar, cache)
            except _Unusable as e:
                sample.notes.append(BadInput(sample.token, str(rec.path), field,
                                             f"frame at {image.stamp_ns // 1000} us: {e.args[1]}"))
                continue
            sample.sweeps.append(sweep)
            files[image.ordinal] = (Path(sweep.path), field)
    return files


def _keyframe_image(messages: list[SensorMessage], lidar: SensorMessage) -> SensorMessage | None:
    """A camera's image of the keyframe at `lidar`: the one logged with it (the converter logs a keyframe's messages
    at its LiDAR time, its sweeps at their own), else the nearest in sensor time (`_nearest`). Nearest alone is
    wrong where sweeps are recorded: a 12 Hz camera's next frame can be nearer the LiDAR than its keyframe image
    (48 ms before it where the next is 35 ms after)."""
    logged = [m for m in messages if m.log_ns == lidar.log_ns]
    if logged:
        return min(logged, key=lambda m: abs(m.stamp_ns - lidar.stamp_ns))
    return _nearest(messages, lidar.stamp_ns)


def _nearest(messages: list[SensorMessage], t_ns: int) -> SensorMessage | None:
    """The message nearest in sensor time to `t_ns`, if within MAX_CAMERA_GAP_NS."""
    if not messages:
        return None
    best = min(messages, key=lambda m: abs(m.stamp_ns - t_ns))
    return best if abs(best.stamp_ns - t_ns) <= MAX_CAMERA_GAP_NS else None


def _box_pose(entity) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(box2global (4, 4), size w/l/h (3,)) of an annotation entity's first cube; ValueError if not in `map`."""
    if entity.frame_id.lower() != fg.MAP_FRAME:
        raise ValueError(f"entity {entity.id!r} is in frame {entity.frame_id!r}, expected {fg.MAP_FRAME!r}")
    cube = entity.cubes[0]
    p = cube.pose.position
    rotation = _quat(cube.pose.orientation, f"entity {entity.id!r} cube pose.orientation")
    return transform(rotation, [p.x, p.y, p.z]), np.array([cube.size.y, cube.size.x, cube.size.z])


def _velocities(rec: Recording, keyframes: list[SensorMessage]) -> dict[tuple[str, int], np.ndarray]:
    """(entity id, keyframe LiDAR us) -> (3,) m/s global, from the entity's neighbouring keyframes as the devkit's
    `box_velocity` does from an annotation's prev/next; nan where it has none or they are too far apart."""
    tracks: dict[str, list[tuple[int, np.ndarray]]] = {}
    for lidar in keyframes:
        for entity in rec.annotations.get(lidar.log_ns, []):
            if entity.cubes and entity.frame_id.lower() == fg.MAP_FRAME:
                p = entity.cubes[0].pose.position
                tracks.setdefault(entity.id, []).append((lidar.stamp_ns // 1000, np.array([p.x, p.y, p.z])))
    velocities = {}
    for entity_id, track in tracks.items():
        for i, (stamp, _) in enumerate(track):
            first, last = track[max(i - 1, 0)], track[min(i + 1, len(track) - 1)]
            dt = (last[0] - first[0]) * 1e-6
            both = 0 < i < len(track) - 1
            ok = dt > 0 and dt <= MAX_VELOCITY_GAP_S * (2 if both else 1)
            velocities[(entity_id, stamp)] = (last[1] - first[1]) / dt if ok else np.full(3, np.nan)
    return velocities


def _boxes(entities: list, global2lidar: np.ndarray, velocities: dict, stamp_us: int) -> Boxes:
    entities = [e for e in entities if e.cubes]
    if not entities:
        return Boxes()
    centers, sizes, yaws, vels, categories, tokens, counts = [], [], [], [], [], [], []
    for entity in entities:
        box2global, size = _box_pose(entity)
        box2lidar = global2lidar @ box2global
        meta = {kv.key: kv.value for kv in entity.metadata}
        centers.append(box2lidar[:3, 3])
        sizes.append(size)
        yaws.append(np.arctan2(box2lidar[1, 0], box2lidar[0, 0]))
        vels.append(global2lidar[:2, :2] @ velocities.get((entity.id, stamp_us), np.full(3, np.nan))[:2])
        categories.append(meta.get("category", ""))
        tokens.append(meta.get("token") or f"{entity.id}@{stamp_us}")
        counts.append(int(meta["num_lidar_pts"]) if meta.get("num_lidar_pts", "").lstrip("-").isdigit()
                      else UNKNOWN_LIDAR_PTS)
    return Boxes(centers=np.array(centers), sizes=np.array(sizes), yaws=np.array(yaws), velocities=np.array(vels),
                 labels=[CATEGORY_TO_DETECTION.get(c, "") for c in categories], categories=categories,
                 num_lidar_pts=np.array(counts, dtype=np.int64), tokens=tokens)


def _extract(rec: Recording, cameras: list[str], wanted: dict[int, Path],
             limits: Limits = Limits()) -> dict[int, str]:
    """The second pass: write the matched images (JPEG bytes as recorded) and sweeps ((N, 5) float32); returns
    {ordinal: why} for the messages that could not be written (their samples are quarantined)."""
    if not wanted:
        return {}
    left, failed = set(wanted), {}
    for ordinal, kind, _, _, msg in _stream(rec.path, _topic_kinds(cameras), wanted=left, limits=limits):
        try:
            data = msg.data if kind == "image" else sweep_points(msg).tobytes()
        except Exception as e:  # noqa: BLE001 - what a damaged sweep provokes costs its sample only
            failed[ordinal] = str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
        else:
            _write_atomic(wanted[ordinal], data)
        left.discard(ordinal)
        if not left:  # the rest of the file holds nothing these samples use
            break
    failed.update({ordinal: "the message could not be read again on the second pass" for ordinal in left})
    return failed


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _damage(rec: Recording, results: list) -> BadInput:
    """The file-level record of a recording that could not be read to its end."""
    if not rec.messages:
        return BadInput("", str(rec.path), "mcap", f"no message could be read: {rec.failure or 'the file holds none'}")
    what = f"truncated or corrupt after message {rec.messages} ({rec.last}): {rec.failure}"
    if rec.declared:
        kept = {r.timestamp for r in results if isinstance(r, Sample)}
        lost = [t for t in rec.declared if t not in kept]
        what += f"; {len(lost)} of {len(rec.declared)} keyframes lost"
    else:
        what += "; the keyframes after it are lost (the recording does not list its keyframes)"
    return BadInput("", str(rec.path), "mcap", what)
