"""One synthetic scene: a road, its world, the ego's drive along it, the rig and every sensor's timestamps.

A scene is rebuilt exactly from (seed, index, samples, world): `SyntheticScene(seed, index, samples, world=...)`
draws its street plan from the world preset (worlds.py) and everything else from
`numpy.random.default_rng([seed, index])`, so a written dataset can be re-rendered, e.g. for exact depth.

Time. Keyframe k's LiDAR fires at `lidar_us[k]` (about 0.5 s apart) and its cameras tens of milliseconds earlier
(rig.FIRING_OFFSETS_US). The ego moves continuously (each sensor sees it from its own pose), while the rest of the
world is frozen at the keyframe's LiDAR time for all of that keyframe's sensors: only ego motion separates a
camera's view from the LiDAR's, so LiDAR returns and camera depth agree exactly through the nuScenes transform chain.
Actors move between keyframes.

Sweeps. With camera sweeps (`sweep_us`), each camera also fires 5 times between consecutive keyframes, evenly
spaced between its own keyframe exposures (12 Hz at the 2 Hz keyframes, as nuScenes' cameras); a sweep sees the
world frozen at its own timestamp (actors moved on), from the ego pose at that timestamp (`render_at`).
"""

from __future__ import annotations

import threading
from datetime import datetime, timezone
from functools import lru_cache

import numpy as np

from sqs.data.geometry import invert
from sqs.data.synthetic import layout, occupancy_labels, rig as rigs
from sqs.data.synthetic import road as roads
from sqs.data.synthetic.raycast import Hits, camera_select, cast, groups, lidar_select, points_select
from sqs.data.synthetic.shading import albedo, camera_pixels, ground_albedo, lidar_intensity
from sqs.data.synthetic.worlds import street_plan

KEYFRAME_INTERVAL_US = 500_000
ANNOTATION_RANGE = 60.0  # metres from the ego (xy) within which actors are annotated
EPOCH_US = 1_532_400_000_000_000  # July 2018, like nuScenes' logs
MIN_RADIUS = 150.0  # metres: the tightest curve
SWEEPS_PER_INTERVAL = 5  # camera sweeps between two keyframes: 12 Hz cameras, 2 Hz keyframes
RAY_CACHE = 8  # camera ray grids kept per scene (the six cameras and a couple of others)


