"""nuScenes layout -> one MCAP file per scene, in the layout of foxglove's nuScenes converter (`sqs convert-mcap`).

    convert_dataset(root, out, version=None, cameras=None, chunk_size=1 MiB, sweeps=False) -> summary dict

writes `out/nuscenes-<scene>.mcap` for every scene and `out/splits.json` (scene names by split, as the tables'
`splits.json`; `sqs ingest --format mcap` reads it beside the recordings). Each file holds the scene's keyframes,
and with `sweeps` every camera frame between them (`sweeps/<CHANNEL>/`, reached from each keyframe's camera row by
`prev` back to the previous keyframe, as ingest's nuScenes reader follows them), all protobuf, topics lower-case:

    /tf                              foxglove.FrameTransform  map -> base_link (the ego pose) at every sensor's
                                                              time, base_link -> <sensor> (its calibration)
    /<cam>/camera_info               foxglove.CameraCalibration  K from the tables, R = I, P = [K | 0]
    /<cam>/image_rect_compressed     foxglove.CompressedImage    the JPEG file's bytes
    /lidar_top                       foxglove.PointCloud      the `.pcd.bin` bytes: x, y, z, intensity, ring float32
    /markers/annotations             foxglove.SceneUpdate     one cube per annotation, in the map frame

and two metadata records: `scene-info` (description, name, location, vehicle, date_captured) and `sqs-keyframes`
({LiDAR timestamp in microseconds: sample token}), both before the first message. As the converter does, every
message of a keyframe is logged at the keyframe's LiDAR time while its own `timestamp` field is its sensor's time.
A camera sweep is logged at its own time, with the ego pose at that time, before the keyframe that ends its interval,
so the file stays in time order and a sweep is never taken for a keyframe (it has no annotation update).
The keyframe's annotations come last, so a keyframe whose annotation update is in the file has all its data before
it. A file is written under a temporary name and renamed, so a failed conversion leaves no partial recording.
"""

from __future__ import annotations

import itertools
import json
import os
import time
from collections import Counter
from pathlib import Path

import numpy as np
from mcap_protobuf.writer import Writer

from sqs.data import foxglove as fg
from sqs.data.card import NUSCENES_CAMERAS
from sqs.data.files import MAX_IMAGE_BYTES, read_capped
from sqs.data.ingest import _only_version
from sqs.data.lidar import MAX_SWEEP_BYTES
from sqs.data.nuscenes import CATEGORY_TO_DETECTION, NuScenesTables
from sqs.data.paths import resolve_inside
from sqs.data.sample import BadInputError

DEFAULT_CHUNK_SIZE = 1024 * 1024  # bytes of messages per compressed chunk; a truncated file loses its last chunk
LIDAR = "LIDAR_TOP"


def convert_dataset(root: str | Path, out: str | Path, version: str | None = None, cameras: list[str] | None = None,
                    chunk_size: int = DEFAULT_CHUNK_SIZE, sweeps: bool = False) -> dict:
    """Write one MCAP per scene of `root/version` into `out` (with `sweeps`, the camera sweeps too); returns counts
    per file and topic."""
    started = time.perf_counter()
    if not Path(root).is_dir():
        raise FileNotFoundError(f"{root}: no such dataset folder")
    db = NuScenesTables(root, version or _only_version(root))
    cameras = list(cameras or NUSCENES_CAMERAS)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files, keyframes, splits = {}, 0, {}
    for scene in sorted(db.tables["scene"].values(), key=lambda s: s["name"]):
        path = out / recording_name(scene["name"])
        counts = write_scene(db, scene, path, cameras, chunk_size, sweeps)
        files[path.name] = counts
        keyframes += counts[fg.LIDAR_TOPIC]
        splits.setdefault(db.splits.get(scene["name"], "unknown"), []).append(scene["name"])
    with open(out / "splits.json", "w") as f:
        json.dump(splits, f, indent=1)
    return {"out": str(out), "recordings": len(files), "keyframes": keyframes, "messages": files,
            "seconds": round(time.perf_counter() - started, 3)}


