"""Read mmdetection3d nuScenes info pickles (`info_version` 1.1) into keyframe `Sample`s.

The pickles are untrusted input: they are read with a restricted unpickler that admits only the builtins and
numpy reconstructors that mmdet3d's infos contain (numpy scalars and arrays), never arbitrary classes.
Conventions of the format: `lidar2cam` (4x4) already composes lidar -> ego -> global -> ego at the camera time
-> camera; `cam2img` (3x3); `bbox_3d` = [x, y, z, dx, dy, dz, yaw] in the LiDAR frame with (dx, dy, dz) = (length, width, height) and z at
the box's gravity centre (mmdet3d's dataset wraps them with origin (0.5, 0.5, 0.5); counting the real sample's
LiDAR points inside its boxes reproduces `num_lidar_pts` for 61 of 69 boxes with z as the centre and for 14 with
z as the bottom); timestamps in seconds.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sqs.data.card import NUSCENES_CAMERAS
from sqs.data.geometry import invert
from sqs.data.paths import resolve_inside
from sqs.data.sample import BadInput, BadInputError, Boxes, Camera, Sample

_ALLOWED = {
    ("_codecs", "encode"),  # how protocol-2 pickles spell the bytes of a numpy scalar
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
}


class _InfoUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to unpickle {module}.{name}: not a numpy or builtin value")


def load_infos(path: str | Path) -> dict:
    """The info dict {'metainfo', 'data_list'} of an mmdet3d pickle, read safely."""
    with open(path, "rb") as f:
        try:
            infos = _InfoUnpickler(f).load()
        except (pickle.UnpicklingError, EOFError, ValueError) as e:
            raise ValueError(f"{path}: not a readable mmdet3d info pickle ({e})") from e
    if not isinstance(infos, dict) or "data_list" not in infos:
        raise ValueError(f"{path}: expected an info_version 1.1 dict with 'data_list', got {type(infos).__name__}")
    version = str(infos.get("metainfo", {}).get("info_version", ""))
    if version and not version.startswith("1."):
        raise ValueError(f"{path}: info_version {version} is not supported (expected 1.1)")
    return infos


def read_samples(source: str | Path, occupancy_root: str | Path | None = None,
                 cameras: list[str] | None = None) -> Iterator[Sample | BadInput]:
    """Every entry of the pickle(s) at `source` (a .pkl file or a folder of them) as a `Sample` or a `BadInput`.

    Files are looked up beside the pickle as mmdet3d lays them out (`samples/<CHANNEL>/<name>`) or flat.
    """
    source = Path(source)
    pickles = sorted(source.glob("*.pkl")) if source.is_dir() else [source]
    if not pickles:
        raise FileNotFoundError(f"{source}: no mmdet3d info pickles (*.pkl)")
    for pkl in pickles:
        infos = load_infos(pkl)
        classes = _class_names(infos.get("metainfo", {}))
        split = _split_of(pkl)
        for i, info in enumerate(infos["data_list"]):
            token = str(info.get("token", f"{pkl.name}#{i}"))
            try:
                yield _read_sample(info, token, pkl, split, classes, cameras or NUSCENES_CAMERAS, occupancy_root)
            except BadInputError as e:
                yield e.bad
            except (KeyError, TypeError, ValueError) as e:
                yield BadInput(token, pkl.name, f"data_list[{i}]", f"malformed info entry: {e!r}")


def _class_names(metainfo: dict) -> list[str]:
    categories = metainfo.get("categories", {})
    names = [""] * (max(categories.values()) + 1 if categories else 0)
    for name, index in categories.items():
        names[index] = name
    return names


def _split_of(pkl: Path) -> str:
    stem = pkl.stem.lower()
    for split in ("train", "val", "test"):
        if split in stem.split("_") or stem.endswith(split):
            return split
    return "unknown"


def _locate(root: Path, name: str, channel: str, token: str, field: str) -> str:
    """mmdet3d stores bare file names; the file is under samples/<channel>/ or beside the pickle."""
    for candidate in (f"samples/{channel}/{name}", name):
        path = resolve_inside(root, candidate, token, field)
        if Path(path).exists():
            return path
    return resolve_inside(root, f"samples/{channel}/{name}", token, field)


def _matrix(value, shape, token: str, file: str, field: str) -> np.ndarray:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != shape or not np.isfinite(m).all():
        raise BadInputError(BadInput(token, file, field, f"expected a finite {shape} matrix, got {value!r}"))
    return m


def _read_sample(info: dict, token: str, pkl: Path, split: str, classes: list[str], cameras: list[str],
                 occupancy_root) -> Sample:
    root = pkl.parent
    lidar = info["lidar_points"]
    lidar2ego = _matrix(lidar["lidar2ego"], (4, 4), token, pkl.name, "lidar_points.lidar2ego")
    ego2global = _matrix(info["ego2global"], (4, 4), token, pkl.name, "ego2global")
    cams = []
    for channel in cameras:
        image = info.get("images", {}).get(channel)
        if image is None:
            raise BadInputError(BadInput(token, pkl.name, f"images.{channel}", "camera missing from the info entry"))
        field = f"images.{channel}"
        lidar2cam = _matrix(image["lidar2cam"], (4, 4), token, pkl.name, f"{field}.lidar2cam")
        cams.append(Camera(
            channel=channel,
            path=_locate(root, image["img_path"], channel, token, f"{field}.img_path"),
            timestamp=int(round(float(image["timestamp"]) * 1e6)),
            intrinsics=_matrix(image["cam2img"], (3, 3), token, pkl.name, f"{field}.cam2img"),
            cam2lidar=invert(lidar2cam),
            width=0,  # the info format does not record it; ingest reads it from the image
            height=0,
        ))
    lidar_path = _locate(root, lidar["lidar_path"], "LIDAR_TOP", token, "lidar_points.lidar_path")
    occupancy_path = str(Path(occupancy_root) / (Path(lidar_path).name + ".npy")) if occupancy_root else ""
    return Sample(
        token=token,
        scene=str(info.get("scene_token", "")),
        timestamp=int(round(float(info["timestamp"]) * 1e6)),
        split=split,
        lidar_path=lidar_path,
        lidar2ego=lidar2ego,
        ego2global=ego2global,
        cameras=cams,
        boxes=_boxes(info.get("instances", []), classes),
        occupancy_path=occupancy_path,
    )


def _boxes(instances: list[dict], classes: list[str]) -> Boxes:
    if not instances:
        return Boxes()
    b = np.array([inst["bbox_3d"] for inst in instances], dtype=np.float64).reshape(-1, 7)
    labels = []
    for inst in instances:
        index = int(inst.get("bbox_label_3d", inst.get("bbox_label", -1)))
        labels.append(classes[index] if 0 <= index < len(classes) else "")
    centers = b[:, :3].copy()
    velocities = np.array([inst.get("velocity", [np.nan, np.nan])[:2] for inst in instances], dtype=np.float64)
    return Boxes(
        centers=centers,
        sizes=b[:, [4, 3, 5]],  # (dx, dy, dz) = (l, w, h) -> nuScenes' (w, l, h)
        yaws=b[:, 6].copy(),
        velocities=velocities,
        labels=labels,
        categories=list(labels),  # the info format keeps only the detection class
        num_lidar_pts=np.array([int(inst.get("num_lidar_pts", 0)) for inst in instances], dtype=np.int64),
        tokens=[""] * len(instances),
    )