class SyntheticScene:
    """The scene `index` of the dataset of `seed`, with `samples` keyframes, rendered at `image_size` (H, W), in
    the world preset `world` (worlds.WORLDS)."""

    def __init__(self, seed: int, index: int, samples: int, image_size: tuple[int, int] = rigs.NOMINAL_SIZE,
                 world: str = "classic"):
        if samples < 1:
            raise ValueError(f"a scene needs at least one keyframe, got samples={samples}")
        self.seed, self.index, self.samples = seed, index, samples
        self.image_size = tuple(int(v) for v in image_size)
        self.plan = street_plan(world, seed, index)
        rng = np.random.default_rng([seed, index])
        self.rig = rigs.make_rig(rng, self.image_size)
        self.ego_speed = float(rng.uniform(5.0, 10.0))  # m/s
        self.duration = (samples - 1) * KEYFRAME_INTERVAL_US * 1e-6 + 0.1  # seconds, with the last keyframe's slack
        path = self.ego_speed * self.duration
        self.road = self._make_road(rng, path)
        statics, screens = layout.make_statics(rng, self.road, path, self.plan)
        self.world = layout.World(self.road, statics, layout.make_actors(rng, self.ego_speed, self.duration, self.plan),
                                  layout.new_salt(rng), screens)
        self.lidar_us, self.sensor_us = self._make_timestamps(rng)
        azimuth, elevation = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(30.0, 60.0))
        self.sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                             np.sin(elevation)])
        self.name = f"scene-{index + 1:04d}"
        start = datetime.fromtimestamp(self.lidar_us[0] // 1_000_000, tz=timezone.utc)
        self.logfile = f"sqs{seed % 1000:03d}-{start:%Y-%m-%d-%H-%M-%S}+0000"
        self.date = f"{start:%Y-%m-%d}"
        self._lidar_rays = rigs.lidar_rays()
        self._camera_rays = {}  # (K bytes, H, W) -> camera-frame rays and their lengths
        self._camera_rays_lock = threading.Lock()
        self._world_at = lru_cache(maxsize=2)(self.world.shapes_at)

    # --- construction -------------------------------------------------------------------------------------------

    def _make_road(self, rng: np.random.Generator, path: float) -> roads.Road:
        """An arc of a radius in the plan's range (classic: a gentle one, 150 to 600+ m), of the plan's
        cross-section; it starts where the map mask of its drivable band lies at small positive coordinates."""
        reach = path + layout.STATIC_RANGE + 12.0 * self.duration + layout.ACTOR_RANGE
        shortest = max(MIN_RADIUS, reach / 2.5)  # keeps every s well within half a circle
        lo, hi = self.plan.radius
        radius = rng.uniform(max(lo, shortest), max(hi, 2 * shortest)) * rng.choice([-1.0, 1.0])
        section = self.plan.section
        draft = roads.Road((0.0, 0.0), float(rng.uniform(-np.pi, np.pi)), float(1.0 / radius), section)
        s = np.linspace(*self.map_s_range(path), 256)
        band = np.concatenate([draft.to_global(s, -section.road_half), draft.to_global(s, section.road_half)])
        start = -band.min(axis=0) + rng.uniform(20.0, 80.0, 2)
        return roads.Road((float(start[0]), float(start[1])), draft.start_heading, draft.curvature, section)

    @staticmethod
    def map_s_range(path: float) -> tuple[float, float]:
        """The arc-length range the map mask covers: the ego's path and the static world around it."""
        return -layout.STATIC_RANGE, path + layout.STATIC_RANGE

    def _make_timestamps(self, rng: np.random.Generator):
        """LiDAR timestamps (K,) and, per camera channel, (K,) exposure timestamps, integer microseconds."""
        t0 = EPOCH_US + self.index * 1_000_000_000 + int(rng.integers(0, 100_000_000))
        jitter = rng.integers(-2_000, 2_000, self.samples)
        jitter[0] = 0
        lidar = t0 + KEYFRAME_INTERVAL_US * np.arange(self.samples, dtype=np.int64) + jitter
        sensors = {rigs.LIDAR: lidar}
        for channel in rigs.CAMERAS:
            sensors[channel] = lidar + rigs.FIRING_OFFSETS_US[channel] + rng.integers(-500, 500, self.samples)
        return lidar, sensors

    # --- poses ----------------------------------------------------------------------------------------------------

    def seconds(self, timestamp_us: int) -> float:
        """Scene time in seconds: 0 at the first keyframe's LiDAR timestamp."""
        return (int(timestamp_us) - int(self.lidar_us[0])) * 1e-6

    def ego_pose(self, timestamp_us: int) -> np.ndarray:
        """(4, 4) ego -> global at a timestamp: the ego drives in its lane at constant speed, z = 0."""
        s = self.ego_speed * self.seconds(timestamp_us)
        x, y = self.road.to_global(s, self.plan.ego_lane)
        yaw = float(self.road.heading(s))
        c, si = np.cos(yaw), np.sin(yaw)
        T = np.eye(4)
        T[:2, :2] = [[c, -si], [si, c]]
        T[:2, 3] = x, y
        return T

    def sensor2global(self, k: int, channel: str) -> np.ndarray:
        """(4, 4) sensor -> global for keyframe k: the ego pose at that sensor's timestamp, then its calibration."""
        return self.ego_pose(self.sensor_us[channel][k]) @ self.rig[channel].sensor2ego

    def keyframe_seconds(self, k: int) -> float:
        """Scene time of keyframe k, the time its world is frozen at."""
        return self.seconds(self.lidar_us[k])

    def shapes(self, k: int, at_us: int | None = None):
        """(shapes, materials, actor index per shape or -1) of the world frozen at keyframe k (or at `at_us`)."""
        return self._world_at(self.keyframe_seconds(k) if at_us is None else self.seconds(at_us))

    def sweep_us(self, channel: str) -> np.ndarray:
        """(S,) int64 timestamps of `channel`'s sweeps: SWEEPS_PER_INTERVAL evenly between each two keyframes."""
        t = self.sensor_us[channel].astype(np.int64)
        j = np.arange(1, SWEEPS_PER_INTERVAL + 1)
        gaps = t[:-1, None] + (t[1:, None] - t[:-1, None]) * j // (SWEEPS_PER_INTERVAL + 1)
        return gaps.reshape(-1)

    def camera2global_at(self, channel: str, timestamp_us: int) -> np.ndarray:
        """(4, 4) camera -> global at any timestamp: the ego pose then, then the camera's calibration."""
        return self.ego_pose(timestamp_us) @ self.rig[channel].sensor2ego

    # --- cameras --------------------------------------------------------------------------------------------------

    def cast_camera(self, k: int, cam2global: np.ndarray, K: np.ndarray, height: int, width: int,
                    at_us: int | None = None):
        """Ray-cast keyframe k's world (or the world at `at_us`) through every pixel: (Hits, (3, H, W) float32
        global ray directions)."""
        dirs = rigs.rotate(cam2global[:3, :3], self._rays(K, height, width)[0])
        shapes = self.shapes(k, at_us)[0]
        return cast(shapes, cam2global[:3, 3], dirs, camera_select(invert(cam2global), K, height, width)), dirs

    def _rays(self, K: np.ndarray, height: int, width: int):
        """Camera-frame pixel rays (3, H, W) and their lengths (H, W), cached for the last few cameras."""
        key = (K.tobytes(), height, width)
        with self._camera_rays_lock:  # cameras render in threads
            if key not in self._camera_rays:
                if len(self._camera_rays) >= RAY_CACHE:
                    self._camera_rays.pop(next(iter(self._camera_rays)))
                rays = rigs.camera_rays(K, height, width)
                self._camera_rays[key] = rays, np.sqrt((rays * rays).sum(axis=0))
            return self._camera_rays[key]

    def depth_image(self, k: int, cam2global: np.ndarray, K: np.ndarray, height: int, width: int,
                    at_us: int | None = None) -> np.ndarray:
        """(height, width) float32 exact camera-space depth z (metres) of keyframe k's world; 0 where sky.

        `cam2global` (4, 4) maps OpenCV camera-frame points to the global frame; `K` (3, 3) is in pixels of this
        image; pixel (i, j) is the ray through u = j + 0.5, v = i + 0.5.
        """
        hits, _ = self.cast_camera(k, cam2global, K, height, width, at_us)
        return np.where(np.isfinite(hits.t), hits.t, 0.0).astype(np.float32)

    def depth_at(self, k: int, cam2global: np.ndarray, K: np.ndarray, uv: np.ndarray,
                 at_us: int | None = None) -> np.ndarray:
        """(N,) float64 exact camera-space depth (metres) along the rays through image points uv (N, 2); 0 = sky."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        dirs = rigs.rotate(cam2global[:3, :3], rigs.pixel_rays(K, uv.T))[:, :, None]  # an (N, 1) grid
        hits = cast(self.shapes(k, at_us)[0], cam2global[:3, 3], dirs, points_select(invert(cam2global), K, uv))
        return np.where(np.isfinite(hits.t[:, 0]), hits.t[:, 0], 0.0)

    def render(self, k: int, channel: str, at_us: int | None = None):
        """Keyframe k as `channel` sees it: ((H, W, 3) uint8 RGB, (H, W) float32 depth (0 = sky), Hits).

        With `at_us`, the camera's frame at that timestamp instead (a sweep: the world and the ego both then).
        """
        sensor = self.rig[channel]
        height, width = sensor.image_size
        cam2global = self.sensor2global(k, channel) if at_us is None else self.camera2global_at(channel, at_us)
        hits, dirs = self.cast_camera(k, cam2global, sensor.intrinsics, height, width, at_us)
        dirs = dirs.reshape(3, -1)
        albedo_rgb, normals, _ = self._surfaces(k, cam2global[:3, 3], dirs, hits, at_us)
        distance = hits.t.ravel() * self._rays(sensor.intrinsics, height, width)[1].ravel()
        image = camera_pixels(albedo_rgb, normals, distance, dirs, self.sun).reshape(height, width, 3)
        depth = np.where(np.isfinite(hits.t), hits.t, 0.0).astype(np.float32)
        return image, depth, hits

    def _surfaces(self, k: int, origin: np.ndarray, dirs: np.ndarray, hits: Hits, at_us: int | None = None):
        """What the rays hit: (3, N) float32 albedo, (3, N) float32 normals, (N,) float32 LiDAR reflectivity.

        `dirs` (3, N) float32 global ray directions from `origin` (3,), `hits` their casting; zeros where no hit.
        """
        shapes, materials, _ = self.shapes(k, at_us)
        n = dirs.shape[1]
        albedo_rgb = np.zeros((3, n), dtype=np.float32)
        normals = np.zeros((3, n), dtype=np.float32)
        reflectivity = np.zeros(n, dtype=np.float32)
        t = hits.t.ravel()
        for i, px in groups(hits.shape):
            local = shapes[i].local(t[px] * dirs[:, px], origin)  # float32, in the shape's frame
            if materials[i] is None:
                albedo_rgb[:, px], reflectivity[px] = ground_albedo(self.road, local, self.world.ground_salt)
            else:
                albedo_rgb[:, px] = albedo(materials[i], local)
                reflectivity[px] = materials[i].reflectivity
            normals[:, px] = shapes[i].normal(local)
        return albedo_rgb, normals, reflectivity

    # --- LiDAR ----------------------------------------------------------------------------------------------------

    def lidar(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Keyframe k's LiDAR sweep: (N, 5) float32 x, y, z (LiDAR frame, metres), intensity, ring; (N,) shape index.

        Points are ordered by azimuth, then ring (0 = lowest beam); rays with no return within rig.LIDAR_RANGE are
        dropped. The sweep is instantaneous at the LiDAR timestamp.
        """
        lidar2global = self.sensor2global(k, rigs.LIDAR)
        rays = self._lidar_rays
        dirs = rigs.rotate(lidar2global[:3, :3], rays)
        select = lidar_select(invert(lidar2global), rays.shape[2])
        hits = cast(self.shapes(k)[0], lidar2global[:3, 3], dirs, select)
        d = dirs.reshape(3, -1)
        _, normals, reflectivity = self._surfaces(k, lidar2global[:3, 3], d, hits)
        intensity = lidar_intensity(reflectivity, normals, d).reshape(hits.t.shape)
        ring = np.broadcast_to(np.arange(rays.shape[1])[:, None], hits.t.shape)
        near, far = rigs.LIDAR_RANGE
        keep = ((hits.t >= near) & (hits.t <= far)).T  # (azimuth, ring): azimuth-major order
        xyz = rays.transpose(0, 2, 1)[:, keep].astype(np.float64) * hits.t.T[keep]
        points = np.stack([xyz[0], xyz[1], xyz[2], intensity.T[keep], ring.T[keep]], axis=1)
        return points.astype(np.float32), hits.shape.T[keep].astype(np.int64)

    def occupancy(self, k: int) -> np.ndarray:
        """(N, 4) int64 [i, j, k, label] SurroundOcc occupancy of keyframe k in its LiDAR frame, by the world's
        label rule (occupancy_labels.py); needs no rendering."""
        shapes, materials, _ = self.shapes(k)
        return occupancy_labels.voxelise(shapes[1:], [m.label for m in materials[1:]], self.road,
                                         self.sensor2global(k, rigs.LIDAR), surfaces=self.plan.surfaces,
                                         screens=self.world.screens)

    # --- annotations ----------------------------------------------------------------------------------------------

    def annotated_actors(self, k: int) -> list[int]:
        """Indices of the actors within ANNOTATION_RANGE (xy) of the ego at keyframe k's LiDAR time."""
        ego = self.ego_pose(self.lidar_us[k])[:2, 3]
        t = self.keyframe_seconds(k)
        near = []
        for a, actor in enumerate(self.world.actors):
            centre = actor.box(self.road, t).centre
            if np.hypot(centre[0] - ego[0], centre[1] - ego[1]) <= ANNOTATION_RANGE:
                near.append(a)
        return near
