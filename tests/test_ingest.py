"""Ingest on synthetic nuScenes-layout data: shards round-trip, reruns, killed writers and every kind of bad input."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from sqs.data.dataset import ShardDataset
from sqs.data.ingest import KEPT_WITHOUT_OCCUPANCY, SKIPPED, ingest
from sqs.data.shard import read_shard, write_shard
from nuscenes_tables import keyframe_files

IMAGE = (180, 320)  # synthetic camera images (H, W)
SHARD = (64, 176)  # shard images


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("synthetic")
    write_dataset(root, scenes=2, samples_per_scene=6, seed=3, image_size=IMAGE)
    return root


def _ingest(root, out, **kw):
    kw.setdefault("image_size", SHARD)
    kw.setdefault("shard_size", 4)
    return ingest(root, "nuscenes", out, occupancy_root=root / "surroundocc" / "samples", progress=False, **kw)


def test_shards_round_trip_exactly(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {
        "images": rng.integers(0, 256, (3, 6, 8, 12, 3), dtype=np.uint8),
        "depth": rng.uniform(0, 50, (3, 6, 8, 12)).astype(np.float16),
        "intrinsics": rng.normal(size=(3, 6, 3, 3)),
        "cam2lidar": rng.normal(size=(3, 6, 4, 4)),
        "occupancy": rng.integers(0, 17, (3, 4, 4, 2), dtype=np.uint8),
    }
    write_shard(tmp_path / "s.zarr", arrays, {"tokens": ["a", "b", "c"], "cameras": ["X"] * 6})
    back, attrs = read_shard(tmp_path / "s.zarr")
    assert set(back) == set(arrays)
    for k, v in arrays.items():
        assert back[k].dtype == v.dtype and np.array_equal(back[k], v), k
    assert attrs["tokens"] == ["a", "b", "c"]
    assert [p.name for p in tmp_path.iterdir()] == ["s.zarr"]


def test_ingest_lands_every_sample_and_reruns_as_a_no_op(ray_session, synthetic, tmp_path):
    out = tmp_path / "out"
    first = _ingest(synthetic, out)
    assert (first.samples, first.shards, first.quarantined, first.skipped_shards) == (12, 3, 0, 0)
    table = pq.read_table(out / "samples.parquet").to_pylist()
    assert len(table) == 12 and {r["split"] for r in table} == {"train", "val"}
    assert all(r["box_label"] for r in table)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["summary"]["samples"] == 12 and len(manifest["shards"]) == 3
    shards = sorted((out / "shards").iterdir())
    stamps = [p.stat().st_mtime_ns for p in shards]

    second = _ingest(synthetic, out)
    assert (second.samples, second.skipped_shards) == (12, 3)
    assert [p.stat().st_mtime_ns for p in sorted((out / "shards").iterdir())] == stamps
    assert repr(pq.read_table(out / "samples.parquet").to_pylist()) == repr(table)  # repr: nan == nan

    ds = ShardDataset(out, split="train")
    item = ds[0]
    assert item["images"].shape == (6, *SHARD, 3) and item["occupancy"].shape == (200, 200, 16)
    assert (item["depth"] > 0).any()


def test_changed_parameters_rewrite_the_shards(ray_session, synthetic, tmp_path):
    out = tmp_path / "out"
    _ingest(synthetic, out, shard_size=6)
    changed = _ingest(synthetic, out, shard_size=6, depth_range=(1.0, 30.0))
    assert changed.skipped_shards == 0 and changed.shards == 2
    assert len(list((out / "shards").iterdir())) == 2  # the old shards are gone, not orphaned
    depth = ShardDataset(out)[0]["depth"]
    assert depth.max() < 30.1


def test_a_writer_killed_mid_write_leaves_no_partial_shard(ray_session, synthetic, tmp_path):
    """The task dies after writing its data but before the rename; Ray retries it; readers never see a part."""
    import ray

    marker = tmp_path / "died-once"
    shard = tmp_path / "shards" / "shard_00000_x.zarr"
    shard.parent.mkdir()

    @ray.remote(num_cpus=1, max_retries=2)
    def write_or_die(path, marker):
        import os as _os

        from sqs.data import shard as shard_module

        rename = _os.rename

        def die_first_time(src, dst):
            if not Path(marker).exists():
                Path(marker).touch()
                assert any(".tmp-" in p.name for p in Path(src).parent.iterdir())
                assert not Path(dst).exists()
                _os._exit(1)  # the worker process dies here, as under SIGKILL or an OOM kill
            rename(src, dst)

        shard_module.os.rename = die_first_time
        try:
            shard_module.write_shard(path, {"images": np.ones((2, 1, 4, 4, 3), np.uint8)}, {"tokens": ["a", "b"]})
        finally:
            shard_module.os.rename = rename
        return sorted(p.name for p in Path(path).parent.iterdir())

    names = ray.get(write_or_die.remote(str(shard), str(marker)))
    assert marker.exists()  # the first attempt died
    assert "shard_00000_x.zarr" in names  # the retry completed it
    leftovers = [n for n in names if ".tmp-" in n]
    assert len(leftovers) == 1  # only the dead attempt's temporary, which no reader opens
    # The next ingest into this folder clears such leftovers before it starts.
    from sqs.data.shard import remove_stale_temporaries

    assert remove_stale_temporaries(shard.parent) == leftovers
    assert sorted(p.name for p in shard.parent.iterdir()) == ["shard_00000_x.zarr"]


def _edit_table(root: Path, name: str, edit, version="v1.0-mini"):
    path = root / version / f"{name}.json"
    rows = json.loads(path.read_text())
    for row in rows:
        edit(row)
    path.write_text(json.dumps(rows))


def test_every_kind_of_bad_input_is_quarantined_and_the_rest_lands(ray_session, synthetic, tmp_path):
    import cv2

    root = tmp_path / "broken"
    shutil.copytree(synthetic, root)
    samples = keyframe_files(root)
    assert len(samples) == 12
    expected = {}  # sample token -> a phrase its quarantine reason must contain

    def corrupt(i, what, phrase, fn):
        token, files = samples[i]
        fn(token, files)
        expected[token] = (what, phrase)

    cam = lambda files: root / files["CAM_FRONT"]["filename"]  # noqa: E731
    lidar = lambda files: root / files["LIDAR_TOP"]["filename"]  # noqa: E731
    corrupt(0, "corrupt jpeg", "corrupt JPEG", lambda t, f: cam(f).write_bytes(bytes(range(256)) * 12))
    corrupt(1, "truncated jpeg", "truncated", lambda t, f: cam(f).write_bytes(cam(f).read_bytes()[:2000]))
    corrupt(2, "missing jpeg", "not found", lambda t, f: cam(f).unlink())
    corrupt(3, "truncated sweep", "truncated LiDAR", lambda t, f: lidar(f).write_bytes(lidar(f).read_bytes()[:-7]))
    corrupt(4, "empty sweep", "empty LiDAR", lambda t, f: lidar(f).write_bytes(b""))
    small = cv2.imencode(".jpg", np.zeros((IMAGE[0] // 2, IMAGE[1] // 2, 3), np.uint8))[1].tobytes()
    corrupt(5, "image size", "the tables say", lambda t, f: cam(f).write_bytes(small))

    def nan_pose(t, f):
        pose = f["CAM_BACK"]["ego_pose_token"]
        _edit_table(root, "ego_pose", lambda r: r.update(rotation=[float("nan")] * 4) if r["token"] == pose else 0)

    corrupt(6, "non-finite calibration", "finite", nan_pose)

    def dangling(t, f):
        sd = f["CAM_FRONT_LEFT"]["token"]
        _edit_table(root, "sample_data", lambda r: r.update(ego_pose_token="f" * 32) if r["token"] == sd else 0)

    corrupt(7, "dangling token", "dangling token", dangling)

    def escape(t, f):
        sd = f["CAM_BACK_LEFT"]["token"]
        _edit_table(root, "sample_data",
                    lambda r: r.update(filename="../../../etc/passwd") if r["token"] == sd else 0)

    corrupt(8, "path escape", "escapes the data root", escape)
    # An occupancy file that is missing costs the sample its labels, not the sample.
    occ_token, occ_files = samples[9]
    (root / "surroundocc" / "samples" / (Path(occ_files["LIDAR_TOP"]["filename"]).name + ".npy")).unlink()

    out = tmp_path / "out"
    summary = _ingest(root, out)
    quarantine = pq.read_table(out / "quarantine.parquet").to_pylist()
    by_sample = {q["sample"]: q for q in quarantine}
    for token, (what, phrase) in expected.items():
        assert token in by_sample, f"{what} was not quarantined"
        q = by_sample[token]
        assert phrase in q["reason"], f"{what}: {q}"
        assert q["action"] == SKIPPED and q["field"]
    assert by_sample[occ_token]["action"] == KEPT_WITHOUT_OCCUPANCY
    assert by_sample[occ_token]["field"] == "occupancy"
    landed = {r["token"] for r in pq.read_table(out / "samples.parquet").to_pylist()}
    assert landed == {t for t, _ in samples} - set(expected)
    assert summary.samples == 3 and summary.quarantined == 10
    assert "quarantined" in str(summary)

    with pytest.raises(ValueError, match="--strict: 10 inputs quarantined"):
        _ingest(root, tmp_path / "strict", strict=True)
    assert len(pq.read_table(tmp_path / "strict" / "samples.parquet")) == 3  # written before it failed


def test_dataset_is_safe_in_dataloader_workers(ray_session, synthetic, tmp_path):
    import torch

    out = tmp_path / "out"
    _ingest(synthetic, out)
    ds = ShardDataset(out, flip_prob=0.5, seed=1)
    ds[0]  # open a store in the parent first: workers must not reuse it across the fork
    direct = [ds[i] for i in range(len(ds))]
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2, shuffle=False)
    for a, b in zip(direct, loader):
        assert a["token"] == b["token"] and a["flipped"] == b["flipped"]
        assert torch.equal(a["images"], b["images"]) and torch.equal(a["depth"], b["depth"])
    assert 0 < sum(d["flipped"] for d in direct) < len(direct)


def _lidar_winners(points, cam2lidar, K, depth):
    """uv (M, 2) and z (M,) of the returns that won their pixel of `depth` (H, W)."""
    from sqs.data.depth import project_points

    u, v, z = project_points(points, cam2lidar, K)
    h, w = depth.shape
    inside = (z >= 1.0) & (z < 50.0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z = u[inside], v[inside], z[inside]
    won = depth[v.astype(int), u.astype(int)] == z.astype(np.float32)
    return np.stack([u[won], v[won]], axis=1), z[won]


def test_projected_depth_matches_the_ray_cast_scene(synthetic):
    """Each depth pixel holds the return whose ray, cast from the camera at its own time, hits the scene at that z."""
    from sqs.data.depth import project_depths
    from sqs.data.geometry import invert
    from sqs.data.images import ResizeCrop
    from sqs.data.lidar import load_sweep
    from sqs.data.nuscenes import read_samples
    from sqs.data.synthetic import load_scene, raycast_depth_at

    rc = ResizeCrop.fit(IMAGE[0], IMAGE[1], *SHARD)
    errors, naive_errors = [], []
    for s in list(read_samples(synthetic, "v1.0-mini"))[:3]:
        points = load_sweep(s.lidar_path)
        scene, _ = load_scene(synthetic, s.token)
        Ks = np.stack([rc.intrinsics(c.intrinsics) for c in s.cameras])
        c2l = np.stack([c.cam2lidar for c in s.cameras])
        depth = project_depths(points, c2l, Ks, *SHARD)
        for c, cam in enumerate(s.cameras):
            uv, z = _lidar_winners(points, c2l[c], Ks[c], depth[c])
            errors.append(np.abs(raycast_depth_at(synthetic, s.token, cam.channel, uv, intrinsics=Ks[c]) - z))
            # Without the ego motion between the LiDAR and camera times the same check must fail visibly,
            # or this test could not tell the devkit's chain from a naive one.
            naive = invert(s.lidar2ego) @ scene.rig[cam.channel].sensor2ego
            uv, z = _lidar_winners(points, naive, Ks[c], project_depths(points, naive[None], Ks[c:c + 1], *SHARD)[0])
            naive_errors.append(np.abs(raycast_depth_at(synthetic, s.token, cam.channel, uv, intrinsics=Ks[c]) - z))
    errors, naive_errors = np.concatenate(errors), np.concatenate(naive_errors)
    assert errors.size > 500
    assert np.median(errors) < 0.01, f"median |depth - ray-cast| = {np.median(errors):.4f} m"
    assert np.mean(errors < 0.01) > 0.9  # the rest: returns the camera cannot see (parallax between the sensors)
    # A flat road looks the same from a camera a few decimetres along it, so only part of the naive error shows.
    assert np.mean(naive_errors < 0.01) < np.mean(errors < 0.01) - 0.1


def _corners(centre, size, yaw):
    """(8, 3) corners of a box: centre (3,), size (w, l, h), yaw about z."""
    w, l, h = size
    x, y, z = np.meshgrid([-l / 2, l / 2], [-w / 2, w / 2], [-h / 2, h / 2], indexing="ij")
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    return local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + centre


def test_boxes_are_where_the_scene_put_them(synthetic):
    """Reader boxes (LiDAR frame) equal the scene's actors, and each actor's pixels lie inside its projected box."""
    from sqs.data.depth import project_points
    from sqs.data.geometry import apply, invert
    from sqs.data.nuscenes import read_samples
    from sqs.data.synthetic import load_scene

    checked = 0
    for s in list(read_samples(synthetic, "v1.0-mini"))[:2]:
        scene, k = load_scene(synthetic, s.token)
        global2lidar = invert(scene.sensor2global(k, "LIDAR_TOP"))
        shapes, _, actor_of_shape = scene.shapes(k)
        t = scene.keyframe_seconds(k)
        actors = scene.annotated_actors(k)
        assert len(s.boxes) == len(actors)
        box_of_actor = {}
        for a in actors:
            truth = scene.world.actors[a].box(scene.road, t)
            centre = apply(global2lidar, np.asarray(truth.centre)[None])[0]
            j = int(np.argmin(np.linalg.norm(s.boxes.centers - centre, axis=1)))
            np.testing.assert_allclose(s.boxes.centers[j], centre, atol=1e-6)
            l, w, h = 2 * np.asarray(truth.half)
            np.testing.assert_allclose(s.boxes.sizes[j], [w, l, h], atol=1e-6)
            yaw = truth.yaw + np.arctan2(global2lidar[1, 0], global2lidar[0, 0])
            assert np.cos(s.boxes.yaws[j] - yaw) > 1 - 1e-9
            box_of_actor[a] = j
        for cam in s.cameras:
            cam2global = scene.sensor2global(k, cam.channel)
            hits, _ = scene.cast_camera(k, cam2global, cam.intrinsics, cam.height, cam.width)
            shape_index = hits.shape.reshape(cam.height, cam.width)
            actor_image = np.where(shape_index >= 0, np.asarray(actor_of_shape)[np.maximum(shape_index, 0)], -1)
            for a, j in box_of_actor.items():
                rows, cols = np.nonzero(actor_image == a)
                if len(rows) < 5:
                    continue
                u, v, z = project_points(_corners(s.boxes.centers[j], s.boxes.sizes[j], s.boxes.yaws[j]),
                                         cam.cam2lidar, cam.intrinsics)
                if (z <= 0.1).any():
                    continue  # a box straddling the image plane has no bounded projection
                assert cols.min() + 0.5 >= u.min() - 1 and cols.max() + 0.5 <= u.max() + 1, (cam.channel, a)
                assert rows.min() + 0.5 >= v.min() - 1 and rows.max() + 0.5 <= v.max() + 1, (cam.channel, a)
                checked += 1
    assert checked >= 5


def test_inspect_draws_every_camera_beside_its_depth(ray_session, synthetic, tmp_path, capsys):
    import cv2

    from sqs.cli import main

    out = tmp_path / "out"
    _ingest(synthetic, out)
    png = tmp_path / "sample.png"
    assert main(["inspect", str(out), "--sample", "1", "--out", str(png)]) == 0
    assert "12 samples (train 6, val 6) in 3 shards; 0 quarantined" in capsys.readouterr().out
    picture = cv2.imread(str(png))
    assert picture.shape == (6 * SHARD[0], 2 * SHARD[1], 3)
    assert main(["inspect", str(out), "--sample", "99"]) == 1
