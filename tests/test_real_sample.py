"""The real nuScenes keyframe in ../shared (mmdet3d info format): projection, alignment, flip, box conventions."""

import os
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from sqs.data.dataset import ShardDataset, flip_sample
from sqs.data.depth import project_depth, project_points
from sqs.data.images import ResizeCrop, decode_jpeg, resize_crop
from sqs.data.lidar import load_sweep
from sqs.data.mmdet3d import load_infos, read_samples

SAMPLE_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-sample"
PKL = SAMPLE_DIR / "n015-2018-07-24-11-22-45+0800.pkl"

pytestmark = pytest.mark.skipif(not PKL.exists(), reason="the real nuScenes sample is not beside the repository")


@pytest.fixture(scope="module")
def sample():
    (s,) = list(read_samples(PKL))
    return s


@pytest.fixture(scope="module")
def points(sample):
    return load_sweep(sample.lidar_path)


def test_reads_the_keyframe(sample, points):
    assert sample.token == "ca9a282c9e77460f8360f564131a8af5"
    assert [c.channel for c in sample.cameras][0] == "CAM_FRONT" and len(sample.cameras) == 6
    assert points.shape == (34688, 5)
    assert len(sample.boxes) == 69
    for cam in sample.cameras:  # a proper rigid transform with the camera ~1.5 m up, looking outwards
        R = cam.cam2lidar[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)


def test_thousands_of_points_per_camera_in_range(sample, points):
    for cam in sample.cameras:
        u, v, z = project_points(points, cam.cam2lidar, cam.intrinsics)
        inside = (z > 1.0) & (u >= 0) & (u < 1600) & (v >= 0) & (v < 900)
        assert inside.sum() > 2500, cam.channel
        depth = project_depth(points, cam.cam2lidar, cam.intrinsics, 900, 1600)
        valid = depth[depth > 0]
        assert valid.min() >= 1.0 and valid.max() < 50.0
        assert valid.size > 2000


def test_boxes_follow_mmdet3d_conventions(sample, points):
    """Counting the sweep's points inside each box reproduces num_lidar_pts: centre z, (l, w, h), yaw about z."""
    b = sample.boxes
    counts = []
    for centre, (w, l, h), yaw in zip(b.centers, b.sizes, b.yaws):
        d = points[:, :3] - centre
        along = d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw)
        across = -d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)
        counts.append(int(((abs(along) <= l / 2) & (abs(across) <= w / 2) & (abs(d[:, 2]) <= h / 2)).sum()))
    counts = np.array(counts)
    assert np.mean(counts == b.num_lidar_pts) > 0.8
    assert abs(counts.sum() - b.num_lidar_pts.sum()) < 0.05 * b.num_lidar_pts.sum()


def test_image_and_depth_stay_aligned_after_resize_and_crop(sample, points):
    rc = ResizeCrop.fit(900, 1600, 256, 704)
    assert (rc.scale, rc.crop_x, rc.crop_y) == (0.44, 0, 140)
    for cam in sample.cameras[:2]:
        # Depth: the adjusted intrinsics put every point where the resize-then-crop moves its full-size pixel.
        u, v, z = project_points(points, cam.cam2lidar, cam.intrinsics)
        u2, v2, _ = project_points(points, cam.cam2lidar, rc.intrinsics(cam.intrinsics))
        np.testing.assert_allclose(u2, rc.scale * u - rc.crop_x, atol=1e-9)
        np.testing.assert_allclose(v2, rc.scale * v - rc.crop_y, atol=1e-9)
        # Image: the reduced-size decode lands on the same pixels as a full decode resized the ordinary way.
        data = Path(cam.path).read_bytes()
        fast, h, w = decode_jpeg(data, rc.scale)
        fast = resize_crop(fast, h, w, rc)
        full = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        slow = cv2.resize(full, (704, 396), interpolation=cv2.INTER_AREA)[140:]
        assert fast.shape == slow.shape == (256, 704, 3)
        assert np.abs(fast.astype(int) - slow.astype(int)).mean() < 2.0
        # A shift by one pixel would be far worse than the decode difference: the test can see misalignment.
        assert np.abs(fast[:, 1:].astype(int) - slow[:, :-1].astype(int)).mean() > \
            2 * np.abs(fast.astype(int) - slow.astype(int)).mean()


def _item(sample, points, rc):
    K = np.stack([rc.intrinsics(c.intrinsics) for c in sample.cameras])
    c2l = np.stack([c.cam2lidar for c in sample.cameras])
    depth = np.stack([project_depth(points, T, k, rc.out_h, rc.out_w) for T, k in zip(c2l, K)])
    images = np.zeros((6, rc.out_h, rc.out_w, 3), np.uint8)
    boxes = {"centers": sample.boxes.centers, "sizes": sample.boxes.sizes, "yaws": sample.boxes.yaws,
             "velocities": sample.boxes.velocities, "labels": np.zeros(len(sample.boxes), np.int64)}
    return {"images": images, "depth": depth, "intrinsics": K, "cam2lidar": c2l, "boxes": boxes}


def test_flip_agrees_with_projection_and_round_trips(sample, points):
    rc = ResizeCrop.fit(900, 1600, 256, 704)
    item = _item(sample, points, rc)
    flipped = flip_sample(item)
    mirrored = points.copy()
    mirrored[:, 1] *= -1
    for c in range(6):
        R = flipped["cam2lidar"][c, :3, :3]
        assert np.linalg.det(R) == pytest.approx(1.0) and flipped["intrinsics"][c, 0, 0] > 0
        reprojected = project_depth(mirrored, flipped["cam2lidar"][c], flipped["intrinsics"][c], 256, 704)
        agree = reprojected == flipped["depth"][c]
        assert agree.mean() > 0.9999, f"camera {c}: {np.count_nonzero(~agree)} pixels differ"
    twice = flip_sample(flipped)
    for key in ("depth", "intrinsics", "cam2lidar"):
        np.testing.assert_allclose(twice[key], item[key], atol=1e-12)
    np.testing.assert_allclose(twice["boxes"]["centers"], item["boxes"]["centers"])
    np.testing.assert_allclose(twice["boxes"]["yaws"], item["boxes"]["yaws"])


def test_restricted_unpickler_refuses_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo owned",))

    bad = tmp_path / "evil.pkl"
    bad.write_bytes(pickle.dumps({"data_list": [Evil()]}))
    with pytest.raises(ValueError, match=r"refusing to unpickle (posix|nt)\.system"):
        load_infos(bad)
    assert load_infos(PKL)["metainfo"]["info_version"] == "1.1"


def test_ingest_real_sample_into_a_shard(ray_session, tmp_path, sample):
    from sqs.data.ingest import ingest

    summary = ingest(PKL, "mmdet3d", tmp_path / "out", progress=False)
    assert (summary.samples, summary.shards, summary.quarantined) == (1, 1, 0)
    ds = ShardDataset(tmp_path / "out")
    item = ds[0]
    assert item["images"].shape == (6, 256, 704, 3) and item["depth"].shape == (6, 256, 704)
    fraction = (item["depth"] > 0).float().mean().item()
    assert 0.01 < fraction < 0.03  # 1.5-2.5 % of pixels carry a return at 256x704
    assert item["depth"].max() <= 50.0 and item["depth"][item["depth"] > 0].min() >= 1.0
    flipped = ShardDataset(tmp_path / "out", flip_prob=1.0)[0]
    assert flipped["flipped"] and (flipped["depth"] == item["depth"].flip(-1)).all()
