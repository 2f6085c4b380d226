"""The sensor rig: six cameras and a 32-beam LiDAR on the ego, laid out like nuScenes' Renault Zoe.

The ego frame is nuScenes': x forward, y left, z up, origin on the ground. Cameras use the OpenCV optical frame
(x right, y down, z forward); their calibration rotates camera-frame points into the ego frame. LIDAR_TOP is turned
by -90 degrees about z as in nuScenes, so its x axis points to the ego's right and its y axis forward.

Each scene perturbs the nominal mounting by a few millimetres and tenths of a degree (nuScenes calibrates per log);
what the tables store is exactly what the renderer uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sqs.data.geometry import matrix_to_quat, transform

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
LIDAR = "LIDAR_TOP"
NOMINAL_SIZE = (900, 1600)  # (height, width) the intrinsics below are given at

# channel: (x, y, z metres in the ego frame, yaw degrees, fx, cx, cy at 1600x900). CAM_BACK is wider, as in nuScenes.
_CAMERA_MOUNTS = {
    "CAM_FRONT": (1.70, 0.02, 1.51, 0.0, 1266.4, 816.3, 491.5),
    "CAM_FRONT_RIGHT": (1.55, -0.49, 1.50, -55.0, 1260.5, 808.0, 495.3),
    "CAM_BACK_RIGHT": (1.03, -0.48, 1.59, -110.0, 1259.5, 807.8, 501.2),
    "CAM_BACK": (0.03, 0.00, 1.57, 180.0, 809.2, 829.2, 481.8),
    "CAM_BACK_LEFT": (1.05, 0.48, 1.56, 110.0, 1256.7, 792.1, 492.8),
    "CAM_FRONT_LEFT": (1.52, 0.49, 1.51, 55.0, 1272.6, 826.6, 479.8),
}
_LIDAR_MOUNT = (0.94, 0.0, 1.84, -90.0)

# Camera exposure times relative to the LiDAR timestamp (microseconds): the cameras fire in turn as the LiDAR sweeps
# past them, all before the sweep ends (nuScenes' sample timestamp is the LiDAR's).
FIRING_OFFSETS_US = {
    "CAM_FRONT_LEFT": -48_000,
    "CAM_FRONT": -40_000,
    "CAM_FRONT_RIGHT": -32_000,
    "CAM_BACK_RIGHT": -26_000,
    "CAM_BACK": -18_000,
    "CAM_BACK_LEFT": -10_000,
}

# Velodyne HDL-32E: 32 beams evenly from -30.67 to +10.67 degrees; ring 0 is the lowest beam.
LIDAR_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_AZIMUTH_STEPS = 1084
LIDAR_RANGE = (0.5, 100.0)  # metres; returns outside are dropped

# The optical frame of a camera looking along ego +x: its x, y, z axes are ego -y, -z, +x (columns).
_OPTICAL_TO_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Sensor:
    """One calibrated sensor: its pose on the ego (sensor -> ego) and, for a camera, its intrinsics.

    `rotation` (4,) w, x, y, z and `translation` (3,) metres, as calibrated_sensor stores them. `intrinsics` (3, 3)
    pixels at `image_size` (height, width), or None for the LiDAR.
    """

    channel: str
    modality: str
    rotation: tuple[float, float, float, float]
    translation: tuple[float, float, float]
    intrinsics: np.ndarray | None = None
    image_size: tuple[int, int] | None = None

    @property
    def sensor2ego(self) -> np.ndarray:
        """(4, 4) sensor frame -> ego frame."""
        return transform(np.asarray(self.rotation), np.asarray(self.translation))


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _small_rotation(rng: np.random.Generator, degrees: float) -> np.ndarray:
    """A random rotation of at most about `degrees` (Rodrigues' formula)."""
    v = np.deg2rad(rng.uniform(-degrees, degrees, 3))
    angle = np.linalg.norm(v)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]]) / angle
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _calibrated(rng: np.random.Generator, R_nominal: np.ndarray, t_nominal) -> tuple[tuple, tuple]:
    """Perturbed (quaternion, translation), rounded so the stored values are the exact ones used."""
    R = _small_rotation(rng, 0.3) @ R_nominal
    q = matrix_to_quat(R)
    q = np.round(q / np.linalg.norm(q), 12)
    t = np.round(np.asarray(t_nominal) + rng.uniform(-0.01, 0.01, 3), 6)
    return tuple(float(v) for v in q), tuple(float(v) for v in t)


def make_rig(rng: np.random.Generator, image_size: tuple[int, int] = NOMINAL_SIZE) -> dict[str, Sensor]:
    """The six cameras (intrinsics scaled to `image_size` (height, width)) and LIDAR_TOP, by channel.

    The random draws do not depend on `image_size`, so a scene has the same extrinsics at every resolution.
    """
    height, width = image_size
    sx, sy = width / NOMINAL_SIZE[1], height / NOMINAL_SIZE[0]
    rig = {}
    for channel in CAMERAS:
        x, y, z, yaw, f, cx, cy = _CAMERA_MOUNTS[channel]
        rotation, translation = _calibrated(rng, _rot_z(np.deg2rad(yaw)) @ _OPTICAL_TO_FORWARD, (x, y, z))
        K = np.array([[f * sx, 0.0, cx * sx], [0.0, f * sy, cy * sy], [0.0, 0.0, 1.0]])
        rig[channel] = Sensor(channel, "camera", rotation, translation, K, (height, width))
    x, y, z, yaw = _LIDAR_MOUNT
    rotation, translation = _calibrated(rng, _rot_z(np.deg2rad(yaw)), (x, y, z))
    rig[LIDAR] = Sensor(LIDAR, "lidar", rotation, translation)
    return rig


def camera_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(3, height, width) float32 ray directions in the camera frame through pixel centres, scaled to z = 1.

    Pixel (i, j) covers [j, j+1) x [i, i+1) in image coordinates (u right, v down), so its ray passes through
    u = j + 0.5, v = i + 0.5; a hit at t along it has camera-space depth z = t.
    """
    u = np.arange(width, dtype=np.float64) + 0.5
    v = np.arange(height, dtype=np.float64) + 0.5
    return pixel_rays(K, np.stack(np.broadcast_arrays(u[None, :], v[:, None]))).astype(np.float32)


def pixel_rays(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(3, ...) float64 camera-frame rays with z = 1 through image points uv (2, ...) (pixels, u right, v down).

    K must be a pinhole matrix (upper triangular, K[2] = [0, 0, 1]), as nuScenes' camera_intrinsic is.
    """
    uv = np.asarray(uv, dtype=np.float64)
    y = (uv[1] - K[1, 2]) / K[1, 1]
    x = (uv[0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y, np.ones_like(x)])


def lidar_rays() -> np.ndarray:
    """(3, 32, LIDAR_AZIMUTH_STEPS) float32 unit ray directions in the LiDAR frame; rows = rings, columns = azimuths.

    Column j points at azimuth 2 pi j / LIDAR_AZIMUTH_STEPS from the LiDAR's x axis, counter-clockwise.
    """
    el = np.deg2rad(LIDAR_ELEVATIONS_DEG)[:, None]
    az = (2 * np.pi / LIDAR_AZIMUTH_STEPS) * np.arange(LIDAR_AZIMUTH_STEPS)[None, :]
    rays = np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el))
    return np.stack(rays).astype(np.float32)


def rotate(R: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """R (3, 3) applied to channel-first vectors (3, ...), in their dtype."""
    return np.tensordot(R.astype(vectors.dtype), vectors, axes=1)
