"""Read mmdetection3d nuScenes info pickles (`info_version` 1.1) into keyframe `Sample`s.

The pickles are untrusted input: `sqs.data.safe_pickle` reads them without importing or calling anything the file
names, building only plain containers, numbers, strings and numeric numpy values. A pickle it refuses, or cannot
read, is one quarantine record (sample "", the pickle's name, field "") when it is one of several in a folder; the
other pickles still ingest. Only a source of one pickle that cannot be read ends the run (`ValueError`), and so
does a folder none of whose pickles can be read.

Every field used is validated per entry (types, shapes, finite values, index ranges); any failure, expected or not,
quarantines that entry with the pickle's name and the field (`data_list[3].instances[2].bbox_3d`).
`metainfo.categories` must map each class name to a distinct index 0..n-1 (as mmdet3d writes it from its class
list); any other table refuses the pickle, since its labels could not be read. `bbox_label_3d = -1` is how
mmdet3d's converters (tools/dataset_converters/update_infos_to_v2.py) mark a box whose category is not one of the
classes: such a box is kept with the empty class name, which is what `Boxes.labels` uses for a category with no
detection class (as the nuScenes tables reader does); any other index outside the table quarantines the entry.

Conventions of the format: `lidar2cam` (4x4) already composes lidar -> ego -> global -> ego at the camera time
-> camera; `cam2img` (3x3); `bbox_3d` = [x, y, z, dx, dy, dz, yaw] in the LiDAR frame with (dx, dy, dz) = (length, width, height) and z at
the box's gravity centre (mmdet3d's dataset wraps them with origin (0.5, 0.5, 0.5); counting the real sample's
LiDAR points inside its boxes reproduces `num_lidar_pts` for 61 of 69 boxes with z as the centre and for 14 with
z as the bottom); timestamps in seconds.

Camera sweeps, read with `sweeps` where an entry has them, follow SparseBEV's info files (MCG-NJU/SparseBEV
`gen_sweep_info.py`): `sweeps` is a list, nearest first, of the camera frames between this keyframe and the one
before, each a dict of channel -> {`data_path`, `timestamp` (integer microseconds, the sample_data's),
`sensor2global_rotation` (3x3, applied to row vectors: global = p @ R + t, so the camera -> global rotation is its
transpose), `sensor2global_translation` (3), `cam_intrinsic` (3x3)}. A sweep entry that cannot be used ends that
camera's sweeps and is noted on the sample (quarantined as a skipped sweep); the keyframe is kept.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sqs.data import safe_pickle
from sqs.data.card import NUSCENES_CAMERAS
from sqs.data.geometry import invert
from sqs.data.paths import resolve_inside
from sqs.data.safe_pickle import DEFAULT_LIMITS, PickleLimits
from sqs.data.sample import BadInput, BadInputError, Boxes, Camera, Sample

_MAX_SECONDS = 2**63 / 1e6  # timestamps become int64 microseconds


def load_infos(path: str | Path, limits: PickleLimits = DEFAULT_LIMITS) -> dict:
    """The info dict {'metainfo', 'data_list'} of an mmdet3d pickle, read safely; `ValueError` naming the file."""
    try:
        infos = safe_pickle.load(path, limits)
    except OSError as e:
        raise ValueError(f"{path}: cannot read the info pickle ({e.strerror or e})") from None
    if not isinstance(infos, dict) or not isinstance(infos.get("data_list"), list):
        raise ValueError(f"{path}: expected an info_version 1.1 dict with a 'data_list' list, "
                         f"got {type(infos).__name__}")
    metainfo = infos.get("metainfo", {})
    if not isinstance(metainfo, dict):
        raise ValueError(f"{path}: metainfo is a {type(metainfo).__name__}, not a dict")
    version = str(metainfo.get("info_version", ""))
    if version and not version.startswith("1."):
        raise ValueError(f"{path}: info_version {version} is not supported (expected 1.1)")
    return infos


def read_samples(source: str | Path, occupancy_root: str | Path | None = None,
                 cameras: list[str] | None = None, sweeps: bool = False) -> Iterator[Sample | BadInput]:
    """Every entry of the pickle(s) at `source` (a .pkl file or a folder of them) as a `Sample` or a `BadInput`.

    Files are looked up beside the pickle as mmdet3d lays them out (`samples/<CHANNEL>/<name>`) or flat.
    """
    source = Path(source)
    pickles = sorted(source.glob("*.pkl")) if source.is_dir() else [source]
    if not pickles:
        raise FileNotFoundError(f"{source}: no mmdet3d info pickles (*.pkl)")
    refused = []
    for pkl in pickles:
        try:
            infos = load_infos(pkl)
            classes = _class_names(infos.get("metainfo", {}), pkl)
        except ValueError as e:
            if len(pickles) == 1:
                raise
            refused.append(e)
            yield BadInput("", pkl.name, "", str(e))
            continue
        split = _split_of(pkl)
        for i, info in enumerate(infos["data_list"]):
            yield _entry(info, i, pkl, split, classes, cameras or NUSCENES_CAMERAS, occupancy_root, sweeps)
    if len(refused) == len(pickles):
        raise ValueError(f"{source}: none of its {len(pickles)} info pickles can be read; the first: {refused[0]}")


def _entry(info, i: int, pkl: Path, split: str, classes: list[str], cameras: list[str],
           occupancy_root, sweeps: bool = False) -> Sample | BadInput:
    """One entry as a Sample, or the BadInput that quarantines it (whatever went wrong converting it)."""
    token = info.get("token") if isinstance(info, dict) else None
    name = token if isinstance(token, str) and token else f"{pkl.name}#{i}"
    at = _At(name, pkl.name, f"data_list[{i}]")
    try:
        if not isinstance(info, dict):
            at.bad("", f"info entry is a {type(info).__name__}, not a dict")
        if not isinstance(token, str) or not token:
            at.bad("token", f"expected a non-empty string, got {_short(token)}")
        sample = _read_sample(info, at, pkl, split, classes, cameras, occupancy_root)
        if sweeps:
            _add_sweeps(sample, info.get("sweeps", []), at, pkl.parent)
        return sample
    except BadInputError as e:
        return e.bad
    except Exception as e:  # anything else a hostile entry can provoke still costs only this entry
        return BadInput(name, pkl.name, at.prefix, f"malformed info entry: {e!r}")


def _class_names(metainfo: dict, pkl: Path) -> list[str]:
    """The class table: `categories` must map names to the distinct indices 0..n-1 (see the module)."""
    categories = metainfo.get("categories", {})
    if not isinstance(categories, dict):
        raise ValueError(f"{pkl}: metainfo.categories is a {type(categories).__name__}, not a dict")
    names = [""] * len(categories)
    for name, index in categories.items():
        if (not isinstance(name, str) or not name or not _is_int(index) or not 0 <= index < len(categories)
                or names[index]):
            raise ValueError(f"{pkl}: metainfo.categories[{_short(name)}] = {_short(index)}: expected one distinct "
                             f"index 0..{len(categories) - 1} per class name")
        names[int(index)] = name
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


class _At:
    """Where in an info entry a value comes from; `bad` raises the BadInputError that quarantines the entry."""

    def __init__(self, sample: str, file: str, prefix: str):
        self.sample, self.file, self.prefix = sample, file, prefix

    def bad(self, field: str, reason: str):
        path = f"{self.prefix}.{field}" if field else self.prefix
        raise BadInputError(BadInput(self.sample, self.file, path, reason))

    def get(self, d, key: str, field: str):
        if not isinstance(d, dict):
            self.bad(field.rsplit(".", 1)[0] if "." in field else "", f"expected a dict, got {_short(d)}")
        if key not in d:
            self.bad(field, "missing")
        return d[key]

    def string(self, value, field: str) -> str:
        if not isinstance(value, str) or not value:
            self.bad(field, f"expected a non-empty string, got {_short(value)}")
        return value

    def seconds(self, value, field: str) -> int:
        """A timestamp in seconds as integer microseconds."""
        if not _is_real(value) or not 0 <= float(value) < _MAX_SECONDS:
            self.bad(field, f"expected a finite timestamp in seconds, got {_short(value)}")
        return int(round(float(value) * 1e6))

    def matrix(self, value, shape: tuple[int, ...], field: str, finite: bool = True) -> np.ndarray:
        m = _numbers(value)
        if m is None or m.shape != shape or not (np.isfinite(m) if finite else ~np.isinf(m)).all():
            what = "finite" if finite else "non-infinite"
            self.bad(field, f"expected {shape} {what} numbers, got {_short(value)}")
        return m


def _numbers(value) -> np.ndarray | None:
    """`value` (nested lists of numbers or a numeric array) as float64, or None if it is anything else."""
    if isinstance(value, np.ndarray):
        return value.astype(np.float64) if value.dtype.kind in "biuf" else None
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        return None
    flat = value if isinstance(value, list) else [value]
    while flat and isinstance(flat[0], list):  # np.array turns "1.5" and True into numbers; an info file never
        flat = [x for row in flat for x in row]  # holds those, so a string or bool means a damaged entry
    if any(isinstance(x, (str, bytes, bool, np.bool_)) for x in flat):
        return None
    return m


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value) -> bool:
    return (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
            and bool(np.isfinite(value)))


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _read_sample(info: dict, at: _At, pkl: Path, split: str, classes: list[str], cameras: list[str],
                 occupancy_root) -> Sample:
    root = pkl.parent
    token = at.sample
    lidar = at.get(info, "lidar_points", "lidar_points")
    lidar2ego = at.matrix(at.get(lidar, "lidar2ego", "lidar_points.lidar2ego"), (4, 4), "lidar_points.lidar2ego")
    ego2global = at.matrix(at.get(info, "ego2global", "ego2global"), (4, 4), "ego2global")
    images = at.get(info, "images", "images")
    if not isinstance(images, dict):
        at.bad("images", f"expected a dict of cameras, got {_short(images)}")
    cams = []
    for channel in cameras:
        field = f"images.{channel}"
        image = images.get(channel)
        if image is None:
            at.bad(field, "camera missing from the info entry")
        lidar2cam = at.matrix(at.get(image, "lidar2cam", f"{field}.lidar2cam"), (4, 4), f"{field}.lidar2cam")
        img_path = at.string(at.get(image, "img_path", f"{field}.img_path"), f"{field}.img_path")
        cams.append(Camera(
            channel=channel,
            path=_locate(root, img_path, channel, token, f"{at.prefix}.{field}.img_path"),
            timestamp=at.seconds(at.get(image, "timestamp", f"{field}.timestamp"), f"{field}.timestamp"),
            intrinsics=at.matrix(at.get(image, "cam2img", f"{field}.cam2img"), (3, 3), f"{field}.cam2img"),
            cam2lidar=invert(lidar2cam),
            width=0,  # the info format does not record it; ingest reads it from the image
            height=0,
        ))
    lidar_name = at.string(at.get(lidar, "lidar_path", "lidar_points.lidar_path"), "lidar_points.lidar_path")
    lidar_path = _locate(root, lidar_name, "LIDAR_TOP", token, f"{at.prefix}.lidar_points.lidar_path")
    occupancy_path = str(Path(occupancy_root) / (Path(lidar_path).name + ".npy")) if occupancy_root else ""
    scene = info.get("scene_token", "")
    if not isinstance(scene, str):
        at.bad("scene_token", f"expected a string, got {_short(scene)}")
    instances = info.get("instances", [])
    if not isinstance(instances, list):
        at.bad("instances", f"expected a list, got {_short(instances)}")
    return Sample(
        token=token,
        scene=scene,
        timestamp=at.seconds(at.get(info, "timestamp", "timestamp"), "timestamp"),
        split=split,
        lidar_path=lidar_path,
        lidar2ego=lidar2ego,
        ego2global=ego2global,
        cameras=cams,
        boxes=_boxes(instances, classes, at),
        occupancy_path=occupancy_path,
    )


def _add_sweeps(sample: Sample, entries, at: _At, root: Path) -> None:
    """Append the entry's SparseBEV-style camera sweeps to `sample.sweeps` (see the module)."""
    if not isinstance(entries, list):
        sample.notes.append(BadInput(sample.token, at.file, f"{at.prefix}.sweeps",
                                     f"expected a list of sweeps, got {_short(entries)}"))
        return
    global2lidar = invert(sample.ego2global @ sample.lidar2ego)
    ended: set[str] = set()
    for j, entry in enumerate(entries):
        for cam in sample.cameras:
            if cam.channel in ended:
                continue
            field = f"sweeps[{j}].{cam.channel}"
            try:
                frame = at.get(entry, cam.channel, field)
                R = at.matrix(at.get(frame, "sensor2global_rotation", f"{field}.sensor2global_rotation"), (3, 3),
                              f"{field}.sensor2global_rotation")
                t = at.matrix(at.get(frame, "sensor2global_translation", f"{field}.sensor2global_translation"),
                              (3,), f"{field}.sensor2global_translation")
                stamp = at.get(frame, "timestamp", f"{field}.timestamp")
                if not _is_int(stamp) or not 0 <= int(stamp) < 2**63:
                    at.bad(f"{field}.timestamp", f"expected integer microseconds, got {_short(stamp)}")
                name = at.string(at.get(frame, "data_path", f"{field}.data_path"), f"{field}.data_path")
                cam2global = np.eye(4)
                cam2global[:3, :3], cam2global[:3, 3] = R.T, t
                sample.sweeps.append(Camera(
                    channel=cam.channel,
                    path=_locate_sweep(root, name, cam.channel, sample.token, f"{at.prefix}.{field}.data_path"),
                    timestamp=int(stamp),
                    intrinsics=at.matrix(at.get(frame, "cam_intrinsic", f"{field}.cam_intrinsic"), (3, 3),
                                         f"{field}.cam_intrinsic"),
                    cam2lidar=global2lidar @ cam2global, width=0, height=0))
            except BadInputError as e:
                sample.notes.append(e.bad)
                ended.add(cam.channel)


