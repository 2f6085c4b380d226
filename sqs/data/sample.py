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
