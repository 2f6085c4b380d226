"""Read nuScenes v1.0 JSON tables (trainval, mini, test, or a synthetic root) into keyframe `Sample`s.

The devkit is not a dependency (it pins numpy < 2); this reads the same tables and composes the same chain as
`NuScenesExplorer.map_pointcloud_to_image`: camera -> ego at the camera time -> global -> ego at the LiDAR time ->
LiDAR, in float64 (the devkit rounds global coordinates to float32 and is the less exact of the two).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sqs.data.card import NUSCENES_CAMERAS
from sqs.data.geometry import invert, transform
from sqs.data.paths import resolve_inside
from sqs.data.sample import BadInput, BadInputError, Boxes, Camera, Sample

TABLES = [
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
]

# The devkit's `category_to_detection_name` (nuscenes/eval/detection/utils.py).
CATEGORY_TO_DETECTION = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

# Hard-coded in the devkit's utils/splits.py; trainval's 850 names come from `<version>/splits.json` instead.
MINI_SPLITS = {
    "mini_train": ["scene-0061", "scene-0553", "scene-0655", "scene-0757",
                   "scene-0796", "scene-1077", "scene-1094", "scene-1100"],
    "mini_val": ["scene-0103", "scene-0916"],
}

# The devkit's `box_velocity` gives up on annotations further apart than this (seconds).
MAX_VELOCITY_GAP_S = 1.5


class NuScenesTables:
    """The 13 tables of one version, indexed by token, with the devkit's reverse links (sample -> its data)."""

    def __init__(self, root: str | Path, version: str):
        self.root = Path(root)
        self.version = version
        folder = self.root / version
        if not folder.is_dir():
            found = sorted(p.name for p in self.root.glob("v1.0-*"))
            raise FileNotFoundError(f"{folder}: no nuScenes tables for version {version!r} (found {found})")
        self.tables = {name: self._load(folder / f"{name}.json") for name in TABLES}
        self.sample_data_of: dict[str, dict[str, str]] = {}  # sample token -> channel -> keyframe sample_data token
        self.annotations_of: dict[str, list[str]] = {}
        for sd in self.tables["sample_data"].values():
            if sd.get("is_key_frame"):
                channel = self._channel(sd)
                if channel is not None:
                    self.sample_data_of.setdefault(sd["sample_token"], {})[channel] = sd["token"]
        for ann in self.tables["sample_annotation"].values():
            self.annotations_of.setdefault(ann["sample_token"], []).append(ann["token"])
        self.splits = self._splits(folder / "splits.json")

    @staticmethod
    def _load(path: Path) -> dict[str, dict]:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing nuScenes table")
        with open(path) as f:
            rows = json.load(f)
        return {row["token"]: row for row in rows}

    def _channel(self, sd: dict) -> str | None:
        cs = self.tables["calibrated_sensor"].get(sd.get("calibrated_sensor_token", ""))
        sensor = cs and self.tables["sensor"].get(cs.get("sensor_token", ""))
        return sensor["channel"] if sensor else None

    def _splits(self, path: Path) -> dict[str, str]:
        """scene name -> split name, from `splits.json` when present, else the devkit's mini lists."""
        named = MINI_SPLITS
        if path.is_file():
            with open(path) as f:
                named = json.load(f)
        return {scene: split for split, scenes in named.items() for scene in scenes}

    def get(self, table: str, token: str, sample: str, what: str) -> dict:
        """A row by token, or a BadInputError naming the sample and the dangling key."""
        row = self.tables[table].get(token)
        if row is None:
            raise BadInputError(BadInput(sample, f"{self.version}/{table}.json", what,
                                         f"dangling token {token!r}: no such {table}"))
        return row


def read_samples(root: str | Path, version: str, occupancy_root: str | Path | None = None,
                 cameras: list[str] | None = None) -> Iterator[Sample | BadInput]:
    """Every keyframe of `root/version`, in scene order then time order: a `Sample`, or a `BadInput` saying why not."""
    db = NuScenesTables(root, version)
    cameras = cameras or NUSCENES_CAMERAS
    scenes = sorted(db.tables["scene"].values(), key=lambda s: s["name"])
    for scene in scenes:
        token = scene["first_sample_token"]
        seen = set()
        while token and token not in seen:
            seen.add(token)
            try:
                sample = db.get("sample", token, token, "scene.first_sample_token / sample.next")
            except BadInputError as e:
                yield e.bad
                break
            try:
                yield _read_sample(db, sample, scene, cameras, occupancy_root)
            except BadInputError as e:
                yield e.bad
            token = sample.get("next", "")