def recording_name(scene: str) -> str:
    return f"nuscenes-{scene}.mcap"


def write_scene(db: NuScenesTables, scene: dict, path: Path, cameras: list[str],
                chunk_size: int = DEFAULT_CHUNK_SIZE, sweeps: bool = False) -> dict[str, int]:
    """One scene's keyframes (and with `sweeps` its camera sweeps) into the MCAP `path`; returns the number of
    messages per topic."""
    samples = _scene_samples(db, scene)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    counts: Counter = Counter()
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f, chunk_size=chunk_size)
            writer.add_metadata(fg.SCENE_INFO, _scene_info(db, scene))
            lidar_times = [db.tables["sample_data"][db.sample_data_of[s["token"]][LIDAR]]["timestamp"] for s in samples]
            writer.add_metadata(fg.KEYFRAMES, {str(int(t)): s["token"] for t, s in zip(lidar_times, samples)})
            for sample in samples:
                messages = _keyframe_messages(db, sample, cameras)
                if sweeps and sample.get("prev"):  # as ingest's nuScenes reader: none before the first keyframe
                    messages = itertools.chain(_sweep_messages(db, sample, cameras), messages)
                for topic, message, log_ns in messages:
                    writer.write_message(topic, message, log_time=log_ns, publish_time=log_ns)
                    counts[topic] += 1
            writer.finish()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return dict(counts)


def _scene_samples(db: NuScenesTables, scene: dict) -> list[dict]:
    """The scene's samples in time order, following `first_sample_token` and `next`."""
    samples, token, seen = [], scene["first_sample_token"], set()
    while token and token not in seen:
        seen.add(token)
        sample = db.get("sample", token, token, f"scene {scene['name']}: sample.next")
        samples.append(sample)
        token = sample.get("next", "")
    return samples


def _scene_info(db: NuScenesTables, scene: dict) -> dict[str, str]:
    log = db.tables["log"].get(scene.get("log_token", ""), {})
    return {"description": scene.get("description", ""), "name": scene["name"], "location": log.get("location", ""),
            "vehicle": log.get("vehicle", ""), "date_captured": log.get("date_captured", "")}


def _keyframe_messages(db: NuScenesTables, sample: dict, cameras: list[str]):
    """(topic, message, log time ns) of one keyframe, in writing order: transforms, cameras, LiDAR, annotations."""
    token = sample["token"]
    data = db.sample_data_of.get(token, {})
    missing = [c for c in [LIDAR, *cameras] if c not in data]
    if missing:
        raise ValueError(f"sample {token}: no keyframe sample_data for {missing}")
    rows = {channel: db.get("sample_data", data[channel], token, f"sample.data.{channel}")
            for channel in [LIDAR, *cameras]}
    log_ns = int(rows[LIDAR]["timestamp"]) * 1000
    ego_times = set()
    for channel, sd in rows.items():
        t_ns = int(sd["timestamp"]) * 1000
        if t_ns not in ego_times:  # two sensors at one instant share one ego pose
            ego_times.add(t_ns)
            pose = db.get("ego_pose", sd["ego_pose_token"], token, f"{channel}.ego_pose_token")
            yield fg.TF_TOPIC, fg.frame_transform(fg.MAP_FRAME, fg.EGO_FRAME, t_ns, pose["translation"],
                                                  pose["rotation"]), log_ns
        cs = db.get("calibrated_sensor", sd["calibrated_sensor_token"], token, f"{channel}.calibrated_sensor_token")
        yield fg.TF_TOPIC, fg.frame_transform(fg.EGO_FRAME, channel.lower(), t_ns, cs["translation"],
                                              cs["rotation"]), log_ns
    for channel in cameras:
        sd = rows[channel]
        t_ns = int(sd["timestamp"]) * 1000
        cs = db.tables["calibrated_sensor"][sd["calibrated_sensor_token"]]
        yield fg.calibration_topic(channel), fg.camera_calibration(np.asarray(cs["camera_intrinsic"]), sd["width"],
                                                                   sd["height"], channel.lower(), t_ns), log_ns
        image = _read_file(db, sd, token, channel)
        yield fg.image_topic(channel), fg.compressed_image(image, "jpeg", channel.lower(), t_ns), log_ns
    raw = _read_file(db, rows[LIDAR], token, LIDAR)
    if len(raw) % fg.LIDAR_POINT.itemsize:
        raise ValueError(f"{rows[LIDAR]['filename']}: {len(raw)} bytes is not a whole number of 20-byte points")
    points = np.frombuffer(raw, dtype=fg.LIDAR_POINT)
    yield fg.LIDAR_TOPIC, fg.point_cloud(points, LIDAR.lower(), log_ns), log_ns
    yield fg.ANNOTATIONS_TOPIC, fg.scene_update(_annotation_entities(db, token, log_ns), log_ns), log_ns


