"""A run's results as one MCAP file for Foxglove (`sqs export-mcap RUN_STAGE_DIR --out FILE.mcap`).

    export_mcap(stage_dir, out) -> summary dict      what a stage folder holds now: an ingest output
    ExportWriter(out)                                the writer later stages call with their arrays

`stage_dir` is an ingest stage's folder (its data in `dataset/`) or a plain `sqs ingest --out` folder. Every sample
becomes one instant, its LiDAR timestamp, with (frames: map -> base_link -> lidar_top -> <cam>):

    /tf                              map -> base_link (ego2global), base_link -> lidar_top (lidar2ego),
                                     lidar_top -> <cam> (cam2lidar, the ego motion to the camera's time included)
    /<cam>/image_rect_compressed     the shard image (JPEG), /<cam>/camera_info its intrinsics
    /<cam>/lidar_depth               the projected LiDAR depth, colour-mapped (PNG; black = no return)
    /markers/annotations             ground-truth boxes in the LiDAR frame (one entity per box, id = its token)
    /occupancy                       occupied voxels as cubes, when the shards hold occupancy

and, from the stages that predict them, through `ExportWriter`'s methods (each takes arrays):

    /<cam>/rendered_rgb, /<cam>/rendered_depth    `rendered(t_ns, cameras, rgb, depth)`
    /gaussians or /gaussians/points               `gaussians(t_ns, means, scales, quats, colors, opacities)`
    /markers/detections                           `detections(t_ns, centers, sizes, yaws, labels, scores)`
    /occupancy/predicted                          `occupancy(t_ns, labels, topic=PREDICTED_OCCUPANCY_TOPIC)`

One timeline per scene: scenes follow each other in time, and a scene that would overlap the one before it (two
runs of one synthetic seed, say) is shifted to start `SCENE_GAP_NS` after it. The `sqs-scenes` metadata record
gives each scene's span and shift, `sqs-export` what was exported.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from mcap_protobuf.writer import Writer

from sqs.data import foxglove as fg
from sqs.data.frame_store import FRAMES_DIR, FrameStore
from sqs.data.shard import open_shard, read_images

INPUT_IMAGE = "image_rect_compressed"
LIDAR_DEPTH = "lidar_depth"
RENDERED_RGB = "rendered_rgb"
RENDERED_DEPTH = "rendered_depth"
LIDAR_FRAME = "lidar_top"
OCCUPANCY_TOPIC = "/occupancy"
PREDICTED_OCCUPANCY_TOPIC = "/occupancy/predicted"
DETECTIONS_TOPIC = "/markers/detections"
GAUSSIANS_TOPIC = "/gaussians"
GAUSSIAN_POINTS_TOPIC = "/gaussians/points"
SCENE_GAP_NS = 1_000_000_000
DATASET_DIR = "dataset"  # where an ingest stage keeps its data (sqs.pipeline.outputs.Dataset.DIR)


def camera_topic(camera: str, suffix: str) -> str:
    return f"/{camera.lower()}/{suffix}"


class ExportWriter:
    """An MCAP being written for Foxglove: every method logs one sample's arrays at `t_ns` (integer ns).

    Arrays are in the sample's frames: cameras (N,) channel names; images (N, H, W, 3) RGB uint8 or float in
    [0, 1]; depth (N, H, W) metres (0 = none); boxes, Gaussians and voxels in the LiDAR frame. The file is
    written under a temporary name and appears at `path` only when `close` succeeds.
    """

    def __init__(self, path: str | Path, chunk_size: int = 4 * 1024 * 1024):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}")
        self._file = open(self._tmp, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size)
        self.counts: Counter = Counter()

    def write(self, topic: str, message, t_ns: int) -> None:
        self._writer.write_message(topic, message, log_time=int(t_ns), publish_time=int(t_ns))
        self.counts[topic] += 1

    def metadata(self, name: str, values: dict) -> None:
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def transforms(self, t_ns: int, cameras: list[str], ego2global: np.ndarray, lidar2ego: np.ndarray,
                   cam2lidar: np.ndarray) -> None:
        """ego2global, lidar2ego (4, 4); cam2lidar (N, 4, 4), as a shard stores them."""
        self.write(fg.TF_TOPIC, fg.matrix_transform(fg.MAP_FRAME, fg.EGO_FRAME, t_ns, ego2global), t_ns)
        self.write(fg.TF_TOPIC, fg.matrix_transform(fg.EGO_FRAME, LIDAR_FRAME, t_ns, lidar2ego), t_ns)
        for camera, T in zip(cameras, cam2lidar):
            self.write(fg.TF_TOPIC, fg.matrix_transform(LIDAR_FRAME, camera.lower(), t_ns, T), t_ns)

    def calibrations(self, t_ns: int, cameras: list[str], intrinsics: np.ndarray, height: int, width: int) -> None:
        """intrinsics (N, 3, 3) pixels of the (height, width) images."""
        for camera, K in zip(cameras, intrinsics):
            self.write(fg.calibration_topic(camera), fg.camera_calibration(K, width, height, camera.lower(), t_ns),
                       t_ns)

    def images(self, t_ns: int, cameras: list[str], images: np.ndarray, suffix: str = INPUT_IMAGE) -> None:
        """images (N, H, W, 3) RGB on `/<cam>/<suffix>` as JPEG."""
        for camera, rgb in zip(cameras, images):
            self.write(camera_topic(camera, suffix), fg.jpeg_image(rgb, camera.lower(), t_ns), t_ns)

    def depths(self, t_ns: int, cameras: list[str], depth: np.ndarray, max_depth: float = 50.0,
               suffix: str = LIDAR_DEPTH) -> None:
        """depth (N, H, W) metres on `/<cam>/<suffix>`, colour-mapped up to `max_depth`."""
        for camera, d in zip(cameras, depth):
            self.write(camera_topic(camera, suffix), fg.depth_image(d, camera.lower(), t_ns, max_depth), t_ns)

    def rendered(self, t_ns: int, cameras: list[str], rgb: np.ndarray, depth: np.ndarray,
                 max_depth: float = 50.0) -> None:
        """A renderer's output: rgb (N, H, W, 3) in [0, 1] and its alpha-blended depth (N, H, W) metres."""
        self.images(t_ns, cameras, rgb, RENDERED_RGB)
        self.depths(t_ns, cameras, depth, max_depth, RENDERED_DEPTH)

    def boxes(self, t_ns: int, centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray, labels: list[str],
              scores: np.ndarray | None = None, ids: list[str] | None = None,
              topic: str = fg.ANNOTATIONS_TOPIC) -> None:
        """K boxes in the LiDAR frame: centers (K, 3), sizes (K, 3) w/l/h, yaws (K,), labels (K,) class names."""
        self.write(topic, fg.boxes_update(np.asarray(centers).reshape(-1, 3), np.asarray(sizes).reshape(-1, 3),
                                          np.asarray(yaws).reshape(-1), list(labels), LIDAR_FRAME, t_ns, scores,
                                          ids), t_ns)

    def detections(self, t_ns: int, centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray, labels: list[str],
                   scores: np.ndarray) -> None:
        """Detected boxes (as `boxes`) with their scores (K,) in [0, 1] on /markers/detections."""
        self.boxes(t_ns, centers, sizes, yaws, labels, scores, topic=DETECTIONS_TOPIC)

    def occupancy(self, t_ns: int, labels: np.ndarray, topic: str = OCCUPANCY_TOPIC) -> None:
        """labels (X, Y, Z) uint8 on SurroundOcc's grid, in the LiDAR frame."""
        self.write(topic, fg.scene_update([fg.occupancy_entity(labels, LIDAR_FRAME, t_ns)], t_ns), t_ns)

    def gaussians(self, t_ns: int, means: np.ndarray, scales: np.ndarray, quats: np.ndarray, colors: np.ndarray,
                  opacities: np.ndarray | None = None, as_points: bool = False) -> None:
        """G Gaussians in the LiDAR frame (see `foxglove.gaussians_entity`): as ellipsoids on /gaussians, or as
        coloured points on /gaussians/points (`as_points`, lighter for tens of thousands)."""
        if as_points:
            self.write(GAUSSIAN_POINTS_TOPIC, fg.gaussians_cloud(means, colors, opacities, LIDAR_FRAME, t_ns), t_ns)
        else:
            entity = fg.gaussians_entity(means, scales, quats, colors, opacities, LIDAR_FRAME, t_ns)
            self.write(GAUSSIANS_TOPIC, fg.scene_update([entity], t_ns), t_ns)

    def close(self) -> dict[str, int]:
        """Finish the file and move it into place; returns the messages written per topic."""
        self._writer.finish()
        self._file.close()
        os.replace(self._tmp, self.path)
        return dict(self.counts)

    def abort(self) -> None:
        self._file.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "ExportWriter":
        return self

    def __exit__(self, kind, error, trace) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()