def _locate_sweep(root: Path, name: str, channel: str, token: str, field: str) -> str:
    """SparseBEV writes `<data root>/sweeps/<CHANNEL>/<file>`; look under root's sweeps/ and beside the pickle."""
    for candidate in (f"sweeps/{channel}/{Path(name).name}", Path(name).name):
        path = resolve_inside(root, candidate, token, field)
        if Path(path).exists():
            return path
    return resolve_inside(root, f"sweeps/{channel}/{Path(name).name}", token, field)


def _boxes(instances: list, classes: list[str], at: _At) -> Boxes:
    if not instances:
        return Boxes()
    boxes, labels, velocities, points = [], [], [], []
    for j, inst in enumerate(instances):
        field = f"instances[{j}]"
        box = at.matrix(at.get(inst, "bbox_3d", f"{field}.bbox_3d"), (7,), f"{field}.bbox_3d")
        if not (box[3:6] > 0).all():
            at.bad(f"{field}.bbox_3d", f"box sizes (dx, dy, dz) must be positive, got {box[3:6].tolist()}")
        boxes.append(box)
        key = "bbox_label_3d" if "bbox_label_3d" in inst else "bbox_label"
        index = at.get(inst, key, f"{field}.bbox_label_3d")
        if not _is_int(index) or not -1 <= index < len(classes):
            at.bad(f"{field}.{key}", f"expected a class index in -1..{len(classes) - 1} "
                                     f"(metainfo.categories), got {_short(index)}")
        labels.append(classes[index] if index >= 0 else "")  # -1: a category outside the classes (see module)
        velocity = inst.get("velocity", [np.nan, np.nan])
        velocities.append(at.matrix(velocity, (2,), f"{field}.velocity", finite=False))
        count = inst.get("num_lidar_pts", 0)
        if not _is_int(count) or count < 0:
            at.bad(f"{field}.num_lidar_pts", f"expected a count >= 0, got {_short(count)}")
        points.append(int(count))
    b = np.stack(boxes)
    return Boxes(
        centers=b[:, :3].copy(),
        sizes=b[:, [4, 3, 5]],  # (dx, dy, dz) = (l, w, h) -> nuScenes' (w, l, h)
        yaws=b[:, 6].copy(),
        velocities=np.stack(velocities),
        labels=labels,
        categories=list(labels),  # the info format keeps only the detection class
        num_lidar_pts=np.array(points, dtype=np.int64),
        tokens=[""] * len(instances),
    )