def _sweep_messages(db: NuScenesTables, sample: dict, cameras: list[str]):
    """(topic, message, log time ns) of the camera sweeps before one keyframe, in time order: each frame's ego pose
    and image, logged at its own time; the calibrations are the keyframes' (a camera's does not change)."""
    token = sample["token"]
    frames = []
    for channel in cameras:
        row, seen = db.get("sample_data", db.sample_data_of[token][channel], token, f"sample.data.{channel}"), set()
        while row.get("prev") and row["prev"] not in seen:
            seen.add(row["prev"])
            row = db.get("sample_data", row["prev"], token, f"{channel}.prev")
            if row.get("is_key_frame") is True:
                break
            frames.append((int(row["timestamp"]) * 1000, channel, row))
    for t_ns, channel, sd in sorted(frames, key=lambda f: (f[0], f[1])):
        pose = db.get("ego_pose", sd["ego_pose_token"], token, f"{channel}.ego_pose_token")
        yield fg.TF_TOPIC, fg.frame_transform(fg.MAP_FRAME, fg.EGO_FRAME, t_ns, pose["translation"],
                                              pose["rotation"]), t_ns
        image = _read_file(db, sd, token, channel)
        yield fg.image_topic(channel), fg.compressed_image(image, "jpeg", channel.lower(), t_ns), t_ns


def _read_file(db: NuScenesTables, sd: dict, sample: str, channel: str) -> bytes:
    """A camera image's or a sweep's bytes: a regular file inside the root, under the cap of its kind."""
    try:
        path = resolve_inside(db.root, sd["filename"], sample, f"{channel}.filename")
    except BadInputError as e:
        raise ValueError(str(e)) from None
    cap, what = (MAX_SWEEP_BYTES, "LiDAR sweep") if channel == LIDAR else (MAX_IMAGE_BYTES, "camera image")
    try:
        return read_capped(path, cap, what)
    except ValueError as e:
        raise ValueError(f"{sd['filename']}: {e}") from None


def _annotation_entities(db: NuScenesTables, sample: str, t_ns: int) -> list:
    """One cube per annotation in the map frame: id = instance token (so a box keeps its id across keyframes), and
    metadata category, token (the annotation's) and num_lidar_pts."""
    entities = []
    for ann_token in sorted(db.annotations_of.get(sample, [])):
        ann = db.get("sample_annotation", ann_token, sample, "sample_annotation")
        instance = db.get("instance", ann["instance_token"], sample, f"{ann_token}.instance_token")
        category = db.get("category", instance["category_token"], sample, f"{instance['token']}.category_token")["name"]
        metadata = {"category": category, "token": ann_token, "num_lidar_pts": str(int(ann.get("num_lidar_pts", 0)))}
        entities.append(fg.box_entity(ann["instance_token"], fg.MAP_FRAME, t_ns, ann["translation"], ann["size"],
                                      ann["rotation"], fg.box_colour(CATEGORY_TO_DETECTION.get(category, "")),
                                      metadata))
    return entities
