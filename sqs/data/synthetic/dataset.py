"""`write_dataset`: synthetic scenes written in the nuScenes on-disk layout, with SurroundOcc occupancy.

    <out>/<version>/{13 tables}.json, splits.json
    <out>/maps/<token>.png                                     drivable-area mask per log (0.1 m / pixel)
    <out>/samples/CAM_*/<logfile>__<CHANNEL>__<us>.jpg          RGB renders
    <out>/sweeps/CAM_*/<logfile>__<CHANNEL>__<us>.jpg           with `sweeps`: the camera frames between keyframes
    <out>/samples/LIDAR_TOP/<logfile>__LIDAR_TOP__<us>.pcd.bin  float32 (N, 5): x, y, z, intensity, ring
    <out>/surroundocc/samples/<lidar file name>.npy             (N, 4) int64 [i, j, k, label]
    <out>/sqs_synth.json                                       the generator's parameters, to rebuild scenes

Every sample_data row has its own ego pose. Without `sweeps` only keyframes are written; with it each camera
also writes its 12 Hz sweeps (5 between two keyframes, sqs/data/synthetic/scene.py), non-keyframe sample_data
rows in the camera's prev/next chain, each ray cast at its own time with the actors moved on. The keyframes are
the same either way (same files, same rows, same tokens).

`world` names the world preset (worlds.py): "classic", one street for every scene with filled solids in the
occupancy, or "varied", a street drawn per scene with surface occupancy as SurroundOcc's.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from sqs.data.synthetic import rig as rigs
from sqs.data.synthetic.classes import attribute_name, visibility_token
from sqs.data.synthetic.road import drivable_mask
from sqs.data.synthetic.scene import SWEEPS_PER_INTERVAL, SyntheticScene
from sqs.data.synthetic.tables import (Tables, add_vocabulary, attribute_token, calibrated_sensor_row,
                                       category_token, link, pose_fields, token)
from sqs.data.synthetic.worlds import WORLDS

PARAMS_FILE = "sqs_synth.json"
OCCUPANCY_DIR = "surroundocc/samples"
MAX_THREADS = 4  # cameras render in threads (numpy releases the GIL); each holds a few hundred MB at 1600x900

# num_lidar_pts counts the returns inside an annotated box grown by BOX_MARGIN on its sides and top (a return lies
# exactly on a face, so rounding would otherwise decide) and with its bottom raised by GROUND_MARGIN (so ground
# returns at the box's foot, at the height of its bottom face, are not counted).
BOX_MARGIN = 0.01
GROUND_MARGIN = 0.001


def write_dataset(out: str | os.PathLike, scenes: int = 2, samples_per_scene: int = 4, seed: int = 0,
                  image_size: tuple[int, int] = (900, 1600), version: str = "v1.0-mini",
                  sweeps: bool = False, val_scenes: int = 1, world: str = "classic") -> dict:
    """Generate `scenes` scenes of `samples_per_scene` keyframes into `out`; returns a JSON-able summary.

    The last `val_scenes` scenes are the val split (none with a single scene), the others train. `world` is
    the world preset (worlds.WORLDS).
    `image_size` is (height, width) of every camera; the intrinsics scale with it from nuScenes' 1600 x 900.
    The same arguments give byte-identical files.
    """
    if not 1 <= val_scenes < max(scenes, 2):
        raise ValueError(f"val_scenes={val_scenes}: needs at least 1 and fewer than the {scenes} scenes")
    if scenes < 1 or samples_per_scene < 1:
        raise ValueError(f"need at least one scene and one keyframe, got scenes={scenes}, "
                         f"samples_per_scene={samples_per_scene}")
    if world not in WORLDS:
        raise ValueError(f"world={world!r}: expected one of {WORLDS}")
    started = time.perf_counter()
    root = Path(out)
    tables = Tables()
    add_vocabulary(tables, {**{c: "camera" for c in rigs.CAMERAS}, rigs.LIDAR: "lidar"})
    names = []
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    threads = max(1, min(MAX_THREADS, cores))
    with ThreadPoolExecutor(threads) as pool:
        for index in range(scenes):
            scene = SyntheticScene(seed, index, samples_per_scene, image_size, world)
            SceneWriter(root, scene, tables, pool, sweeps).write()
            names.append(scene.name)
    tables.write(root / version)
    cut = len(names) - val_scenes
    splits = {"train": names[:cut], "val": names[cut:]} if scenes >= 2 else {"train": names, "val": []}
    with open(root / version / "splits.json", "w") as f:
        json.dump(splits, f, indent=1)
    params = {"generator": "sqs.data.synthetic", "seed": seed, "scenes": scenes,
              "samples_per_scene": samples_per_scene, "image_size": list(image_size), "version": version}
    if sweeps:  # only then, so that a dataset without sweeps stays byte-identical to before
        params["sweeps"] = True
    if val_scenes != 1:  # likewise
        params["val_scenes"] = val_scenes
    if world != "classic":  # likewise
        params["world"] = world
    with open(root / PARAMS_FILE, "w") as f:
        json.dump(params, f, indent=1)
    summary = {"root": str(root), "version": version, "scenes": scenes, "keyframes": scenes * samples_per_scene,
               "image_size": list(image_size), "tables": tables.counts(), "splits": splits,
               "seconds": round(time.perf_counter() - started, 3)}
    if world != "classic":
        summary["world"] = world
    if sweeps:
        summary["sweeps"] = tables.counts()["sample_data"] - scenes * samples_per_scene * (len(rigs.CAMERAS) + 1)
    return summary


def sample_token(seed: int, index: int, k: int) -> str:
    """The token of keyframe k of scene `index`."""
    return token("sample", seed, index, k)


def count_in_box(points: np.ndarray, centre, size, yaw: float) -> int:
    """LiDAR returns (N, 3), global frame, inside a box (centre (3,), size (w, l, h), yaw), by num_lidar_pts' rule."""
    w, l, h = size
    p = np.asarray(points) - np.asarray(centre)
    c, s = np.cos(yaw), np.sin(yaw)
    x, y, z = c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]
    inside = ((np.abs(x) <= 0.5 * l + BOX_MARGIN) & (np.abs(y) <= 0.5 * w + BOX_MARGIN)
              & (z > -0.5 * h + GROUND_MARGIN) & (z <= 0.5 * h + BOX_MARGIN))
    return int(np.count_nonzero(inside))


