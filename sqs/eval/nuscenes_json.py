"""Detections as a nuScenes results JSON, in the global frame, as the official devkit evaluation reads it.

    {"meta": {"use_camera": true, "use_lidar": false, "use_radar": false, "use_map": false, "use_external": false},
     "results": {sample_token: [{"sample_token", "translation" [3] m, "size" [3] w/l/h m, "rotation" [4] w,x,y,z,
                                 "velocity" [2] m/s, "detection_name", "detection_score", "attribute_name"}, ...]}}

(nuscenes-devkit `eval/detection/data_classes.py::DetectionBox`, `eval/common/loaders.py::load_prediction`.)
Every evaluated sample must have a key, with an empty list when nothing was detected; the devkit asserts that the
set of tokens equals the split's and that no sample has more than 500 boxes.

Frames. The detector works in the sample's LiDAR frame; the devkit compares in the global frame. A box goes
LiDAR -> ego (the sample's `lidar2ego`) -> global (`ego2global`, the ego pose at the LiDAR timestamp), the chain
the devkit's own `lidar_nusc_box_to_global` applies: centre p -> T p, rotation Rz(yaw) -> R Rz(yaw) with
T = ego2global @ lidar2ego and R its rotation, velocity (vx, vy, 0) -> the xy of R (vx, vy, 0). The way back
(`global_to_lidar`) inverts each step exactly, so a round trip returns the LiDAR boxes to float precision.

Attributes. The detector (like SparseBEV) predicts none; each box gets mmdetection3d's default for its class
(`NuScenesDataset.DefaultAttribute` and the speed rule of its `_format_bbox`, which SparseBEV's results go
through): above 0.2 m/s a vehicle is "vehicle.moving" and a bicycle or motorcycle "cycle.with_rider"; a slower
pedestrian is "pedestrian.standing" and a slower bus "vehicle.stopped"; otherwise the class default. Barriers and
traffic cones have no attribute ("").
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from sqs.data.geometry import matrix_to_quat, quat_to_matrix, yaw_of
from sqs.data.sample import DETECTION_CLASSES

META_CAMERA_ONLY = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                    "use_external": False}  # fmt: skip

# nuScenes v1.0 attribute.json (the devkit's ATTRIBUTE_NAMES).
ATTRIBUTE_NAMES = (
    "pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing", "cycle.with_rider",
    "cycle.without_rider", "vehicle.moving", "vehicle.parked", "vehicle.stopped",
)  # fmt: skip

# mmdetection3d `NuScenesDataset.DefaultAttribute`.
DEFAULT_ATTRIBUTE = {
    "car": "vehicle.parked", "pedestrian": "pedestrian.moving", "trailer": "vehicle.parked",
    "truck": "vehicle.parked", "bus": "vehicle.moving", "motorcycle": "cycle.without_rider",
    "construction_vehicle": "vehicle.parked", "bicycle": "cycle.without_rider", "barrier": "", "traffic_cone": "",
}  # fmt: skip
MOVING_SPEED = 0.2  # m/s, mmdetection3d's threshold between moving and not
MAX_BOXES_PER_SAMPLE = 500  # the devkit's detection config (cvpr_2019)
BOX_FIELDS = ("sample_token", "translation", "size", "rotation", "velocity", "detection_name", "detection_score",
              "attribute_name")  # fmt: skip


def default_attribute(name: str, velocity: Sequence[float]) -> str:
    """The attribute mmdetection3d writes for a `name` box moving at `velocity` (vx, vy) m/s."""
    if name not in DEFAULT_ATTRIBUTE:
        raise ValueError(f"detection_name {name!r}: expected one of {DETECTION_CLASSES}")
    moving = math.hypot(float(velocity[0]), float(velocity[1])) > MOVING_SPEED
    if moving and name in ("car", "construction_vehicle", "bus", "truck", "trailer"):
        return "vehicle.moving"
    if moving and name in ("bicycle", "motorcycle"):
        return "cycle.with_rider"
    if not moving and name == "pedestrian":
        return "pedestrian.standing"
    if not moving and name == "bus":
        return "vehicle.stopped"
    return DEFAULT_ATTRIBUTE[name]


def lidar_to_global(centers, yaws, velocities, lidar2ego, ego2global):
    """LiDAR-frame boxes -> global: (translation (K, 3) m, rotation (K, 4) w, x, y, z, velocity (K, 2) m/s).

    centers (K, 3) m, yaws (K,) rad about the LiDAR z, velocities (K, 2) m/s in the LiDAR xy (nan stays nan);
    lidar2ego, ego2global (4, 4). Sizes do not change between frames.
    """
    T = np.asarray(ego2global, np.float64) @ np.asarray(lidar2ego, np.float64)
    R = T[:3, :3]
    centers = np.asarray(centers, np.float64).reshape(-1, 3)
    yaws = np.asarray(yaws, np.float64).reshape(-1)
    velocities = np.asarray(velocities, np.float64).reshape(-1, 2)
    translation = centers @ R.T + T[:3, 3]
    c, s = np.cos(yaws), np.sin(yaws)
    rotation = np.array([matrix_to_quat(R @ np.array([[ci, -si, 0.0], [si, ci, 0.0], [0.0, 0.0, 1.0]]))
                         for ci, si in zip(c, s)]).reshape(-1, 4)  # fmt: skip
    velocity = velocities @ R[:2, :2].T  # the xy of R (vx, vy, 0)
    return translation, rotation, velocity


def global_to_lidar(translation, rotation, velocity, lidar2ego, ego2global):
    """The inverse of `lidar_to_global`: global boxes -> (centers (K, 3), yaws (K,), velocities (K, 2)), LiDAR frame.

    The yaw is that of the box's x axis (its length) seen in the LiDAR frame; the velocity is the LiDAR-frame
    (vx, vy, 0) whose global xy is `velocity` (exact inverse of the forward map).
    """
    T = np.asarray(ego2global, np.float64) @ np.asarray(lidar2ego, np.float64)
    R = T[:3, :3]
    translation = np.asarray(translation, np.float64).reshape(-1, 3)
    velocity = np.asarray(velocity, np.float64).reshape(-1, 2)
    centers = (translation - T[:3, 3]) @ R
    yaws = np.array([yaw_of(R.T @ quat_to_matrix(q)) for q in np.asarray(rotation, np.float64).reshape(-1, 4)])
    velocities = velocity @ np.linalg.inv(R[:2, :2]).T
    return centers, yaws.reshape(-1), velocities


def sample_results(token: str, centers, sizes, yaws, velocities, scores, labels, lidar2ego, ego2global,
                   attributes: Sequence[str] | None = None) -> list[dict]:  # fmt: skip
    """One sample's detections (LiDAR frame) as devkit result boxes (global frame).

    centers (K, 3) m, sizes (K, 3) w/l/h m, yaws (K,) rad, velocities (K, 2) m/s, scores (K,) in [0, 1],
    labels (K,) indices into DETECTION_CLASSES; attributes: K names, default `default_attribute` per box.
    """
    translation, rotation, velocity = lidar_to_global(centers, yaws, velocities, lidar2ego, ego2global)
    sizes = np.asarray(sizes, np.float64).reshape(-1, 3)
    scores = np.asarray(scores, np.float64).reshape(-1)
    labels = np.asarray(labels).reshape(-1)
    boxes = []
    for i in range(len(labels)):
        name = DETECTION_CLASSES[int(labels[i])]
        vel = [float(v) for v in np.nan_to_num(velocity[i])]  # the devkit needs finite prediction velocities
        boxes.append({
            "sample_token": token,
            "translation": [float(v) for v in translation[i]],
            "size": [float(v) for v in sizes[i]],
            "rotation": [float(v) for v in rotation[i]],
            "velocity": vel,
            "detection_name": name,
            "detection_score": float(scores[i]),
            "attribute_name": attributes[i] if attributes is not None else default_attribute(name, vel),
        })  # fmt: skip
    return boxes


def results_document(results: Mapping[str, list[dict]], meta: Mapping | None = None) -> dict:
    """The whole JSON document, checked (`check_results`)."""
    doc = {"meta": dict(META_CAMERA_ONLY if meta is None else meta),
           "results": {k: list(v) for k, v in results.items()}}
    check_results(doc)
    return doc


def write_results(path: str | Path, results: Mapping[str, list[dict]], meta: Mapping | None = None) -> Path:
    """Write the results JSON (checked first); returns its path."""
    path = Path(path)
    doc = results_document(results, meta)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        json.dump(doc, f)
    return path


def read_results(path: str | Path) -> dict:
    """Read and check a results JSON; returns the document."""
    with open(path) as f:
        doc = json.load(f)
    check_results(doc, where=str(path))
    return doc


def check_results(doc: Mapping, sample_tokens: Sequence[str] | None = None,
                  max_boxes_per_sample: int = MAX_BOXES_PER_SAMPLE, where: str = "results") -> None:  # fmt: skip
    """Raise ValueError, naming the sample and the field, wherever the devkit's loader would refuse the document."""
    if "results" not in doc or "meta" not in doc:
        raise ValueError(f"{where}: expected top-level 'meta' and 'results', got {sorted(doc)}")
    missing_meta = [k for k in META_CAMERA_ONLY if k not in doc["meta"]]
    if missing_meta:
        raise ValueError(f"{where}: meta lacks {missing_meta}")
    results = doc["results"]
    if sample_tokens is not None and set(results) != set(sample_tokens):
        lost, extra = set(sample_tokens) - set(results), set(results) - set(sample_tokens)
        raise ValueError(f"{where}: sample tokens differ from the split's: {len(lost)} missing (e.g. "
                         f"{sorted(lost)[:3]}), {len(extra)} extra (e.g. {sorted(extra)[:3]})")  # fmt: skip
    for token, boxes in results.items():
        if len(boxes) > max_boxes_per_sample:
            raise ValueError(f"{where}: sample {token}: {len(boxes)} boxes, the devkit allows {max_boxes_per_sample}")
        for i, box in enumerate(boxes):
            _check_box(box, token, f"{where}: sample {token} box {i}")


