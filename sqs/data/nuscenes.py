"""Read nuScenes v1.0 JSON tables (trainval, mini, test, or a synthetic root) into keyframe `Sample`s.

The devkit is not a dependency (it pins numpy < 2); this reads the same tables and composes the same chain as
`NuScenesExplorer.map_pointcloud_to_image`: camera -> ego at the camera time -> global -> ego at the LiDAR time ->
LiDAR, in float64 (the devkit rounds global coordinates to float32 and is the less exact of the two).

Tables come from elsewhere: every field used is checked (type, shape, finite numbers, links to existing rows) and a
bad one costs the sample that uses it, as a `BadInput` naming `<table>[<token>].<key>`; any other error while reading
one sample is quarantined with its type. Only a table file that is missing or not a JSON list raises.

Sweeps. With `sweeps`, each keyframe also carries its cameras' sweeps: the non-keyframe `sample_data` rows
reached from its camera's keyframe row by `prev` until the previous keyframe, files under `sweeps/<CHANNEL>/`.
A scene's first keyframe gets none, as in SparseBEV's info files (MCG-NJU/SparseBEV `gen_sweep_info.py`), so
the frames before it are not read. A sweep row that is unusable (a dangling `prev`, a bad pose, a loop) ends
that camera's walk and is noted on the sample (quarantined with "sweep skipped"); the keyframe is kept.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sqs.data.card import NUSCENES_CAMERAS
from sqs.data.files import MAX_TABLE_BYTES, read_capped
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
    """The 13 tables of one version, indexed by token, with the devkit's reverse links (sample -> its data).

    A table file that is missing or not a JSON list ends the read (FileNotFoundError / ValueError naming it). A
    row that cannot be indexed (not an object, a token that is not a non-empty string, a duplicate token, a
    malformed link in the keyframe index) is set aside as a `BadInput`: in `broken` under the sample it belongs to
    (that sample is then quarantined: its data or boxes would be incomplete), else in `notes`.
    """

    def __init__(self, root: str | Path, version: str):
        self.root = Path(root)
        self.version = version
        folder = self.root / version
        if not folder.is_dir():
            found = sorted(p.name for p in self.root.glob("v1.0-*"))
            raise FileNotFoundError(f"{folder}: no nuScenes tables for version {version!r} (found {found})")
        self.broken: dict[str, BadInput] = {}  # sample token -> why it cannot be read
        self.notes: list[BadInput] = []  # rows no sample can be blamed for
        self.tables = {name: self._load(folder / f"{name}.json", name) for name in TABLES}
        self.sample_data_of: dict[str, dict[str, str]] = {}  # sample token -> channel -> keyframe sample_data token
        self.annotations_of: dict[str, list[str]] = {}
        for sd in self.tables["sample_data"].values():
            try:
                self._index_sample_data(sd)
            except BadInputError as e:
                self._set_aside(sd, e.bad)
        for ann in self.tables["sample_annotation"].values():
            try:
                sample = text(self, "sample_annotation", ann, "sample_token", "")
            except BadInputError as e:
                self._set_aside(ann, e.bad)
            else:
                self.annotations_of.setdefault(sample, []).append(ann["token"])
        for token in [t for t in self.broken if t not in self.tables["sample"]]:
            self.notes.append(self.broken.pop(token))  # blamed on a sample that does not exist: keep it visible
        self.splits = read_splits(folder / "splits.json")

    def file(self, table: str) -> str:
        return f"{self.version}/{table}.json"

    def _load(self, path: Path, table: str) -> dict[str, dict]:
        if not path.exists():  # not is_file(): a FIFO or a device in its place is refused by name, not "missing"
            raise FileNotFoundError(f"{path}: missing nuScenes table")
        rows = _read_json(path)
        if not isinstance(rows, list):
            raise ValueError(f"{path}: expected a JSON list of {table} rows, got {type(rows).__name__}")
        by_token: dict[str, dict] = {}
        for i, row in enumerate(rows):
            token = row.get("token") if isinstance(row, dict) else None
            if not isinstance(row, dict) or not isinstance(token, str) or not token:
                reason = (f"expected an object, got {type(row).__name__}" if not isinstance(row, dict) else
                          f"expected a non-empty string token, got {token!r}")
                self._set_aside(row, BadInput("", self.file(table), f"{table}[#{i}].token", f"{reason}; row ignored"))
            elif token in by_token:
                self._set_aside(row, BadInput("", self.file(table), f"{table}[{token}].token",
                                              f"duplicate token (row #{i}); the first row is kept"))
            else:
                by_token[token] = row
        return by_token

    def _set_aside(self, row, bad: BadInput) -> None:
        """Blame the sample a bad row names (its `sample_token`, or its own token in `sample`), else note it."""
        sample = row.get("sample_token") if isinstance(row, dict) else None
        if not isinstance(sample, str) and bad.field.startswith("sample["):
            sample = row.get("token")
        if isinstance(sample, str) and sample:
            bad = BadInput(sample, bad.file, bad.field, bad.reason)
            self.broken.setdefault(sample, bad)
        else:
            self.notes.append(bad)

    def _index_sample_data(self, sd: dict) -> None:
        key_frame = sd.get("is_key_frame")
        if not isinstance(key_frame, bool):
            raise _bad(self, "", "sample_data", sd, "is_key_frame", f"expected true or false, got {key_frame!r}")
        if not key_frame:
            return
        sample = text(self, "sample_data", sd, "sample_token", "")
        cs = self.link("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor", sample)
        sensor = self.link("calibrated_sensor", cs, "sensor_token", "sensor", sample)
        channel = text(self, "sensor", sensor, "channel", sample)
        self.sample_data_of.setdefault(sample, {})[channel] = sd["token"]

    def row(self, table: str, token) -> dict | None:
        """The row of `token`, or None (also for a token that is not a string)."""
        return self.tables[table].get(token) if isinstance(token, str) else None

    def get(self, table: str, token, sample: str, what: str) -> dict:
        """A row by token, or a BadInputError naming the sample and the dangling key."""
        row = self.row(table, token)
        if row is None:
            raise BadInputError(BadInput(sample, self.file(table), what, f"dangling token {token!r}: no such {table}"))
        return row

    def link(self, table: str, row: dict, key: str, target: str, sample: str) -> dict:
        """The `target` row that `table[row].key` names; BadInputError naming that field when it dangles."""
        return self.get(target, text(self, table, row, key, sample), sample, f"{table}[{row['token']}].{key}")


def read_splits(path: Path) -> dict[str, str]:
    """scene name -> split name, from a `splits.json` ({split: [scene names]}) when present, else the devkit's mini
    lists; ValueError naming the file when it is not that."""
    named = MINI_SPLITS
    if path.exists():  # a FIFO in its place is refused (by _read_json), not read as "no splits file"
        named = _read_json(path)
        ok = isinstance(named, dict) and all(
            isinstance(v, list) and all(isinstance(s, str) for s in v) for v in named.values())
        if not ok:
            raise ValueError(f"{path}: expected {{split: [scene names]}}")
    return {scene: split for split, scenes in named.items() for scene in scenes}


def _read_json(path: Path):
    """The JSON value in the regular file `path`, read with a bound (sqs.data.files); ValueError naming it."""
    try:
        data = read_capped(path, MAX_TABLE_BYTES, "table")
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise ValueError(f"{path}: not valid JSON: {e}") from None
    except RecursionError:  # the parser recurses per level: 100k nested arrays exhaust Python's stack
        raise ValueError(f"{path}: not valid JSON: arrays or objects nested too deeply") from None


# --- validated fields: a wrong type, shape or a non-finite number is a BadInputError naming `table[token].key` ---

def _bad(db: NuScenesTables, sample: str, table: str, row: dict, key: str, reason: str) -> BadInputError:
    return BadInputError(BadInput(sample, db.file(table), f"{table}[{row.get('token')}].{key}", reason))


def text(db: NuScenesTables, table: str, row: dict, key: str, sample: str, empty_ok: bool = False) -> str:
    value = row.get(key)
    if not isinstance(value, str) or not (value or empty_ok):
        raise _bad(db, sample, table, row, key, f"expected a {'' if empty_ok else 'non-empty '}string, got {value!r}")
    return value


def integer(db: NuScenesTables, table: str, row: dict, key: str, sample: str, default: int | None = None,
            minimum: int | None = None) -> int:
    """An integer field (JSON numbers with no fraction; never a bool or a string), in int64; absent or null is
    `default` when one is given."""
    value = row.get(key)
    if value is None and default is not None:
        value = default
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    ok = isinstance(value, int) and not isinstance(value, bool) and -2**63 <= value < 2**63
    if not ok or (minimum is not None and value < minimum):
        raise _bad(db, sample, table, row, key,
                   f"expected an integer{'' if minimum is None else f' >= {minimum}'}, got {value!r}")
    return value


def numbers(db: NuScenesTables, table: str, row: dict, key: str, sample: str, shape: tuple[int, ...],
            positive: bool = False) -> np.ndarray:
    """A finite float64 array of `shape` from nested JSON lists of numbers (strings and bools are refused)."""
    value = row.get(key)
    a = _nested(value, shape)
    if a is None:
        raise _bad(db, sample, table, row, key, f"expected {' x '.join(map(str, shape))} numbers, got {value!r}"[:300])
    if not np.isfinite(a).all() or (positive and not (a > 0).all()):
        raise _bad(db, sample, table, row, key, f"expected finite{' positive' if positive else ''} numbers, "
                                                f"got {value!r}")
    return a


def _nested(value, shape: tuple[int, ...]) -> np.ndarray | None:
    def ok(v, dims) -> bool:
        if not dims:
            return isinstance(v, (int, float)) and not isinstance(v, bool)
        return isinstance(v, list) and len(v) == dims[0] and all(ok(x, dims[1:]) for x in v)

    return np.array(value, dtype=np.float64) if ok(value, shape) else None


def read_samples(root: str | Path, version: str, occupancy_root: str | Path | None = None,
                 cameras: list[str] | None = None, sweeps: bool = False) -> Iterator[Sample | BadInput]:
    """Every keyframe of `root/version`, in scene order then time order: a `Sample`, or a `BadInput` saying why not.

    Only a table that cannot be read at all raises; anything wrong inside one row costs the samples that use it.
    """
    db = NuScenesTables(root, version)
    cameras = cameras or NUSCENES_CAMERAS
    yield from db.notes
    scenes = []
    for scene in db.tables["scene"].values():
        try:
            scenes.append((text(db, "scene", scene, "name", ""), scene))
        except BadInputError as e:
            yield e.bad
    for _, scene in sorted(scenes, key=lambda s: s[0]):
        yield from _scene_samples(db, scene, cameras, occupancy_root, sweeps)


def _scene_samples(db: NuScenesTables, scene: dict, cameras: list[str], occupancy_root,
                   sweeps: bool = False) -> Iterator[Sample | BadInput]:
    """One scene's keyframes, following `first_sample_token` then each sample's `next`."""
    key, table, row = "first_sample_token", "scene", scene
    seen = set()
    while True:
        try:
            token = text(db, table, row, key, "", empty_ok=table == "sample")
            if not token or token in seen:
                return
            seen.add(token)
            sample = db.get("sample", token, token, f"{table}[{row['token']}].{key}")
        except BadInputError as e:  # the chain is broken: the rest of the scene cannot be found
            yield e.bad
            return
        yield _one_sample(db, sample, scene, cameras, occupancy_root, sweeps)
        key, table, row = "next", "sample", sample


def _one_sample(db: NuScenesTables, sample: dict, scene: dict, cameras: list[str], occupancy_root,
                sweeps: bool = False) -> Sample | BadInput:
    """A Sample, or a BadInput naming what is wrong; an unexpected error is quarantined with its type, never raised."""
    token = sample["token"]
    if token in db.broken:
        return db.broken[token]
    try:
        read = _read_sample(db, sample, scene, cameras, occupancy_root)
        if sweeps and sample.get("prev"):  # as SparseBEV's infos: none before a scene's first keyframe
            for cam in read.cameras:
                _add_sweeps(db, read, db.row("sample_data", db.sample_data_of[token][cam.channel]), cam.channel)
        return read
    except BadInputError as e:
        return e.bad
    except Exception as e:  # noqa: BLE001 - one sample's surprise must not end the run
        return BadInput(token, db.file("sample"), f"sample[{token}]", f"{type(e).__name__}: {e}")


def _read_sample(db: NuScenesTables, sample: dict, scene: dict, cameras: list[str],
                 occupancy_root: str | Path | None) -> Sample:
    token = sample["token"]
    scene_token = text(db, "sample", sample, "scene_token", token)
    if scene_token != scene["token"]:
        raise _bad(db, token, "sample", sample, "scene_token",
                   f"the sample is linked from scene {scene['token']!r} but names scene {scene_token!r}")
    timestamp = integer(db, "sample", sample, "timestamp", token)
    data = db.sample_data_of.get(token, {})
    missing = [c for c in ["LIDAR_TOP", *cameras] if c not in data]
    if missing:
        raise BadInputError(BadInput(token, db.file("sample_data"), "channel",
                                     f"no keyframe sample_data for {missing}"))
    lidar_sd = db.get("sample_data", data["LIDAR_TOP"], token, "sample.data.LIDAR_TOP")
    lidar2ego = _sensor_pose(db, lidar_sd, token)
    ego2global = _ego_pose(db, lidar_sd, token)
    lidar2global = ego2global @ lidar2ego
    global2lidar = invert(lidar2global)
    lidar_name = text(db, "sample_data", lidar_sd, "filename", token)
    lidar_path = resolve_inside(db.root, lidar_name, token, f"sample_data[{lidar_sd['token']}].filename")

    cams = []
    for channel in cameras:
        sd = db.get("sample_data", data[channel], token, f"sample.data.{channel}")
        cams.append(_camera(db, sd, channel, token, global2lidar))

    occupancy_path = ""
    if occupancy_root:
        occupancy_path = str(Path(occupancy_root) / (Path(lidar_name).name + ".npy"))
    return Sample(
        token=token,
        scene=scene["name"],
        timestamp=timestamp,
        split=db.splits.get(scene["name"], "unknown"),
        lidar_path=lidar_path,
        lidar2ego=lidar2ego,
        ego2global=ego2global,
        cameras=cams,
        boxes=_boxes(db, token, global2lidar),
        occupancy_path=occupancy_path,
    )


def _camera(db: NuScenesTables, sd: dict, channel: str, token: str, global2lidar: np.ndarray) -> Camera:
    """The camera of sample_data row `sd`, with cam2lidar into the LiDAR frame whose inverse pose is given."""
    cs = db.link("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor", token)
    K = numbers(db, "calibrated_sensor", cs, "camera_intrinsic", token, (3, 3))
    cam2global = _ego_pose(db, sd, token) @ _sensor_pose(db, sd, token)
    name = text(db, "sample_data", sd, "filename", token)
    return Camera(
        channel=channel,
        path=resolve_inside(db.root, name, token, f"sample_data[{sd['token']}].filename"),
        timestamp=integer(db, "sample_data", sd, "timestamp", token),
        intrinsics=K,
        cam2lidar=global2lidar @ cam2global,
        width=integer(db, "sample_data", sd, "width", token, default=0, minimum=0),
        height=integer(db, "sample_data", sd, "height", token, default=0, minimum=0),
    )


def _add_sweeps(db: NuScenesTables, sample: Sample, keyframe_sd: dict, channel: str) -> None:
    """Append to `sample.sweeps` the camera's frames before `keyframe_sd` back to the previous keyframe (nearest
    first); a row that cannot be used ends the walk and is noted on the sample."""
    global2lidar = invert(sample.ego2global @ sample.lidar2ego)
    row, seen = keyframe_sd, {keyframe_sd["token"]}
    while True:
        prev = row.get("prev")
        if prev == "" or prev is None:
            return
        sd = db.row("sample_data", prev)
        where = f"sample_data[{row['token']}].prev"
        if sd is None or prev in seen:
            reason = "loops back on the chain" if prev in seen else f"dangling token {prev!r}: no such sample_data"
            sample.notes.append(BadInput(sample.token, db.file("sample_data"), where, reason))
            return
        seen.add(prev)
        if sd.get("is_key_frame") is True:
            return
        try:
            if sd.get("is_key_frame") is not False:
                raise _bad(db, sample.token, "sample_data", sd, "is_key_frame",
                           f"expected true or false, got {sd.get('is_key_frame')!r}")
            sample.sweeps.append(_camera(db, sd, channel, sample.token, global2lidar))
        except BadInputError as e:
            sample.notes.append(e.bad)
            return
        row = sd


def _finite_pose(db: NuScenesTables, row: dict, sample: str, table: str) -> np.ndarray:
    rotation = numbers(db, table, row, "rotation", sample, (4,))
    translation = numbers(db, table, row, "translation", sample, (3,))
    if np.abs(rotation).max() < 1e-6:  # not np.linalg.norm: its squared sum overflows for components of 1e200
        raise _bad(db, sample, table, row, "rotation", f"expected a unit quaternion, got {row['rotation']!r}")
    return transform(rotation, translation)


def _sensor_pose(db: NuScenesTables, sd: dict, sample: str) -> np.ndarray:
    cs = db.link("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor", sample)
    return _finite_pose(db, cs, sample, "calibrated_sensor")


def _ego_pose(db: NuScenesTables, sd: dict, sample: str) -> np.ndarray:
    return _finite_pose(db, db.link("sample_data", sd, "ego_pose_token", "ego_pose", sample), sample, "ego_pose")


def _boxes(db: NuScenesTables, sample: str, global2lidar: np.ndarray) -> Boxes:
    rows = [db.get("sample_annotation", t, sample, "sample_annotation") for t in db.annotations_of.get(sample, [])]
    rows.sort(key=lambda r: r["token"])
    if not rows:
        return Boxes()
    table = "sample_annotation"
    centers, sizes, yaws, velocities, categories, counts = [], [], [], [], [], []
    for ann in rows:
        box2global = _finite_pose(db, ann, sample, table)
        box2lidar = global2lidar @ box2global
        centers.append(box2lidar[:3, 3])
        sizes.append(numbers(db, table, ann, "size", sample, (3,), positive=True))
        yaws.append(np.arctan2(box2lidar[1, 0], box2lidar[0, 0]))
        velocities.append(global2lidar[:2, :2] @ _velocity(db, ann, sample)[:2])
        instance = db.link(table, ann, "instance_token", "instance", sample)
        category = db.link("instance", instance, "category_token", "category", sample)
        categories.append(text(db, "category", category, "name", sample))
        counts.append(integer(db, table, ann, "num_lidar_pts", sample, default=0))
    return Boxes(
        centers=np.array(centers),
        sizes=np.array(sizes),
        yaws=np.array(yaws),
        velocities=np.array(velocities),
        labels=[CATEGORY_TO_DETECTION.get(c, "") for c in categories],
        categories=categories,
        num_lidar_pts=np.array(counts, dtype=np.int64),
        tokens=[r["token"] for r in rows],
    )


def _velocity(db: NuScenesTables, ann: dict, sample: str) -> np.ndarray:
    """(3,) m/s in the global frame from the neighbouring annotations, as the devkit's `box_velocity`; nan if none.

    A neighbour whose translation or sample time is unusable counts as absent (it is quarantined with its own
    sample); this annotation's own fields must be valid.
    """
    prev, nxt = _neighbour(db, ann.get("prev")), _neighbour(db, ann.get("next"))
    if prev is nxt is None:
        return np.full(3, np.nan)
    here = (_annotation_time(db, ann, sample), numbers(db, "sample_annotation", ann, "translation", sample, (3,)))
    (t0, p0), (t1, p1) = prev or here, nxt or here
    dt = (t1 - t0) * 1e-6
    if dt <= 0 or dt > MAX_VELOCITY_GAP_S * (2 if prev and nxt else 1):
        return np.full(3, np.nan)
    return (p1 - p0) / dt


def _neighbour(db: NuScenesTables, token) -> tuple[int, np.ndarray] | None:
    """(sample time us, translation (3,)) of a neighbouring annotation, or None when absent or unusable."""
    ann = db.row("sample_annotation", token)
    if ann is None:
        return None
    try:
        return _annotation_time(db, ann, ""), numbers(db, "sample_annotation", ann, "translation", "", (3,))
    except BadInputError:
        return None


def _annotation_time(db: NuScenesTables, ann: dict, sample: str) -> int:
    owner = db.link("sample_annotation", ann, "sample_token", "sample", sample)
    return integer(db, "sample", owner, "timestamp", sample)
