"""What a reader hands to ingest: one keyframe, format-independent, everything in its LiDAR frame."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The 10 nuScenes detection classes, in the order mmdetection3d and the devkit's detection config use.
DETECTION_CLASSES = [
    "car", "truck", "trailer", "bus", "construction_vehicle",
    "bicycle", "motorcycle", "pedestrian", "traffic_cone", "barrier",
]


@dataclass
class Camera:
    """One camera of a keyframe.

    `intrinsics` (3, 3) pixels at the file's resolution (`width` x `height`); `cam2lidar` (4, 4) maps camera-frame
    points (OpenCV optical frame: x right, y down, z forward, metres) into the keyframe's LiDAR frame, with the ego
    motion between the camera's and the LiDAR's timestamps composed in.
    """

    channel: str
    path: str
    timestamp: int  # microseconds
    intrinsics: np.ndarray
    cam2lidar: np.ndarray
    width: int
    height: int


@dataclass
class Boxes:
    """K 3D boxes in the LiDAR frame.

    `centers` (K, 3) metres (box centre, not bottom); `sizes` (K, 3) as nuScenes orders them: width, length, height;
    `yaws` (K,) radians about the LiDAR z axis, 0 = length along +x; `velocities` (K, 2) m/s in the LiDAR frame's
    xy (nan where undefined); `labels` (K,) detection class names (`DETECTION_CLASSES` or "" for a category with no
    detection class); `categories` (K,) full nuScenes category names; `num_lidar_pts` (K,).
    """

    centers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sizes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    yaws: np.ndarray = field(default_factory=lambda: np.zeros(0))
    velocities: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    labels: list[str] = field(default_factory=list)
    categories: list[str] = field(default_factory=list)
    num_lidar_pts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tokens: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.labels)


@dataclass
class Sample:
    """One keyframe: its identity, its six cameras, its LiDAR sweep and labels, all in its LiDAR frame."""

    token: str
    scene: str
    timestamp: int  # microseconds, the LiDAR's
    split: str
    lidar_path: str
    lidar2ego: np.ndarray  # (4, 4)
    ego2global: np.ndarray  # (4, 4), the ego pose at the LiDAR timestamp
    cameras: list[Camera]
    boxes: Boxes = field(default_factory=Boxes)
    occupancy_path: str = ""
    # Camera sweeps (non-keyframe camera frames) read with `--sweeps`, each `cam2lidar` relative to this
    # keyframe's LiDAR frame like its cameras'; and the sweep rows that could not be followed (kept out).
    sweeps: list[Camera] = field(default_factory=list)
    notes: list["BadInput"] = field(default_factory=list)


@dataclass
class BadInput:
    """An input that could not be used, and why; it is recorded in quarantine.parquet, never dropped silently."""

    sample: str
    file: str
    field: str
    reason: str

    def __str__(self) -> str:
        return f"sample {self.sample or '?'}: {self.file or '-'} [{self.field}]: {self.reason}"


class BadInputError(Exception):
    """Raised while reading one sample; carries the BadInput record."""

    def __init__(self, bad: BadInput):
        super().__init__(str(bad))
        self.bad = bad


def check_sample(sample: Sample, file: str = "") -> None:
    """BadInputError naming the field when a value a shard or samples.parquet needs has the wrong type, shape or
    a non-finite number; every reader's Sample passes here before ingest uses it (`sqs.data.ingest.read_source`).

    Velocities may be nan (undefined, see `Boxes`); nothing else may.
    """
    token = sample.token if isinstance(sample.token, str) else repr(sample.token)

    def bad(name: str, reason: str) -> None:
        raise BadInputError(BadInput(token, file, name, reason))

    for name in ("token", "scene", "split"):
        value = getattr(sample, name)
        if not isinstance(value, str) or (name == "token" and not value):
            bad(name, f"expected a non-empty string, got {value!r}" if name == "token"
                else f"expected a string, got {value!r}")
    for name in ("lidar_path", "occupancy_path"):
        if not isinstance(getattr(sample, name), str):
            bad(name, f"expected a path string, got {getattr(sample, name)!r}")
    _check_int(sample.timestamp, "timestamp", bad)
    _check_array(sample.lidar2ego, (4, 4), "lidar2ego", bad)
    _check_array(sample.ego2global, (4, 4), "ego2global", bad)
    for cam in [*sample.cameras, *sample.sweeps]:
        channel = cam.channel if isinstance(cam.channel, str) else repr(cam.channel)
        if not isinstance(cam.channel, str) or not isinstance(cam.path, str):
            bad(f"{channel}.path", f"expected string channel and path, got {cam.channel!r}, {cam.path!r}")
        _check_int(cam.timestamp, f"{channel}.timestamp", bad)
        _check_int(cam.width, f"{channel}.width", bad, minimum=0)
        _check_int(cam.height, f"{channel}.height", bad, minimum=0)
        _check_array(cam.intrinsics, (3, 3), f"{channel}.intrinsics", bad)
        _check_array(cam.cam2lidar, (4, 4), f"{channel}.cam2lidar", bad)
    _check_boxes(sample.boxes, bad)


def _check_boxes(b: Boxes, bad) -> None:
    k = len(b.labels) if isinstance(b.labels, list) else -1
    for name in ("labels", "categories", "tokens"):
        values = getattr(b, name)
        if not isinstance(values, list) or len(values) != k or not all(isinstance(v, str) for v in values):
            bad(f"boxes.{name}", f"expected {max(k, 0)} strings, got {values!r}"[:300])
    for name, shape in (("centers", (k, 3)), ("sizes", (k, 3)), ("yaws", (k,))):
        _check_array(getattr(b, name), shape, f"boxes.{name}", bad)
    _check_array(b.velocities, (k, 2), "boxes.velocities", bad, nan_ok=True)
    counts = np.asarray(b.num_lidar_pts)
    if counts.shape != (k,) or not (counts.dtype.kind in "iu" or counts.size == 0):
        bad("boxes.num_lidar_pts", f"expected {k} integers, got {counts.dtype} {counts.shape}")


def _check_int(value, name: str, bad, minimum: int | None = None) -> None:
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok or not -2**63 <= int(value) < 2**63 or (minimum is not None and value < minimum):
        bad(name, f"expected an integer{'' if minimum is None else f' >= {minimum}'}, got {value!r}")


def _check_array(value, shape: tuple, name: str, bad, nan_ok: bool = False) -> None:
    """`value` a real float array of `shape`, finite (or nan, where `nan_ok`: never inf)."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        bad(name, f"expected numbers of shape {shape}: {e}")
    if a.shape != shape:
        bad(name, f"expected shape {shape}, got {a.shape}")
    finite = np.isfinite(a) | np.isnan(a) if nan_ok else np.isfinite(a)
    if not finite.all():
        bad(name, f"{int((~finite).sum())} non-finite values")
