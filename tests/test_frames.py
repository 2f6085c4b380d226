"""Compact images and camera sweeps: JPEG round trips, SparseBEV's past-frame rule, per-scene frame stores with
the nuScenes prev chain, and past frames whose lidar2img projects the scene as it was at their own time."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from sqs.data import past_frames
from sqs.data.dataset import ShardDataset
from sqs.data.frame_store import FRAME_SKIPPED, FRAMES_DIR, FrameStore
from sqs.data.image_codec import ImageCodec, decode, encode
from sqs.data.images import ResizeCrop, decode_jpeg, resize_crop
from sqs.data.ingest import SWEEP_SKIPPED, ingest
from sqs.data.nuscenes import read_samples
from sqs.data.synthetic.rig import CAMERAS
from sqs.data.synthetic.scene import SWEEPS_PER_INTERVAL, SyntheticScene

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-sample"
IMAGE = (72, 128)  # synthetic cameras (H, W)
SHARD = (48, 128)  # a crop only: the source bytes are kept
SMALL = (32, 88)  # a resize: re-encoded
KEYFRAMES = 3
# PSNR of the default JPEG quality against the lossless image, measured on the real keyframe at 256 x 704 by
# bench/data_scale.py (docs/storage.md: 42.2 dB); the test allows 1 dB for libjpeg-turbo builds.
MEASURED_PSNR_DB = 42.2


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse)) if mse > 0 else float("inf")


@pytest.fixture(scope="module")
def sweeps_root(tmp_path_factory):
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("sweeps")
    write_dataset(root, scenes=1, samples_per_scene=KEYFRAMES, seed=5, image_size=IMAGE, sweeps=True)
    return root


@pytest.fixture(scope="module")
def ingested(ray_session, sweeps_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("ingested")
    summary = ingest(sweeps_root, "nuscenes", out, image_size=SHARD, sweeps=True, progress=False)
    return out, summary


# -- JPEG ------------------------------------------------------------------------------------------------------


@pytest.mark.skipif(not SAMPLE.is_dir(), reason="the real nuScenes keyframe is not here")
def test_jpeg_round_trips_within_the_measured_psnr_and_a_crop_keeps_the_source_pixels():
    data = sorted(SAMPLE.glob("*CAM_FRONT__*.jpg"))[0].read_bytes()
    full, h, w = decode_jpeg(data)
    rc = ResizeCrop.fit(h, w, 256, 704)
    lossless = resize_crop(decode_jpeg(data, rc.scale)[0], h, w, rc)
    stored, corner = encode(data, lossless, rc, ImageCodec())
    back = decode(stored, corner, (256, 704))
    assert back.shape == lossless.shape and len(stored) < len(data)
    assert MEASURED_PSNR_DB - 1.0 <= psnr(back, lossless) < 60  # lossy, and as good as measured

    crop = ResizeCrop.fit(h, w, 864, 1600)  # the paper's input: scale 1, the top 36 rows cut
    stored, corner = encode(data, None, crop, ImageCodec())
    assert stored is data and tuple(corner) == (0, 36)
    assert np.array_equal(decode(stored, corner, (864, 1600)), full[36:])
    half = decode(stored, corner, (864, 1600), min_scale=0.5)  # a render target: libjpeg's DCT shrink by 2
    assert half.shape == (432, 800, 3)
    area = full[36:].reshape(432, 2, 800, 2, 3).mean(axis=(1, 3))
    assert psnr(half, area) > 30


def test_jpeg_shards_read_back_like_lossless_ones(ray_session, sweeps_root, tmp_path):
    jpeg = ingest(sweeps_root, "nuscenes", tmp_path / "j", image_size=SMALL, progress=False)
    lossless = ingest(sweeps_root, "nuscenes", tmp_path / "l", image_size=SMALL, image_codec="lossless",
                      progress=False)
    assert jpeg.samples == lossless.samples == KEYFRAMES
    a, b = ShardDataset(tmp_path / "j"), ShardDataset(tmp_path / "l")
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x["images"].shape == y["images"].shape == (6, *SMALL, 3)
        assert psnr(x["images"].numpy(), y["images"].numpy()) > 35
        assert torch.equal(x["depth"], y["depth"]) and torch.equal(x["intrinsics"], y["intrinsics"])
    table = pq.read_table(tmp_path / "l" / "samples.parquet")  # a format-1 output: no `frames` column
    pq.write_table(table.drop_columns(["frames"]), tmp_path / "l" / "samples.parquet")
    assert torch.equal(ShardDataset(tmp_path / "l")[0]["images"], b[0]["images"])
    with pytest.raises(ValueError, match="image codec"):
        ingest(sweeps_root, "nuscenes", tmp_path / "x", image_codec="png", progress=False)


# -- SparseBEV's past-frame rule -------------------------------------------------------------------------------


def test_past_frames_follow_sparsebevs_rule():
    rng = np.random.default_rng(0)
    assert past_frames.choose(0, 7, True, rng) == [0] * 7  # a scene's first keyframe: itself, repeated
    assert past_frames.choose(0, 7, False) == [0] * 7
    assert past_frames.choose(60, 7, False) == [6, 12, 18, 24, 30, 36, 42]  # test: every 6th frame
    assert past_frames.choose(20, 7, False) == [6, 12, 18, 20, 20, 20, 20]  # clipped to the earliest
    assert past_frames.choose(5, 7, True, rng) == [1, 2, 3, 4, 5, 5, 5]  # few: all, the earliest repeated
    assert past_frames.choose(7, 7, True, rng) == [1, 2, 3, 4, 5, 6, 7]
    intervals = set()
    for _ in range(200):
        back = past_frames.choose(100, 7, True, rng)
        step = back[0]
        assert back == [step * (k + 1) for k in range(7)]
        intervals.add(step)
    assert intervals == {4, 5, 6, 7, 8}  # one interval drawn from [4, 8]
    assert {past_frames.choose(20, 7, True, rng)[0] for _ in range(50)} == {2}  # 20 // 7 caps it
    present = np.ones((10, 2), dtype=bool)
    present[3, 1] = present[4, 1] = False  # camera 1's frames 3 and 4 could not be read
    rows = past_frames.rows(np.array([9, 9]), [6, 5, 9], present)
    assert rows.tolist() == [[3, 5], [4, 5], [0, 0]]  # stepped towards the keyframe to a frame that exists


# -- frame stores from nuScenes sweeps ----------------------------------------------------------------------------


def test_the_reader_follows_each_cameras_prev_chain_to_the_previous_keyframe(sweeps_root):
    samples = [s for s in read_samples(sweeps_root, "v1.0-mini", sweeps=True)]
    assert len(samples) == KEYFRAMES and all(not s.notes for s in samples)
    scene = SyntheticScene(5, 0, KEYFRAMES, IMAGE)
    for k, s in enumerate(samples):
        assert len(s.sweeps) == (0 if k == 0 else 6 * SWEEPS_PER_INTERVAL)
        lidar2global = scene.sensor2global(k, "LIDAR_TOP")
        for cam in s.sweeps:
            assert "/sweeps/" + cam.channel + "/" in cam.path and Path(cam.path).is_file()
            truth = np.linalg.inv(lidar2global) @ scene.camera2global_at(cam.channel, cam.timestamp)
            np.testing.assert_allclose(cam.cam2lidar, truth, atol=1e-6)
        for channel in CAMERAS:
            mine = [c.timestamp for c in s.sweeps if c.channel == channel]
            assert mine == sorted(mine, reverse=True)  # nearest first
            if k:
                expected = scene.sweep_us(channel)[(k - 1) * SWEEPS_PER_INTERVAL:k * SWEEPS_PER_INTERVAL]
                assert sorted(mine) == expected.tolist()
    assert not [s for s in read_samples(sweeps_root, "v1.0-mini") if s.sweeps]  # only when asked


def test_ingest_stores_every_frame_once_and_a_rerun_is_a_no_op(ray_session, sweeps_root, ingested):
    out, first = ingested
    assert (first.samples, first.quarantined) == (KEYFRAMES, 0)
    stores = list((out / FRAMES_DIR).iterdir())
    assert len(stores) == 1
    store = FrameStore(stores[0])
    frames = 1 + (KEYFRAMES - 1) * (SWEEPS_PER_INTERVAL + 1)
    assert len(store) == frames and store.present.all()
    files = json.loads((stores[0] / "zarr.json").read_text())["attributes"]["files"]
    assert len({f for row in files for f in row}) == frames * 6  # each camera frame once
    rows = pq.read_table(out / "samples.parquet").to_pylist()
    assert {r["frames"] for r in rows} == {stores[0].name}
    shard = next((out / "shards").iterdir())
    assert not (shard / "images").exists() and not (shard / "jpeg").exists()  # no second copy in the shards
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and "quarantine" not in p.name}
    again = ingest(sweeps_root, "nuscenes", out, image_size=SHARD, sweeps=True, progress=False)
    assert (again.samples, again.skipped_shards, again.quarantined) == (KEYFRAMES, 1, 0)
    changed = [p for p, t in before.items() if p.stat().st_mtime_ns != t and p.parent == stores[0]]
    assert not changed and list((out / FRAMES_DIR).iterdir()) == stores


def test_past_frames_project_the_scene_as_it_was_at_their_own_time(ingested):
    out, _ = ingested
    scene = SyntheticScene(5, 0, KEYFRAMES, IMAGE)
    k = KEYFRAMES - 1
    ds = ShardDataset(out, past_frames=7, train=False)
    item, cameras = ds[k], ds.cameras_of(out, ds.rows[k]["shard"])
    assert item["past_images"].shape == (7, 6, *SHARD, 3)
    assert item["past_back"].tolist() == [6, 12, 12, 12, 12, 12, 12]  # 12 frames before: clipped
    lidar2global = scene.sensor2global(k, "LIDAR_TOP")
    rng = np.random.default_rng(0)
    moved = 0
    for p in (0, 1):
        for n, channel in enumerate(cameras):
            t = int(item["past_timestamps"][p, n])
            cam2global = scene.camera2global_at(channel, t)
            K = item["past_intrinsics"][p, n].numpy()
            uv = rng.uniform([0, 0], [SHARD[1], SHARD[0]], (40, 2))
            z = scene.depth_at(k, cam2global, K, uv, at_us=t)
            hit = z > 0
            assert hit.sum() >= 10  # the ground fills the lower half of every camera
            pixels = np.c_[uv[hit], np.ones(hit.sum())] * z[hit, None]
            cam = np.linalg.inv(K) @ pixels.T
            world = cam2global[:3, :3] @ cam + cam2global[:3, 3:]
            lidar = np.linalg.inv(lidar2global) @ np.r_[world, np.ones((1, world.shape[1]))]
            projected = item["past_lidar2img"][p, n].numpy() @ lidar
            np.testing.assert_allclose(projected[2], z[hit], atol=1e-6)
            np.testing.assert_allclose((projected[:2] / projected[2]).T, uv[hit], atol=1e-5)
            # the keyframe's own camera sees another view: ego motion separates the frames
            keyframe = item["lidar2img"][n].numpy() @ lidar
            moved += int(np.abs(keyframe[:2] / keyframe[2] - projected[:2] / projected[2]).max() > 1.0)
    assert moved >= 10
    first = ShardDataset(out, past_frames=7, train=True)[0]  # the scene's first keyframe: itself, 7 times
    assert first["past_back"].tolist() == [0] * 7
    assert torch.equal(first["past_images"][3], first["images"])


def test_a_missing_sweep_is_quarantined_and_the_loader_pads(ray_session, sweeps_root, tmp_path):
    root = tmp_path / "broken"
    shutil.copytree(sweeps_root, root)
    sweep = sorted((root / "sweeps" / "CAM_BACK").iterdir())[1]  # CAM_BACK's frame 2 in its chain
    sweep.unlink()
    rows = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    front = sorted((r for r in rows if "CAM_FRONT__" in r["filename"] and r["is_key_frame"] is False),
                   key=lambda r: r["timestamp"])
    front[2]["prev"] = "no-such-token"  # keyframe 1's walk back ends there: the two sweeps before are lost
    (root / "v1.0-mini" / "sample_data.json").write_text(json.dumps(rows))
    summary = ingest(root, "nuscenes", tmp_path / "out", image_size=SHARD, sweeps=True, progress=False)
    assert summary.samples == KEYFRAMES
    by_action = {q["action"]: q for q in summary.quarantine}
    assert set(by_action) == {FRAME_SKIPPED, SWEEP_SKIPPED} and len(summary.quarantine) == 2
    assert by_action[FRAME_SKIPPED]["file"] == str(sweep) and by_action[FRAME_SKIPPED]["field"] == "CAM_BACK.sweep"
    assert by_action[FRAME_SKIPPED]["reason"] == "file not found"
    assert by_action[SWEEP_SKIPPED]["field"] == f"sample_data[{front[2]['token']}].prev"
    assert len(pq.read_table(tmp_path / "out" / "quarantine.parquet")) == 2
    ds = ShardDataset(tmp_path / "out", past_frames=7, train=False)
    item = ds[KEYFRAMES - 1]
    store = ds._store(ds.rows[KEYFRAMES - 1]["frames"])
    n, f = store.cameras.index("CAM_BACK"), store.cameras.index("CAM_FRONT")
    assert store.present[:, n].tolist() == [i != 2 for i in range(len(store))]
    assert not store.present[11:, f].any() and store.present[:11, f].all()  # two frames fewer
    assert item["past_back"].tolist() == [6, 10, 10, 10, 10, 10, 10]  # the front camera has 10 frames before
    assert item["past_timestamps"][1, n] == store.timestamps[3, n]  # frame 2 is gone: padded from frame 3
    assert item["past_timestamps"][1, f] == store.timestamps[0, f]


def test_the_loader_is_safe_in_dataloader_workers(ingested):
    out, _ = ingested
    ds = ShardDataset(out, past_frames=7, train=True, seed=3)
    serial = [ds[i] for i in range(len(ds))]
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2, shuffle=False)
    for a, b in zip(serial, loader):
        assert a["token"] == b["token"] and a["past_back"].tolist() == b["past_back"].tolist()
        assert torch.equal(a["past_images"], b["past_images"]) and torch.equal(a["images"], b["images"])


def test_sweeps_leave_the_keyframes_as_they_were(sweeps_root, tmp_path):
    from sqs.data.synthetic import write_dataset

    write_dataset(tmp_path, scenes=1, samples_per_scene=KEYFRAMES, seed=5, image_size=IMAGE)
    for path in (tmp_path / "samples").rglob("*"):
        if path.is_file():
            assert path.read_bytes() == (sweeps_root / path.relative_to(tmp_path)).read_bytes(), path
    assert not (tmp_path / "sweeps").exists()
    plain = json.loads((tmp_path / "v1.0-mini" / "sample.json").read_text())
    assert plain == json.loads((sweeps_root / "v1.0-mini" / "sample.json").read_text())
    keyframes = [r for r in json.loads((sweeps_root / "v1.0-mini" / "sample_data.json").read_text())
                 if r["is_key_frame"]]
    for a, b in zip(json.loads((tmp_path / "v1.0-mini" / "sample_data.json").read_text()), keyframes):
        assert {k: v for k, v in a.items() if k not in ("prev", "next")} == \
               {k: v for k, v in b.items() if k not in ("prev", "next")}


@pytest.mark.skipif(not SAMPLE.is_dir(), reason="the real nuScenes keyframe is not here")
def test_sparsebev_sweep_entries_in_an_info_file_become_sweeps(ray_session, tmp_path):
    import pickle

    from sqs.data import mmdet3d

    pkl = next(SAMPLE.glob("*.pkl"))
    infos = mmdet3d.load_infos(pkl)
    for f in SAMPLE.iterdir():
        if f.suffix != ".pkl":
            (tmp_path / f.name).symlink_to(f)
    (key,) = list(mmdet3d.read_samples(pkl))
    lidar2global = key.ego2global @ key.lidar2ego
    sweeps = []
    for j in range(2):  # two sweeps, 0.08 s apart, the ego 1 m further back each
        entry = {}
        for cam in key.cameras:
            cam2global = lidar2global @ cam.cam2lidar
            cam2global[:3, 3] -= (j + 1) * cam2global[:3, :3] @ np.array([0.0, 0.0, 1.0])
            name = f"sweeps/{cam.channel}/sweep{j}__{cam.channel}.jpg"
            (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(cam.path, tmp_path / name)
            entry[cam.channel] = {"data_path": f"data/nuscenes/{name}", "timestamp": cam.timestamp - 83_000 * (j + 1),
                                  "sensor2global_rotation": cam2global[:3, :3].T,
                                  "sensor2global_translation": cam2global[:3, 3], "cam_intrinsic": cam.intrinsics}
        sweeps.append(entry)
    del sweeps[1]["CAM_BACK"]["sensor2global_rotation"]  # a damaged entry: CAM_BACK's sweeps end there
    infos["data_list"][0]["sweeps"] = sweeps
    with open(tmp_path / "infos_val.pkl", "wb") as f:
        pickle.dump(infos, f)
    (sample,) = list(mmdet3d.read_samples(tmp_path / "infos_val.pkl", sweeps=True))
    assert len(sample.sweeps) == 11 and [n.field for n in sample.notes] == \
           ["data_list[0].sweeps[1].CAM_BACK.sensor2global_rotation"]
    for cam in sample.sweeps:
        k = next(c for c in key.cameras if c.channel == cam.channel)
        back = round((k.timestamp - cam.timestamp) / 83_000)  # sweeps back: 1 or 2
        moved = k.cam2lidar.copy()
        moved[:3, 3] -= back * k.cam2lidar[:3, :3] @ [0, 0, 1.0]
        np.testing.assert_allclose(cam.cam2lidar, moved, atol=1e-6)  # the info file's float32 poses
        assert back in (1, 2) and Path(cam.path).parent.name == cam.channel
    summary = ingest(tmp_path / "infos_val.pkl", "mmdet3d", tmp_path / "out", image_size=(256, 704), sweeps=True,
                     progress=False)
    assert summary.samples == 1 and [q["action"] for q in summary.quarantine] == [SWEEP_SKIPPED]
    store = FrameStore(next((tmp_path / "out" / FRAMES_DIR).iterdir()))
    assert len(store) == 3 and int(store.present.sum()) == 17  # 6 keyframes and 11 sweeps, each once
    item = ShardDataset(tmp_path / "out", past_frames=2, train=False)[0]
    n = store.cameras.index("CAM_FRONT")
    assert item["past_back"].tolist() == [1, 1]  # CAM_BACK has only one frame before its keyframe
    assert item["past_timestamps"][0, n] == store.timestamps[1, n] == store.timestamps[2, n] - 83_000


def test_the_command_line_takes_sweeps_and_the_codec(tmp_path, capsys):
    from sqs.cli import build_parser, main

    args = build_parser().parse_args(["ingest", "--source", "s", "--format", "nuscenes", "--out", "o", "--sweeps",
                                      "--image-codec", "lossless", "--jpeg-quality", "80"])
    assert (args.sweeps, args.image_codec, args.jpeg_quality) == (True, "lossless", 80)
    for bad in (["--jpeg-quality", "101"], ["--image-codec", "png"]):
        with pytest.raises(SystemExit) as e:
            build_parser().parse_args(["ingest", "--source", "s", "--format", "nuscenes", "--out", "o", *bad])
        assert e.value.code == 2
    assert main(["synth", "--out", str(tmp_path), "--scenes", "1", "--samples-per-scene", "2", "--image-size",
                 "18x32", "--sweeps"]) == 0
    assert "with 30 camera sweeps" in capsys.readouterr().out
    assert len(list((tmp_path / "sweeps" / "CAM_FRONT").iterdir())) == SWEEPS_PER_INTERVAL