class SceneWriter:
    """Renders, senses and voxelises every keyframe of one scene into `root`, adding its rows to `tables`.

    Rows are added in a fixed order whatever the threads do, so the tables are deterministic.
    """

    def __init__(self, root: Path, scene: SyntheticScene, tables: Tables, pool: ThreadPoolExecutor,
                 sweeps: bool = False):
        self.root, self.scene, self.tables, self.pool, self.sweeps = root, scene, tables, pool, sweeps
        self.key = (scene.seed, scene.index)
        self.scene_token = token("scene", *self.key)
        self.samples: list[dict] = []
        self.sample_data: dict[str, list[dict]] = {channel: [] for channel in scene.rig}
        self.spans = self._annotation_spans()
        self.annotations: dict[int, list[dict]] = {a: [] for a in self.spans}
        self.calibrated: dict[str, str] = {}

    def write(self) -> None:
        log_token = self._log_and_map()
        for channel, sensor in self.scene.rig.items():
            self.calibrated[channel] = self.tables.add("calibrated_sensor", calibrated_sensor_row(self.key, sensor))
        for k in range(self.scene.samples):
            self._keyframe(k)
        link(self.samples)
        for rows in self.sample_data.values():
            link(rows)
        for a, rows in self.annotations.items():
            link(rows)
            self.tables.add("instance", {
                "token": token("instance", *self.key, a),
                "category_token": category_token(self.scene.world.actors[a].category),
                "nbr_annotations": len(rows),
                "first_annotation_token": rows[0]["token"],
                "last_annotation_token": rows[-1]["token"],
            })
        scene = self.scene
        self.tables.add("scene", {
            "token": self.scene_token, "name": scene.name, "log_token": log_token, "nbr_samples": scene.samples,
            "first_sample_token": self.samples[0]["token"], "last_sample_token": self.samples[-1]["token"],
            "description": f"sqs synthetic: seed {scene.seed}, scene {scene.index}, ego {scene.ego_speed:.1f} m/s, "
                           f"curve radius {abs(scene.road.radius):.0f} m, {len(scene.world.actors)} actors",
        })

    def _log_and_map(self) -> str:
        scene = self.scene
        log_token = self.tables.add("log", {"token": token("log", *self.key), "logfile": scene.logfile,
                                            "vehicle": "sqs-zoe", "date_captured": scene.date,
                                            "location": "sqs-synthetic"})
        filename = f"maps/{token('map mask', *self.key)}.png"
        (self.root / "maps").mkdir(parents=True, exist_ok=True)
        _imwrite(self.root / filename, drivable_mask(scene.road, scene.map_s_range(scene.ego_speed * scene.duration)))
        self.tables.add("map", {"token": token("map", *self.key), "log_tokens": [log_token],
                                "category": "semantic_prior", "filename": filename})
        return log_token

    def _annotation_spans(self) -> dict[int, tuple[int, int]]:
        """actor -> (first, last) keyframe it is annotated in: every keyframe from its first to its last in range."""
        spans = {}
        for k in range(self.scene.samples):
            for a in self.scene.annotated_actors(k):
                first, _ = spans.get(a, (k, k))
                spans[a] = (first, k)
        return dict(sorted(spans.items()))

    def _keyframe(self, k: int) -> None:
        sample = {"token": sample_token(*self.key, k), "timestamp": int(self.scene.lidar_us[k]),
                  "scene_token": self.scene_token}
        self.tables.add("sample", sample)
        self.samples.append(sample)
        if self.sweeps and k > 0:
            self._sweeps_before(k, sample["token"])
        n_shapes = len(self.scene.shapes(k)[0])  # freezes the world once, before the threads share it
        cameras = [self.pool.submit(self._camera, k, channel, n_shapes) for channel in rigs.CAMERAS]
        points = self._lidar(k, sample["token"])
        points = points[np.argsort(points[:, 0], kind="stable")]  # by x, so each box looks at a window of them
        visible, covered = np.zeros(n_shapes, dtype=np.int64), np.zeros(n_shapes, dtype=np.int64)
        for channel, job in zip(rigs.CAMERAS, cameras):
            filename, width, height, seen, reached = job.result()
            visible += seen
            covered += reached
            self._sample_data(k, channel, sample["token"], filename, width, height)
        for a, (first, last) in self.spans.items():
            if first <= k <= last:
                row = self._annotation(k, a, sample["token"], points, visible, covered)
                self.tables.add("sample_annotation", row)
                self.annotations[a].append(row)

    def _sweeps_before(self, k: int, sample: str) -> None:
        """Render and record every camera's sweeps between keyframes k - 1 and k (rows in time order)."""
        span = slice((k - 1) * SWEEPS_PER_INTERVAL, k * SWEEPS_PER_INTERVAL)
        times = {channel: [int(t) for t in self.scene.sweep_us(channel)[span]] for channel in rigs.CAMERAS}
        jobs = {(channel, t): self.pool.submit(self._sweep, channel, t) for channel in rigs.CAMERAS
                for t in times[channel]}
        for channel in rigs.CAMERAS:
            for timestamp in times[channel]:
                filename, width, height = jobs[channel, timestamp].result()
                ego_token = self.tables.add("ego_pose", {"token": token("ego_pose", *self.key, "sweep", channel,
                                                                        timestamp),
                                                         "timestamp": timestamp,
                                                         **pose_fields(self.scene.ego_pose(timestamp))})
                row = {"token": token("sample_data", *self.key, "sweep", channel, timestamp), "sample_token": sample,
                       "ego_pose_token": ego_token, "calibrated_sensor_token": self.calibrated[channel],
                       "timestamp": timestamp, "fileformat": "jpg", "is_key_frame": False, "height": height,
                       "width": width, "filename": filename}
                self.tables.add("sample_data", row)
                self.sample_data[channel].append(row)

    def _sweep(self, channel: str, timestamp: int):
        """Render one camera sweep at `timestamp` and write its JPEG; (filename, width, height)."""
        rgb, _, _ = self.scene.render(0, channel, at_us=timestamp)
        filename = f"sweeps/{channel}/{self.scene.logfile}__{channel}__{timestamp}.jpg"
        (self.root / filename).parent.mkdir(parents=True, exist_ok=True)
        _imwrite(self.root / filename, np.ascontiguousarray(rgb[:, :, ::-1]))
        return filename, rgb.shape[1], rgb.shape[0]

    def _file_name(self, k: int, channel: str, extension: str) -> str:
        timestamp = int(self.scene.sensor_us[channel][k])
        return f"samples/{channel}/{self.scene.logfile}__{channel}__{timestamp}.{extension}"

    def _sample_data(self, k: int, channel: str, sample: str, filename: str, width: int, height: int) -> None:
        """A keyframe sample_data row and the ego pose at its own timestamp."""
        timestamp = int(self.scene.sensor_us[channel][k])
        ego_token = self.tables.add("ego_pose", {"token": token("ego_pose", *self.key, k, channel),
                                                 "timestamp": timestamp,
                                                 **pose_fields(self.scene.ego_pose(timestamp))})
        row = {"token": token("sample_data", *self.key, k, channel), "sample_token": sample,
               "ego_pose_token": ego_token, "calibrated_sensor_token": self.calibrated[channel],
               "timestamp": timestamp, "fileformat": "jpg" if filename.endswith(".jpg") else "pcd",
               "is_key_frame": True, "height": height, "width": width, "filename": filename}
        self.tables.add("sample_data", row)
        self.sample_data[channel].append(row)

    def _camera(self, k: int, channel: str, n_shapes: int):
        """Render one camera, write its JPEG; (filename, width, height, visible and covered pixels per shape)."""
        rgb, _, hits = self.scene.render(k, channel)
        filename = self._file_name(k, channel, "jpg")
        (self.root / filename).parent.mkdir(parents=True, exist_ok=True)
        _imwrite(self.root / filename, np.ascontiguousarray(rgb[:, :, ::-1]))  # OpenCV writes BGR
        visible = np.bincount(hits.shape[hits.shape >= 0], minlength=n_shapes)
        return filename, rgb.shape[1], rgb.shape[0], visible, hits.covered

    def _lidar(self, k: int, sample: str) -> np.ndarray:
        """Write keyframe k's sweep and occupancy; returns the sweep's points in the global frame (N, 3)."""
        scene = self.scene
        points, _ = scene.lidar(k)
        filename = self._file_name(k, rigs.LIDAR, "pcd.bin")
        (self.root / filename).parent.mkdir(parents=True, exist_ok=True)
        points.tofile(self.root / filename)
        self._sample_data(k, rigs.LIDAR, sample, filename, 0, 0)

        lidar2global = scene.sensor2global(k, rigs.LIDAR)
        voxels = scene.occupancy(k)
        occupancy_file = self.root / OCCUPANCY_DIR / (Path(filename).name + ".npy")
        occupancy_file.parent.mkdir(parents=True, exist_ok=True)
        np.save(occupancy_file, voxels)
        return points[:, :3].astype(np.float64) @ lidar2global[:3, :3].T + lidar2global[:3, 3]

    def _annotation(self, k: int, a: int, sample: str, points, visible, covered) -> dict:
        """The annotation of actor `a` at keyframe k; `points` (N, 3) global LiDAR returns sorted by x."""
        scene = self.scene
        actor = scene.world.actors[a]
        box = actor.box(scene.road, scene.keyframe_seconds(k))
        shape_index = 1 + len(scene.world.statics) + a
        fraction = visible[shape_index] / covered[shape_index] if covered[shape_index] else 0.0
        yaw = float(np.angle(np.exp(1j * box.yaw)))  # in (-pi, pi], so the quaternion has w >= 0
        reach = np.linalg.norm(actor.size) + BOX_MARGIN  # more than the box's half diagonal
        lo, hi = np.searchsorted(points[:, 0], [box.centre[0] - reach, box.centre[0] + reach])
        attribute = attribute_name(actor.category, abs(actor.speed) > 0.2, actor.parked)
        return {
            "token": token("sample_annotation", *self.key, a, k),
            "sample_token": sample,
            "instance_token": token("instance", *self.key, a),
            "visibility_token": visibility_token(fraction),
            "attribute_tokens": [attribute_token(attribute)] if attribute else [],
            "translation": [float(v) for v in box.centre],
            "size": [float(v) for v in actor.size],
            "rotation": [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))],
            "num_lidar_pts": count_in_box(points[lo:hi], box.centre, actor.size, box.yaw),
            "num_radar_pts": 0,
        }


def _imwrite(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: OpenCV could not write the image")