def _check_box(box: Mapping, token: str, where: str) -> None:
    lost = [k for k in BOX_FIELDS if k not in box]
    if lost:
        raise ValueError(f"{where}: missing fields {lost}")
    if box["sample_token"] != token:
        raise ValueError(f"{where}: sample_token {box['sample_token']!r} differs from its key")
    for field, n in (("translation", 3), ("size", 3), ("rotation", 4), ("velocity", 2)):
        value = np.asarray(box[field], dtype=np.float64)
        if value.shape != (n,) or (field != "velocity" and not np.isfinite(value).all()):
            raise ValueError(f"{where}: {field} must be {n} finite numbers, got {box[field]!r}")
    if not all(s > 0 for s in box["size"]):
        raise ValueError(f"{where}: size must be positive (w, l, h), got {box['size']!r}")
    if box["detection_name"] not in DETECTION_CLASSES:
        raise ValueError(f"{where}: detection_name {box['detection_name']!r} is not one of {DETECTION_CLASSES}")
    if box["attribute_name"] not in ATTRIBUTE_NAMES and box["attribute_name"] != "":
        raise ValueError(f"{where}: attribute_name {box['attribute_name']!r} is not '' or one of {ATTRIBUTE_NAMES}")
    score = box["detection_score"]
    if not isinstance(score, float) or not math.isfinite(score):
        raise ValueError(f"{where}: detection_score must be a finite float, got {score!r}")