def find_dataset(stage_dir: str | Path) -> Path:
    """The ingest output inside a stage folder (or the folder itself); ValueError naming what was looked for."""
    stage_dir = Path(stage_dir)
    for candidate in (stage_dir / DATASET_DIR, stage_dir):
        if (candidate / "samples.parquet").is_file() and (candidate / "shards").is_dir():
            return candidate
    synth = (stage_dir / "nuscenes").is_dir()
    hint = " (this is a nuScenes-layout dataset: convert it with `sqs convert-mcap`)" if synth else ""
    raise ValueError(f"{stage_dir}: no ingest output here (expected samples.parquet and shards/, in it or in "
                     f"{DATASET_DIR}/){hint}")


def scene_shifts(spans: dict[str, tuple[int, int]]) -> dict[str, int]:
    """scene -> ns to add to its times so that scenes, in order of their start, never overlap."""
    shifts, end = {}, None
    for scene, (start, stop) in sorted(spans.items(), key=lambda kv: (kv[1][0], kv[0])):
        shift = 0 if end is None or start > end + SCENE_GAP_NS else end + SCENE_GAP_NS - start
        shifts[scene] = shift
        end = stop + shift
    return shifts


def export_mcap(stage_dir: str | Path, out: str | Path) -> dict:
    """Export an ingest output (see the module docstring) to the MCAP file `out`; returns counts per topic."""
    dataset = find_dataset(stage_dir)
    rows = pq.read_table(dataset / "samples.parquet").to_pylist()
    if not rows:
        raise ValueError(f"{dataset}/samples.parquet: no samples to export")
    spans = {}
    for r in rows:
        lo, hi = spans.get(r["scene"], (r["timestamp"] * 1000, r["timestamp"] * 1000))
        spans[r["scene"]] = (min(lo, r["timestamp"] * 1000), max(hi, r["timestamp"] * 1000))
    shifts = scene_shifts(spans)
    rows.sort(key=lambda r: (r["timestamp"] * 1000 + shifts[r["scene"]], r["token"]))
    shards = {}
    with ExportWriter(out) as writer:
        writer.metadata("sqs-export", {"source": str(Path(stage_dir).resolve()), "dataset": str(dataset.resolve()),
                                       "samples": len(rows), "scenes": len(spans)})
        for row in rows:
            if row["shard"] not in shards:
                shards[row["shard"]] = open_shard(dataset / "shards" / row["shard"])
            store = FrameStore(dataset / FRAMES_DIR / row["frames"]) if row.get("frames") else None
            _write_sample(writer, shards[row["shard"]], row, row["timestamp"] * 1000 + shifts[row["scene"]], store)
        writer.metadata("sqs-scenes", {scene: json.dumps({"start_ns": lo + shifts[scene], "end_ns": hi + shifts[scene],
                                                          "shift_ns": shifts[scene]})
                                       for scene, (lo, hi) in spans.items()})
    return {"out": str(out), "samples": len(rows), "scenes": len(spans), "messages": dict(writer.counts)}


def _write_sample(writer: ExportWriter, shard, row: dict, t_ns: int, store: FrameStore | None = None) -> None:
    """One ingested sample: its transforms, images, calibrations, LiDAR depth, boxes and occupancy (`store`: the
    sample's frame store, where its images are)."""
    i = row["row"]
    cameras = list(shard.attrs["cameras"])
    images = store.images(shard["frame_index"][i]) if store is not None else read_images(shard, i)
    height, width = images.shape[1:3]
    writer.transforms(t_ns, cameras, shard["ego2global"][i], shard["lidar2ego"][i], shard["cam2lidar"][i])
    writer.calibrations(t_ns, cameras, shard["intrinsics"][i], height, width)
    writer.images(t_ns, cameras, images)
    writer.depths(t_ns, cameras, shard["depth"][i].astype(np.float32), float(shard.attrs["depth_range"][1]))
    writer.boxes(t_ns, np.array(row["box_center"]), np.array(row["box_size"]), np.array(row["box_yaw"]),
                 row["box_label"], ids=row["box_token"])
    if "occupancy" in shard:
        writer.occupancy(t_ns, shard["occupancy"][i])
