"""`sqs synth`'s engine: synthetic scenes in the nuScenes layout, checked against the schema and their own geometry.

The nuScenes devkit is not installed (it pins numpy < 2), so the schema and the transform chain are checked here
with a few lines of our own, following the devkit's conventions.
"""

import hashlib
import json
import re
import typing
from pathlib import Path

import cv2
import numpy as np
import pytest

from sqs.data.synthetic import SyntheticScene, load_scene, raycast_depth, raycast_depth_at, write_dataset
from sqs.data.synthetic import occupancy_labels
from sqs.data.synthetic.classes import LABELS, OBJECTS
from sqs.data.synthetic.dataset import PARAMS_FILE
from sqs.data.synthetic.worlds import CLASSIC_PLAN, WORLDS, street_plan

VERSION = "v1.0-mini"
SIZE = (180, 320)  # (H, W): small, so the tests run in seconds
CAMERAS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"]
CHANNELS = CAMERAS + ["LIDAR_TOP"]

# The fields of each table, as nuScenes v1.0 spells them (devkit docs/schema_nuscenes.md).
SCHEMA = {
    "scene": {"token", "name", "description", "log_token", "nbr_samples", "first_sample_token", "last_sample_token"},
    "sample": {"token", "timestamp", "scene_token", "prev", "next"},
    "sample_data": {"token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "filename", "fileformat",
                    "width", "height", "timestamp", "is_key_frame", "prev", "next"},
    "ego_pose": {"token", "translation", "rotation", "timestamp"},
    "calibrated_sensor": {"token", "sensor_token", "translation", "rotation", "camera_intrinsic"},
    "sensor": {"token", "channel", "modality"},
    "log": {"token", "logfile", "vehicle", "date_captured", "location"},
    "map": {"token", "log_tokens", "category", "filename"},
    "category": {"token", "name", "description"},
    "attribute": {"token", "name", "description"},
    "visibility": {"token", "level", "description"},
    "instance": {"token", "category_token", "nbr_annotations", "first_annotation_token", "last_annotation_token"},
    "sample_annotation": {"token", "sample_token", "instance_token", "attribute_tokens", "visibility_token",
                          "translation", "size", "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts"},
}


class DB:
    """The tables of a written dataset, by token, plus the links the devkit's reverse index adds."""

    def __init__(self, root: Path):
        self.root = root
        self.rows = {name: json.loads((root / VERSION / f"{name}.json").read_text()) for name in SCHEMA}
        self.t = {name: {r["token"]: r for r in rows} for name, rows in self.rows.items()}
        self.data = {}  # sample token -> channel -> sample_data row
        for sd in self.rows["sample_data"]:
            self.data.setdefault(sd["sample_token"], {})[self.channel(sd)] = sd

    def channel(self, sd) -> str:
        return self.t["sensor"][self.t["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"]]["channel"]

    def sensor2global(self, sd) -> np.ndarray:
        """The devkit's chain for a sample_data: sensor -> ego (calibrated_sensor) -> global (its ego_pose)."""
        cs = self.t["calibrated_sensor"][sd["calibrated_sensor_token"]]
        ego = self.t["ego_pose"][sd["ego_pose_token"]]
        return pose(ego["rotation"], ego["translation"]) @ pose(cs["rotation"], cs["translation"])