def _read_sample(db: NuScenesTables, sample: dict, scene: dict, cameras: list[str],
                 occupancy_root: str | Path | None) -> Sample:
    token = sample["token"]
    data = db.sample_data_of.get(token, {})
    missing = [c for c in ["LIDAR_TOP", *cameras] if c not in data]
    if missing:
        raise BadInputError(BadInput(token, f"{db.version}/sample_data.json", "channel",
                                     f"no keyframe sample_data for {missing}"))
    lidar_sd = db.get("sample_data", data["LIDAR_TOP"], token, "sample.data.LIDAR_TOP")
    lidar2ego = _sensor_pose(db, lidar_sd, token)
    ego2global = _ego_pose(db, lidar_sd, token)
    lidar2global = ego2global @ lidar2ego
    global2lidar = invert(lidar2global)
    lidar_path = resolve_inside(db.root, lidar_sd["filename"], token, "sample_data.filename")

    cams = []
    for channel in cameras:
        sd = db.get("sample_data", data[channel], token, f"sample.data.{channel}")
        cs = db.get("calibrated_sensor", sd["calibrated_sensor_token"], token, f"{channel}.calibrated_sensor_token")
        K = np.asarray(cs.get("camera_intrinsic") or [], dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise BadInputError(BadInput(token, f"{db.version}/calibrated_sensor.json", f"{channel}.camera_intrinsic",
                                         f"expected a finite 3x3 matrix, got {cs.get('camera_intrinsic')!r}"))
        cam2global = _ego_pose(db, sd, token) @ _sensor_pose(db, sd, token)
        cams.append(Camera(
            channel=channel,
            path=resolve_inside(db.root, sd["filename"], token, f"{channel}.filename"),
            timestamp=int(sd["timestamp"]),
            intrinsics=K,
            cam2lidar=global2lidar @ cam2global,
            width=int(sd.get("width") or 0),
            height=int(sd.get("height") or 0),
        ))

    occupancy_path = ""
    if occupancy_root:
        occupancy_path = str(Path(occupancy_root) / (Path(lidar_sd["filename"]).name + ".npy"))
    return Sample(
        token=token,
        scene=scene["name"],
        timestamp=int(sample["timestamp"]),
        split=db.splits.get(scene["name"], "unknown"),
        lidar_path=lidar_path,
        lidar2ego=lidar2ego,
        ego2global=ego2global,
        cameras=cams,
        boxes=_boxes(db, token, global2lidar),
        occupancy_path=occupancy_path,
    )


def _finite_pose(row: dict, sample: str, table: str, what: str) -> np.ndarray:
    rotation = np.asarray(row.get("rotation", []), dtype=np.float64)
    translation = np.asarray(row.get("translation", []), dtype=np.float64)
    ok = rotation.shape == (4,) and translation.shape == (3,)
    if not ok or not (np.isfinite(rotation).all() and np.isfinite(translation).all()) or np.linalg.norm(rotation) < 1e-6:
        raise BadInputError(BadInput(sample, f"{table}.json", what,
                                     f"expected finite rotation[4] and translation[3], got "
                                     f"{row.get('rotation')!r}, {row.get('translation')!r}"))
    return transform(rotation, translation)


def _sensor_pose(db: NuScenesTables, sd: dict, sample: str) -> np.ndarray:
    cs = db.get("calibrated_sensor", sd["calibrated_sensor_token"], sample, "sample_data.calibrated_sensor_token")
    return _finite_pose(cs, sample, f"{db.version}/calibrated_sensor", f"{cs['token']}.rotation/translation")


def _ego_pose(db: NuScenesTables, sd: dict, sample: str) -> np.ndarray:
    pose = db.get("ego_pose", sd["ego_pose_token"], sample, "sample_data.ego_pose_token")
    return _finite_pose(pose, sample, f"{db.version}/ego_pose", f"{pose['token']}.rotation/translation")


def _boxes(db: NuScenesTables, sample: str, global2lidar: np.ndarray) -> Boxes:
    rows = [db.get("sample_annotation", t, sample, "sample_annotation") for t in db.annotations_of.get(sample, [])]
    rows.sort(key=lambda r: r["token"])
    if not rows:
        return Boxes()
    centers, yaws, velocities, categories = [], [], [], []
    for ann in rows:
        box2global = _finite_pose(ann, sample, f"{db.version}/sample_annotation", f"{ann['token']}.rotation/translation")
        box2lidar = global2lidar @ box2global
        centers.append(box2lidar[:3, 3])
        yaws.append(np.arctan2(box2lidar[1, 0], box2lidar[0, 0]))
        velocities.append(global2lidar[:2, :2] @ _velocity(db, ann, sample)[:2])
        instance = db.get("instance", ann["instance_token"], sample, f"{ann['token']}.instance_token")
        category = db.get("category", instance["category_token"], sample, f"{instance['token']}.category_token")
        categories.append(category["name"])
    return Boxes(
        centers=np.array(centers),
        sizes=np.array([r["size"] for r in rows], dtype=np.float64),
        yaws=np.array(yaws),
        velocities=np.array(velocities),
        labels=[CATEGORY_TO_DETECTION.get(c, "") for c in categories],
        categories=categories,
        num_lidar_pts=np.array([int(r.get("num_lidar_pts", 0)) for r in rows], dtype=np.int64),
        tokens=[r["token"] for r in rows],
    )


def _velocity(db: NuScenesTables, ann: dict, sample: str) -> np.ndarray:
    """(3,) m/s in the global frame from the neighbouring annotations, as the devkit's `box_velocity`; nan if none."""
    prev = db.tables["sample_annotation"].get(ann.get("prev", ""))
    nxt = db.tables["sample_annotation"].get(ann.get("next", ""))
    first, last = prev or ann, nxt or ann
    if first is last:
        return np.full(3, np.nan)
    t0 = db.get("sample", first["sample_token"], sample, "sample_annotation.sample_token")["timestamp"]
    t1 = db.get("sample", last["sample_token"], sample, "sample_annotation.sample_token")["timestamp"]
    dt = (t1 - t0) * 1e-6
    if dt <= 0 or dt > MAX_VELOCITY_GAP_S * (2 if prev and nxt else 1):
        return np.full(3, np.nan)
    return (np.asarray(last["translation"], float) - np.asarray(first["translation"], float)) / dt