def quat_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def pose(rotation, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_matrix(rotation)
    T[:3, 3] = translation
    return T


def lidar_points(db: DB, sample: str) -> np.ndarray:
    return np.fromfile(db.root / db.data[sample]["LIDAR_TOP"]["filename"], dtype=np.float32).reshape(-1, 5)


def to_global(db: DB, sample: str, points: np.ndarray) -> np.ndarray:
    T = db.sensor2global(db.data[sample]["LIDAR_TOP"])
    return points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def in_box(points: np.ndarray, ann: dict, margin=0.01, ground=0.001) -> np.ndarray:
    """Points (N, 3), global, inside an annotation's box grown by `margin` with its bottom raised by `ground`."""
    w, l, h = ann["size"]
    local = (points - ann["translation"]) @ quat_matrix(ann["rotation"])
    return ((np.abs(local[:, 0]) <= l / 2 + margin) & (np.abs(local[:, 1]) <= w / 2 + margin)
            & (local[:, 2] > -h / 2 + ground) & (local[:, 2] <= h / 2 + margin))


@pytest.fixture(scope="module", params=["classic", "varied"])
def db(request, tmp_path_factory) -> DB:
    root = tmp_path_factory.mktemp(f"synth-{request.param}")
    summary = write_dataset(root, scenes=2, samples_per_scene=3, seed=3, image_size=SIZE, version=VERSION,
                            world=request.param)
    assert summary["keyframes"] == 6 and summary["tables"]["sample"] == 6
    json.dumps(summary)  # JSON-able
    return DB(root)


def test_all_tables_follow_the_schema(db):
    for name, fields in SCHEMA.items():
        assert db.rows[name], f"{name}.json is empty"
        for row in db.rows[name]:
            assert set(row) == fields, (name, set(row) ^ fields)
            if name != "visibility":
                assert re.fullmatch(r"[0-9a-f]{32}", row["token"]), (name, row["token"])
    for name in ("ego_pose", "calibrated_sensor", "sample_annotation"):
        for row in db.rows[name]:
            assert len(row["rotation"]) == 4 and abs(np.linalg.norm(row["rotation"]) - 1) < 1e-9
            assert len(row["translation"]) == 3
    for row in db.rows["ego_pose"]:
        assert row["translation"][2] == 0.0
    for row in db.rows["sample"] + db.rows["sample_data"] + db.rows["ego_pose"]:
        assert type(row["timestamp"]) is int
    assert {r["token"] for r in db.rows["visibility"]} == {"1", "2", "3", "4"}
    assert {r["channel"] for r in db.rows["sensor"]} == set(CHANNELS)
    splits = json.loads((db.root / VERSION / "splits.json").read_text())
    names = sorted(s["name"] for s in db.rows["scene"])
    assert splits == {"train": names[:-1], "val": names[-1:]}


def test_every_foreign_key_resolves(db):
    t = db.t
    for scene in db.rows["scene"]:
        log = t["log"][scene["log_token"]]
        assert any(log["token"] in m["log_tokens"] for m in db.rows["map"])
        chain, token = [], scene["first_sample_token"]
        while token:
            sample = t["sample"][token]
            assert sample["scene_token"] == scene["token"]
            chain.append(sample)
            token = sample["next"]
        assert chain[-1]["token"] == scene["last_sample_token"] and len(chain) == scene["nbr_samples"]
        assert [s["prev"] for s in chain] == [""] + [s["token"] for s in chain[:-1]]
        assert all(a["timestamp"] < b["timestamp"] for a, b in zip(chain, chain[1:]))
        for channel in CHANNELS:  # per channel, the keyframes' sample_data chain through prev/next in time
            rows = [db.data[s["token"]][channel] for s in chain]
            assert [r["next"] for r in rows] == [r["token"] for r in rows[1:]] + [""]
            assert [r["prev"] for r in rows] == [""] + [r["token"] for r in rows[:-1]]
    for m in db.rows["map"]:
        assert m["category"] == "semantic_prior" and (db.root / m["filename"]).is_file()
        assert all(tok in t["log"] for tok in m["log_tokens"])
    for sd in db.rows["sample_data"]:
        assert sd["is_key_frame"] is True
        assert sd["sample_token"] in t["sample"] and sd["ego_pose_token"] in t["ego_pose"]
        assert t["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"] in t["sensor"]
        assert t["ego_pose"][sd["ego_pose_token"]]["timestamp"] == sd["timestamp"]
    assert len({sd["ego_pose_token"] for sd in db.rows["sample_data"]}) == len(db.rows["sample_data"])
    for sample in db.rows["sample"]:
        assert set(db.data[sample["token"]]) == set(CHANNELS)
        assert db.data[sample["token"]]["LIDAR_TOP"]["timestamp"] == sample["timestamp"]
    for ann in db.rows["sample_annotation"]:
        assert ann["sample_token"] in t["sample"] and ann["visibility_token"] in t["visibility"]
        assert all(a in t["attribute"] for a in ann["attribute_tokens"])
        assert t["instance"][ann["instance_token"]]["category_token"] in t["category"]
    for inst in db.rows["instance"]:
        chain, token = [], inst["first_annotation_token"]
        while token:
            ann = t["sample_annotation"][token]
            assert ann["instance_token"] == inst["token"]
            chain.append(ann)
            token = ann["next"]
        assert chain[-1]["token"] == inst["last_annotation_token"] and len(chain) == inst["nbr_annotations"]
        assert [a["prev"] for a in chain] == [""] + [a["token"] for a in chain[:-1]]
        times = [t["sample"][a["sample_token"]]["timestamp"] for a in chain]
        assert times == sorted(times) and len(set(times)) == len(times)
    assert len(db.rows["instance"]) == len({a["instance_token"] for a in db.rows["sample_annotation"]})


def test_files_follow_the_nuscenes_layout(db):
    logfile = {s["token"]: db.t["log"][s["log_token"]]["logfile"] for s in db.rows["scene"]}
    for sd in db.rows["sample_data"]:
        channel = db.channel(sd)
        log = logfile[db.t["sample"][sd["sample_token"]]["scene_token"]]
        extension = "pcd.bin" if channel == "LIDAR_TOP" else "jpg"
        assert sd["filename"] == f"samples/{channel}/{log}__{channel}__{sd['timestamp']}.{extension}"
        path = db.root / sd["filename"]
        assert path.is_file(), path
        if channel == "LIDAR_TOP":
            assert sd["fileformat"] == "pcd" and sd["width"] == sd["height"] == 0
            assert path.stat().st_size % 20 == 0 and path.stat().st_size > 20 * 10000
            assert (db.root / "surroundocc" / "samples" / (path.name + ".npy")).is_file()
        else:
            assert sd["fileformat"] == "jpg" and (sd["height"], sd["width"]) == SIZE
            assert cv2.imread(str(path)).shape == SIZE + (3,)


def test_images_are_rgb_renders_of_the_scene(db):
    sample = db.rows["sample"][0]["token"]
    scene, k = load_scene(db.root, sample)
    for channel in ("CAM_FRONT", "CAM_BACK_LEFT"):
        rgb = cv2.cvtColor(cv2.imread(str(db.root / db.data[sample][channel]["filename"])), cv2.COLOR_BGR2RGB)
        rendered, depth, _ = scene.render(k, channel)
        assert np.abs(rgb.astype(int) - rendered).mean() < 4  # only JPEG's loss
        assert np.abs(rgb.astype(int) - rendered[..., ::-1]).mean() > 2 * np.abs(rgb.astype(int) - rendered).mean()
        sky = rgb[depth == 0].astype(float).mean(axis=0)  # blue, as it should be in RGB order
        assert sky[2] > sky[0] + 20
        assert rgb[depth > 0].std() > 20  # textured, not flat


def test_lidar_returns_lie_on_the_surfaces_the_cameras_see(db):
    """Each return, carried into each camera by the devkit's chain (LiDAR -> ego at the LiDAR time -> global -> ego
    at the camera time -> camera), meets the camera's exact ray-cast depth at its own image point."""
    errors, impossible, counts = [], 0, []
    for sample in [s["token"] for s in db.rows["sample"]][::2]:
        points = lidar_points(db, sample)
        lidar2global = db.sensor2global(db.data[sample]["LIDAR_TOP"])
        for channel in CAMERAS:
            sd = db.data[sample][channel]
            K = np.asarray(db.t["calibrated_sensor"][sd["calibrated_sensor_token"]]["camera_intrinsic"])
            lidar2cam = np.linalg.inv(db.sensor2global(sd)) @ lidar2global
            p = points[:, :3].astype(np.float64) @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
            p = p[p[:, 2] > 1.0]
            uv = (p @ K.T)[:, :2] / p[:, 2:3]
            seen = (uv[:, 0] >= 0) & (uv[:, 0] < sd["width"]) & (uv[:, 1] >= 0) & (uv[:, 1] < sd["height"])
            depth = raycast_depth_at(db.root, sample, channel, uv[seen])
            diff = depth - p[seen, 2]
            counts.append(int(seen.sum()))
            errors.append(np.abs(diff))
            impossible += int((diff > 1e-3).sum())  # the camera would see through the returning surface
    errors = np.concatenate(errors)
    assert min(counts) > 200
    assert np.median(errors) < 1e-4
    assert (errors < 1e-3).mean() > 0.85  # the rest: surfaces hidden from the camera, ~1 m from the LiDAR
    assert impossible == 0


def test_depth_image_is_the_depth_through_pixel_centres(db):
    sample = db.rows["sample"][1]["token"]
    depth = raycast_depth(db.root, sample, "CAM_FRONT")
    assert depth.shape == SIZE and depth.dtype == np.float32
    assert (depth[0] == 0).any() and (depth[-1] > 0).all()  # sky above, ground below
    rows, cols = np.random.default_rng(0).integers(0, SIZE, size=(200, 2)).T
    exact = raycast_depth_at(db.root, sample, "CAM_FRONT", np.stack([cols + 0.5, rows + 0.5], axis=1))
    assert np.allclose(depth[rows, cols], exact, rtol=1e-5, atol=1e-5)
    # The bottom centre pixel sees the flat ground z = 0 from the camera's height: depth = h / (ray's downward z).
    scene, k = load_scene(db.root, sample)
    cam2global = scene.sensor2global(k, "CAM_FRONT")
    K = scene.rig["CAM_FRONT"].intrinsics
    ray = cam2global[:3, :3] @ np.linalg.solve(K, [SIZE[1] / 2 + 0.5, SIZE[0] - 0.5, 1.0])
    assert depth[-1, SIZE[1] // 2] == pytest.approx(-cam2global[2, 3] / ray[2], rel=1e-5)
    big = raycast_depth(db.root, sample, "CAM_FRONT", intrinsics=2 * np.diag([1, 1, 0.5]) @ K,
                        image_size=(2 * SIZE[0], 2 * SIZE[1]))
    assert big.shape == (2 * SIZE[0], 2 * SIZE[1])


def test_num_lidar_pts_counts_the_returns_in_each_box(db):
    hit_counts = []
    for sample in db.rows["sample"]:
        points = to_global(db, sample["token"], lidar_points(db, sample["token"]))
        anns = [a for a in db.rows["sample_annotation"] if a["sample_token"] == sample["token"]]
        for ann in anns:
            assert int(in_box(points, ann).sum()) == ann["num_lidar_pts"], ann["token"]
        scene, k = load_scene(db.root, sample["token"])
        _, shape = scene.lidar(k)
        first_actor = 1 + len(scene.world.statics)
        ids = np.bincount(shape[shape >= first_actor] - first_actor, minlength=len(scene.world.actors))
        box_of = {a: scene.world.actors[a].box(scene.road, scene.keyframe_seconds(k)).centre
                  for a in range(len(scene.world.actors))}
        for ann in anns:
            a = next(a for a, c in box_of.items() if np.allclose(c, ann["translation"]))
            hit_counts.append((ann["num_lidar_pts"], int(ids[a])))
    counted, hit = np.array(hit_counts).T
    assert (counted > 0).sum() > 20
    assert np.abs(counted - hit).sum() <= 0.01 * hit.sum() + 2  # only returns within 1 mm of the ground differ


def test_annotations_are_boxes_on_the_ground_that_move(db):
    t = db.t
    names = {t["category"][i["category_token"]]["name"] for i in db.rows["instance"]}
    assert names <= set(OBJECTS) and len(names) >= 6
    for ann in db.rows["sample_annotation"]:
        assert ann["translation"][2] == pytest.approx(ann["size"][2] / 2)  # resting on z = 0
        assert all(v > 0 for v in ann["size"])
    speeds = []
    for ann in db.rows["sample_annotation"]:
        if ann["next"]:
            nxt = t["sample_annotation"][ann["next"]]
            dt = (t["sample"][nxt["sample_token"]]["timestamp"] - t["sample"][ann["sample_token"]]["timestamp"]) / 1e6
            speeds.append(np.linalg.norm(np.subtract(nxt["translation"], ann["translation"])) / dt)
    speeds = np.array(speeds)
    assert (speeds > 3).sum() >= 5 and (speeds < 0.01).sum() >= 5  # traffic and parked objects
    every = [SyntheticScene(3, i, 3, SIZE) for i in range(2)]
    assert {a.category for s in every for a in s.world.actors} == set(OBJECTS)


def _footprint(ann) -> np.ndarray:
    """(4, 2) global xy corners of an annotation's box."""
    w, l, _ = ann["size"]
    R = quat_matrix(ann["rotation"])[:2, :2]
    return np.asarray(ann["translation"][:2]) + np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [l / 2, w / 2] @ R.T


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two convex quadrilaterals (4, 2) intersect (separating axis test)."""
    for poly in (a, b):
        for edge in np.roll(poly, -1, axis=0) - poly:
            axis = np.array([-edge[1], edge[0]])
            if (a @ axis).max() < (b @ axis).min() or (b @ axis).max() < (a @ axis).min():
                return False
    return True


def test_no_two_boxes_overlap(db):
    for sample in db.rows["sample"]:
        boxes = [_footprint(a) for a in db.rows["sample_annotation"] if a["sample_token"] == sample["token"]]
        centres = np.array([b.mean(axis=0) for b in boxes])
        for i, j in zip(*np.nonzero(np.linalg.norm(centres[:, None] - centres[None], axis=-1) < 13)):
            assert i >= j or not _overlap(boxes[i], boxes[j]), (sample["token"], i, j)


def test_unknown_sample_token_is_named(db):
    with pytest.raises(KeyError, match="not one of this synthetic dataset's keyframes"):
        raycast_depth(db.root, "0" * 32, "CAM_FRONT")
    with pytest.raises(KeyError, match="LIDAR_TOP"):
        raycast_depth(db.root, db.rows["sample"][0]["token"], "LIDAR_TOP")


def test_occupancy_holds_the_boxes_and_the_ground(db):
    """Classic: each box's centre voxel holds its class. Varied (surfaces, as SurroundOcc's labels): its class is
    in its centre column (the roof), and the labels are the filled ones less the interiors (test below)."""
    label_of = {name: label for name, (label, _) in OBJECTS.items()}
    surfaces = _world(db) == "varied"
    checked = 0
    for sample in db.rows["sample"]:
        lidar_sd = db.data[sample["token"]]["LIDAR_TOP"]
        voxels = np.load(db.root / "surroundocc" / "samples" / (Path(lidar_sd["filename"]).name + ".npy"))
        assert voxels.dtype == np.int64 and voxels.ndim == 2 and voxels.shape[1] == 4
        assert (voxels[:, :3] >= 0).all() and (voxels[:, :3] < [200, 200, 16]).all()
        assert set(np.unique(voxels[:, 3])) <= set(range(1, 17))
        assert len(np.unique(voxels[:, :3], axis=0)) == len(voxels)
        grid = np.zeros((200, 200, 16), dtype=np.int64)
        grid[tuple(voxels[:, :3].T)] = voxels[:, 3]
        lidar2global = db.sensor2global(lidar_sd)
        global2lidar = np.linalg.inv(lidar2global)
        for ann in (a for a in db.rows["sample_annotation"] if a["sample_token"] == sample["token"]):
            centre = global2lidar[:3, :3] @ ann["translation"] + global2lidar[:3, 3]
            index = np.floor((centre - [-50, -50, -5]) / 0.5).astype(int)
            if (index >= 0).all() and (index < [200, 200, 16]).all():
                category = db.t["category"][db.t["instance"][ann["instance_token"]]["category_token"]]["name"]
                if surfaces:
                    assert label_of[category] in grid[index[0], index[1]], (category, ann["token"])
                else:
                    assert grid[tuple(index)] == label_of[category], (category, ann["token"])
                checked += 1
        # Under the ego (the LiDAR 1.84 m above the road): driveable surface where the plane z = 0 crosses the column.
        R, t = lidar2global[:3, :3], lidar2global[:3, 3]
        ground_z = -(R[2, 0] * 0.25 + R[2, 1] * 0.25 + t[2]) / R[2, 2]
        assert -1.95 < ground_z < -1.75
        assert grid[100, 100, int(np.floor((ground_z + 5) / 0.5))] == LABELS["driveable_surface"]
        assert (grid == LABELS["manmade"]).sum() > 1000
        if not surfaces:  # a varied street may have no verge on either side
            assert (grid == LABELS["vegetation"]).sum() > 50
    assert checked > 50


def _world(db: DB) -> str:
    return json.loads((db.root / PARAMS_FILE).read_text()).get("world", "classic")


def _grid(voxels: np.ndarray) -> np.ndarray:
    """(200, 200, 16) uint8 labels of an (N, 4) occupancy file, 0 empty: as ingest stores them."""
    grid = np.zeros((200, 200, 16), dtype=np.uint8)
    grid[tuple(voxels[:, :3].T)] = voxels[:, 3]
    return grid


def test_surface_labels_are_the_filled_ones_without_interiors(db):
    """Under SurroundOcc's rule every labelled voxel is one the filled rule labels the same, no voxel inside a
    building (all six face neighbours building in the filled grid) is labelled, and the ground behind
    buildings is not; the classic world keeps the filled labels."""
    for sample in db.rows["sample"][::2]:
        scene, k = load_scene(db.root, sample["token"])
        shapes, materials, _ = scene.shapes(k)
        filled = _grid(occupancy_labels.voxelise(shapes[1:], [m.label for m in materials[1:]], scene.road,
                                                 scene.sensor2global(k, "LIDAR_TOP")))
        written = _grid(np.load(db.root / "surroundocc" / "samples"
                                / (Path(db.data[sample["token"]]["LIDAR_TOP"]["filename"]).name + ".npy")))
        if _world(db) == "classic":
            assert (written == filled).all()
            continue
        labelled = written > 0
        assert (written[labelled] == filled[labelled]).all()
        building = filled == LABELS["manmade"]
        inner = building[1:-1, 1:-1, 1:-1].copy()
        for axis in range(3):
            for step in (slice(0, -2), slice(2, None)):
                neighbour = [slice(1, -1)] * 3
                neighbour[axis] = step
                inner &= building[tuple(neighbour)]
        assert inner.sum() > 1000  # the buildings have insides to leave out
        assert not labelled[1:-1, 1:-1, 1:-1][inner].any()
        ground = [LABELS[n] for n in ("driveable_surface", "other_flat", "sidewalk", "terrain")]
        assert 0.3 * np.isin(filled, ground).sum() < np.isin(written, ground).sum() < np.isin(filled, ground).sum()
        assert labelled.sum() < 0.5 * (filled > 0).sum()


def test_cameras_fire_around_the_lidar_while_the_ego_moves(db):
    for sample in db.rows["sample"]:
        data = db.data[sample["token"]]
        lidar = data["LIDAR_TOP"]
        offsets = [data[c]["timestamp"] - lidar["timestamp"] for c in CAMERAS]
        assert all(5_000 <= abs(dt) <= 60_000 for dt in offsets), offsets  # tens of milliseconds
        assert len(set(offsets)) == 6
        lidar_ego = db.t["ego_pose"][lidar["ego_pose_token"]]
        for c in CAMERAS:
            moved = np.subtract(db.t["ego_pose"][data[c]["ego_pose_token"]]["translation"], lidar_ego["translation"])
            assert 0.02 < np.linalg.norm(moved) < 0.7  # 5-10 m/s over 10-50 ms
    samples = db.rows["sample"][:3]
    for a, b in zip(samples, samples[1:]):
        pa = db.t["ego_pose"][db.data[a["token"]]["LIDAR_TOP"]["ego_pose_token"]]["translation"]
        pb = db.t["ego_pose"][db.data[b["token"]]["LIDAR_TOP"]["ego_pose_token"]]["translation"]
        dt = (b["timestamp"] - a["timestamp"]) / 1e6
        assert 0.49 < dt < 0.51
        assert 5 <= np.linalg.norm(np.subtract(pb, pa)) / dt <= 10


def test_rig_is_laid_out_like_nuscenes(db):
    for cs in db.rows["calibrated_sensor"]:
        channel = db.t["sensor"][cs["sensor_token"]]["channel"]
        R = quat_matrix(cs["rotation"])
        if channel == "LIDAR_TOP":
            assert cs["camera_intrinsic"] == [] and 1.8 < cs["translation"][2] < 1.9
            assert np.dot(R[:, 0], [0, -1, 0]) > 0.99 and np.dot(R[:, 1], [1, 0, 0]) > 0.99  # x right, y forward
            continue
        K = np.asarray(cs["camera_intrinsic"])
        assert K[2].tolist() == [0, 0, 1] and K[0, 0] > 0
        if channel != "CAM_BACK":
            assert K[0, 0] == pytest.approx(1266 * SIZE[1] / 1600, rel=0.01)
        assert np.dot(R[:, 1], [0, 0, -1]) > 0.99  # optical y points down
        yaw = np.degrees(np.arctan2(R[1, 2], R[0, 2]))  # where optical z (forward) points
        expected = {"CAM_FRONT": 0, "CAM_FRONT_RIGHT": -55, "CAM_BACK_RIGHT": -110, "CAM_BACK": 180,
                    "CAM_BACK_LEFT": 110, "CAM_FRONT_LEFT": 55}[channel]
        assert abs((yaw - expected + 180) % 360 - 180) < 1.0
        assert 1.4 < cs["translation"][2] < 1.7


def test_map_mask_is_drivable_under_the_ego(db):
    for scene in db.rows["scene"]:
        m = next(m for m in db.rows["map"] if scene["log_token"] in m["log_tokens"])
        mask = cv2.imread(str(db.root / m["filename"]), cv2.IMREAD_GRAYSCALE)
        ego = db.t["ego_pose"][db.data[scene["first_sample_token"]]["LIDAR_TOP"]["ego_pose_token"]]["translation"]
        col, row = int(ego[0] / 0.1), int(mask.shape[0] - ego[1] / 0.1)  # the devkit's MapMask pixel convention
        assert mask[row, col] == 255
        assert 0.01 < (mask > 0).mean() < 0.5


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def test_same_seed_same_bytes(tmp_path):
    a = write_dataset(tmp_path / "a", scenes=1, samples_per_scene=2, seed=7, image_size=(90, 160))
    write_dataset(tmp_path / "b", scenes=1, samples_per_scene=2, seed=7, image_size=(90, 160))
    write_dataset(tmp_path / "c", scenes=1, samples_per_scene=2, seed=8, image_size=(90, 160))
    assert a["splits"] == {"train": ["scene-0001"], "val": []}
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")


def test_val_scenes_are_the_last_scenes(tmp_path):
    summary = write_dataset(tmp_path / "a", scenes=3, samples_per_scene=1, seed=7, image_size=(45, 80), val_scenes=2)
    assert summary["splits"] == {"train": ["scene-0001"], "val": ["scene-0002", "scene-0003"]}
    assert json.loads((tmp_path / "a" / PARAMS_FILE).read_text())["val_scenes"] == 2
    with pytest.raises(ValueError, match="val_scenes=3"):
        write_dataset(tmp_path / "b", scenes=3, samples_per_scene=1, image_size=(45, 80), val_scenes=3)


def _cross_section(voxels: np.ndarray) -> np.ndarray:
    """(100,) the ground label most often met across the ego (LiDAR x from -25 to 25 m, |y| < 5 m), per 0.5 m of x;
    0 where no ground is labelled there. The LiDAR's x points right, across the road."""
    ground = np.isin(voxels[:, 3], [LABELS[n] for n in ("driveable_surface", "other_flat", "sidewalk", "terrain")])
    near = voxels[ground & (np.abs(voxels[:, 1] - 99.5) < 10)]
    profile = np.zeros(100, dtype=np.int64)
    for n, i in enumerate(range(50, 150)):
        labels = near[near[:, 0] == i, 3]
        profile[n] = np.bincount(labels).argmax() if len(labels) else 0
    return profile


def test_varied_world_draws_each_scene_its_own_street():
    """Scene 0 of seeds 0 and 1. Classic: one street, so the road's cross-section across the ego agrees over 94 %
    of its 50 m (cars on the road and the curve make the rest) and buildings stand in the same strips (their
    columns' IoU 0.26). Varied: 78 % (a 6.5 m and a 7.5 m road, other shoulders and sidewalks) and 0.02."""
    assert all(street_plan("classic", seed, index) is CLASSIC_PLAN for seed in (0, 1) for index in (0, 3))
    assert street_plan("varied", 0, 0) == street_plan("varied", 0, 0) != street_plan("varied", 1, 0)
    assert street_plan("varied", 0, 0) != street_plan("varied", 0, 1)
    measured = {}
    for world in WORLDS:
        occupancy = [SyntheticScene(seed, 0, 1, (18, 32), world).occupancy(0) for seed in (0, 1)]
        profiles = [_cross_section(v) for v in occupancy]
        buildings = [(_grid(v) == LABELS["manmade"]).any(axis=2) for v in occupancy]
        measured[world] = ((profiles[0] == profiles[1]).mean(),
                           (buildings[0] & buildings[1]).sum() / (buildings[0] | buildings[1]).sum())
    assert measured["classic"][0] > 0.9 and measured["varied"][0] < 0.85, measured
    assert measured["classic"][1] > 0.2 and measured["varied"][1] < 0.1, measured


def _prior_iou(world: str, ground: bool = True) -> float:
    """Geometric IoU (%) of the per-voxel frequency prior fitted on scenes 0-2 of seed 0 (one keyframe each)
    and scored on scene 3; without the ground classes in either when `ground` is False."""
    from sqs.eval.occupancy_floors import GROUND, LabelCounts, floors

    grids = [_grid(SyntheticScene(0, index, 1, (18, 32), world).occupancy(0)) for index in range(4)]
    if not ground:
        grids = [np.where(np.isin(g, GROUND), 0, g).astype(np.uint8) for g in grids]
    counts = LabelCounts()
    for grid in grids[:3]:
        counts.add(grid)
    return floors(counts, grids[3:])["frequency_prior"]["iou"]


def test_frequency_prior_cannot_find_the_varied_world():
    """Fitted on three scenes and scored on a fourth, the image-blind prior scores 51.8 % IoU in the classic
    world and 38.9 % in the varied one (measured; at 4 scenes x 4 keyframes, the demo's size: 52.3 and 37.6).
    What is left of it in the varied world is the ground layer, which the ground-only floor scores too (40.0
    here): without the ground classes the prior scores 35.2 % in the classic world, where buildings always
    stand in the same strips, and 0.3 % in the varied one."""
    classic, varied = _prior_iou("classic"), _prior_iou("varied")
    assert varied < 45.0 and varied < classic - 10.0, (classic, varied)
    classic, varied = _prior_iou("classic", ground=False), _prior_iou("varied", ground=False)
    assert varied < 2.0 and classic > 25.0, (classic, varied)


def test_world_is_a_synth_parameter(tmp_path):
    """`sqs synth --world` and the synth stage's `world` reach the generator, and the params file records a
    world other than classic (a classic dataset's files stay those written before worlds existed)."""
    from sqs.cli import main
    from sqs.config import OneOf
    from sqs.pipeline.stages import SynthParams

    assert SynthParams().world == "classic"
    checks = typing.get_type_hints(SynthParams, include_extras=True)["world"].__metadata__
    assert next(c for c in checks if isinstance(c, OneOf)).values == WORLDS
    args = ["--scenes", "1", "--samples-per-scene", "1", "--image-size", "18x32"]
    assert main(["synth", "--out", str(tmp_path / "v"), "--world", "varied", *args]) == 0
    assert main(["synth", "--out", str(tmp_path / "c"), *args]) == 0
    assert json.loads((tmp_path / "v" / PARAMS_FILE).read_text())["world"] == "varied"
    assert "world" not in json.loads((tmp_path / "c" / PARAMS_FILE).read_text())
    with pytest.raises(SystemExit) as done:
        main(["synth", "--out", str(tmp_path / "x"), "--world", "hilly", *args])
    assert done.value.code == 2
    with pytest.raises(ValueError, match="world='hilly'"):
        write_dataset(tmp_path / "y", scenes=1, samples_per_scene=1, image_size=(18, 32), world="hilly")
