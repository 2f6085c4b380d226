"""Storage and loading at the paper's sizes: bytes per keyframe and loader keyframes/s per core (issue #17).

    python bench/data_scale.py [--runs 5] [--loads 12] [--skip-loss]

Prints JSON lines. Inputs are the real keyframe in ../shared/data/nuscenes-sample (six 1600x900 JPEGs, a LiDAR
sweep, an mmdet3d info pickle). It has no camera sweeps, so the sweeps are its own six JPEGs again, listed in
SparseBEV's info layout (sqs/data/mmdet3d.py) with the ego 1 m further back per frame: each stored frame then
costs what a real frame of the same scene costs (every frame is coded on its own), and the loader reads and
decodes as many bytes as it would. Lines:

  quality      per JPEG quality, at 256x704 (re-encoded; 864x1600 keeps the source bytes, see
               sqs/data/image_codec.py): bytes per keyframe, PSNR against the lossless image, and the relative
               change of one pre-training step's loss (the demo network, a fixed seed, the same batch lossless
               and JPEG-coded) beside the change a horizontal flip of the batch makes, for scale
  shard        bytes per keyframe of a shard by array (images, depth, occupancy, the rest) at 864x1600 and
               256x704, JPEG and lossless, beside the keyframe's source JPEG bytes; occupancy is a 200x200x16
               SurroundOcc grid of a synthetic keyframe (the real sample has none); target: <= 1.5x the source
               at 864x1600
  frame_store  bytes per keyframe of a frame store with sweeps (6 camera frames per keyframe: 12 Hz cameras,
               2 Hz keyframes) beside the source JPEG bytes of those frames; target: <= 1x at 256x704
  loader       keyframes/s in one process (one core: torch, OpenCV and libjpeg single-threaded) reading
               ShardDataset items: 864x1600 keyframes, 864x1600 with 432x800 render targets, and 256x704 with
               7 past frames (8 frames, SparseBEV's test rule), beside decoding the source JPEGs those items need
               (full size; and at 256x704 also libjpeg's reduced decode and the resize, the cheapest way to read
               them from the source); targets: >= 3/s at 864x1600 and >= 2/s at 256x704 x 8 frames
  frame_store_write  frames/s one core writes into a frame store (read, decode, resize/crop, encode), medians of
               `--runs` // 2 runs: the sweep part of ingest's core-hours
Rates are medians of `--runs` runs of `--loads` items each.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT.parent / "shared" / "data" / "nuscenes-sample"
PKL = SAMPLE / "n015-2018-07-24-11-22-45+0800.pkl"
sys.path.insert(0, str(ROOT))

from sqs.data import mmdet3d  # noqa: E402
from sqs.data.image_codec import DEFAULT_QUALITY, ImageCodec, decode, encode  # noqa: E402
from sqs.data.images import ResizeCrop, decode_jpeg, resize_crop  # noqa: E402

PAPER, SMALL = (864, 1600), (256, 704)
FRAMES_PER_KEYFRAME = 6  # camera frames a scene stores per keyframe: 12 Hz cameras, 2 Hz keyframes
QUALITIES = (75, 85, 90, 95)


def emit(**row) -> None:
    print(json.dumps(row), flush=True)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return round(10 * np.log10(255.0**2 / mse), 2) if mse else float("inf")


def source_files() -> list[Path]:
    (key,) = list(mmdet3d.read_samples(PKL))
    return [Path(c.path) for c in key.cameras]


def lossless(data: bytes, size: tuple[int, int]) -> tuple[np.ndarray, ResizeCrop]:
    h, w = 900, 1600
    rc = ResizeCrop.fit(h, w, *size)
    return resize_crop(decode_jpeg(data, rc.scale)[0], h, w, rc), rc


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


# -- the data set: the real keyframe with `sweeps` stand-in sweeps in SparseBEV's info layout --------------------


def make_source(folder: Path, sweeps: int) -> Path:
    infos = mmdet3d.load_infos(PKL)
    for f in SAMPLE.iterdir():
        if f.suffix != ".pkl":
            (folder / f.name).symlink_to(f)
    (key,) = list(mmdet3d.read_samples(PKL))
    lidar2global = key.ego2global @ key.lidar2ego
    entries = []
    for j in range(sweeps):
        entry = {}
        for cam in key.cameras:
            cam2global = lidar2global @ cam.cam2lidar
            cam2global[:3, 3] -= (j + 1) * cam2global[:3, :3] @ np.array([0.0, 0.0, 1.0])
            name = f"sweeps/{cam.channel}/sweep{j:02d}__{cam.channel}.jpg"
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            (folder / name).symlink_to(cam.path)
            entry[cam.channel] = {"data_path": name, "timestamp": cam.timestamp - 83_333 * (j + 1),
                                  "sensor2global_rotation": cam2global[:3, :3].T,
                                  "sensor2global_translation": cam2global[:3, 3], "cam_intrinsic": cam.intrinsics}
        entries.append(entry)
    infos["data_list"][0]["sweeps"] = entries
    path = folder / "infos_val.pkl"
    with open(path, "wb") as f:
        pickle.dump(infos, f)
    return path


# -- JPEG quality ------------------------------------------------------------------------------------------------


def quality_rows(files: list[Path], skip_loss: bool) -> None:
    sources = [f.read_bytes() for f in files]
    pixels = [lossless(d, SMALL) for d in sources]
    base = np.stack([p for p, _ in pixels])
    step = None if skip_loss else loss_of_step()
    base_loss = step(base, flip=False) if step else None
    flip_change = abs(step(base, flip=True) - base_loss) / base_loss if step else None
    for q in QUALITIES:
        coded = [encode(d, p, rc, ImageCodec(quality=q))[0] for d, (p, rc) in zip(sources, pixels)]
        back = np.stack([decode(c, (0, 0), SMALL) for c in coded])
        row = {"bench": "quality", "size": list(SMALL), "quality": q, "default": q == DEFAULT_QUALITY,
               "bytes_per_keyframe": sum(map(len, coded)), "source_bytes": sum(map(len, sources)),
               "psnr_db": psnr(back, base), "psnr_db_worst_camera": min(psnr(b, a) for a, b in zip(base, back))}
        if step:
            row["loss_change"] = round(abs(step(back, flip=False) - base_loss) / base_loss, 6)
            row["loss_change_of_a_flip"] = round(flip_change, 6)
        emit(**row)


def loss_of_step():
    """A function: (6, 256, 704, 3) uint8 images -> one pre-training step's loss on the real keyframe."""
    import torch

    from sqs.data.depth import project_depths
    from sqs.data.lidar import load_sweep
    from sqs.data.resize import network_inputs
    from sqs.model.pretrainer import SQSPretrainer
    from sqs.train.pretrain_config import PretrainConfig
    from sqs.train.reconstruction_loss import reconstruction_loss

    (key,) = list(mmdet3d.read_samples(PKL))
    rc = ResizeCrop.fit(900, 1600, *SMALL)
    K = torch.from_numpy(np.stack([rc.intrinsics(c.intrinsics) for c in key.cameras]))[None]
    cam2lidar = torch.from_numpy(np.stack([c.cam2lidar for c in key.cameras]))[None]
    depth = project_depths(load_sweep(key.lidar_path), cam2lidar[0].numpy(), K[0].numpy(), *SMALL, (1.0, 50.0))
    depth = torch.from_numpy(depth.astype(np.float32))[None]
    cfg = PretrainConfig(preset="demo")
    torch.manual_seed(0)
    model = SQSPretrainer(cfg.model).eval()

    def step(images: np.ndarray, flip: bool) -> float:
        imgs = torch.from_numpy(np.ascontiguousarray(images[:, :, ::-1] if flip else images))[None]
        d = depth.flip(-1) if flip else depth
        Kf = K.clone()
        if flip:
            Kf[..., 0, 2] = SMALL[1] - Kf[..., 0, 2]
        mirror_w, mirror_c = torch.diag(torch.tensor([1.0, -1, 1, 1], dtype=torch.float64)), \
            torch.diag(torch.tensor([-1.0, 1, 1, 1], dtype=torch.float64))
        c2l = mirror_w @ cam2lidar @ mirror_c if flip else cam2lidar
        with torch.no_grad():
            torch.manual_seed(1)
            x, k = network_inputs(imgs, Kf, cfg.input_size)
            out = model(x, k, c2l)
            return float(reconstruction_loss(out.gaussians, imgs, d, Kf, c2l, cfg.loss).total)

    return step


# -- bytes -------------------------------------------------------------------------------------------------------


def storage_rows(work: Path, pkl_plain: Path, pkl_sweeps: Path, occupancy_bytes: int) -> dict:
    from sqs.data.ingest import ingest

    files = source_files()
    source = sum(f.stat().st_size for f in files)
    outs = {}
    for size in (PAPER, SMALL):
        for codec in ("jpeg", "lossless"):
            out = work / f"shard_{codec}_{size[0]}"
            ingest(pkl_plain, "mmdet3d", out, image_size=size, image_codec=codec, progress=False)
            shard = next((out / "shards").iterdir())
            arrays = {p.name: du(p) for p in shard.iterdir() if p.is_dir()}
            images = sum(v for k, v in arrays.items() if k in ("images", "jpeg", "jpeg_length", "jpeg_corner"))
            depth, rest = arrays["depth"], sum(v for k, v in arrays.items() if k not in
                                                ("images", "jpeg", "jpeg_length", "jpeg_corner", "depth"))
            total = images + depth + occupancy_bytes + rest
            emit(bench="shard", size=list(size), codec=codec, images_bytes=images, depth_bytes=depth,
                 occupancy_bytes=occupancy_bytes, other_bytes=rest, bytes_per_keyframe=total,
                 source_jpeg_bytes=source, ratio_to_source=round(total / source, 3),
                 target="<= 1.5x source" if size == PAPER else None,
                 met=(total <= 1.5 * source) if size == PAPER else None)
            outs[(size, codec)] = out
        out = work / f"frames_{size[0]}"
        ingest(pkl_sweeps, "mmdet3d", out, image_size=size, sweeps=True, progress=False)
        store = next((out / "frames").iterdir())
        frames = int(np.asarray(__import__("zarr").open_group(str(store), mode="r")["present"][...]).sum())
        per_frame = du(store) / frames
        per_keyframe = per_frame * FRAMES_PER_KEYFRAME * len(files)
        covered = source * FRAMES_PER_KEYFRAME
        emit(bench="frame_store", size=list(size), frames=frames, bytes_per_frame=round(per_frame),
             bytes_per_keyframe=round(per_keyframe), source_jpeg_bytes_of_those_frames=covered,
             ratio_to_source=round(per_keyframe / covered, 3), target="<= 1x source" if size == SMALL else None,
             met=(per_keyframe <= covered) if size == SMALL else None)
        outs[(size, "frames")] = out
    return outs


def occupancy_bytes(work: Path) -> int:
    """Stored bytes of one synthetic keyframe's SurroundOcc grid in a shard."""
    from sqs.data.ingest import ingest
    from sqs.data.synthetic import write_dataset

    write_dataset(work / "synth", scenes=1, samples_per_scene=1, image_size=(90, 160))
    out = work / "synth_out"
    ingest(work / "synth", "nuscenes", out, image_size=(64, 176), occupancy_root=work / "synth/surroundocc/samples",
           progress=False)
    return du(next((out / "shards").iterdir()) / "occupancy")


# -- loader ------------------------------------------------------------------------------------------------------


def paired(fn, baselines: dict, loads: int, runs: int) -> dict:
    """Runs of `fn` and of each baseline, alternated (so a busy machine slows them alike): medians of each one's
    items/s, all of fn's runs, and the median of fn's rate over each baseline's in the same round."""
    for f in (fn, *baselines.values()):
        f()  # opens the stores, warms the page cache
    rates = {name: [] for name in ("case", *baselines)}
    for _ in range(runs):
        for name, f in (("case", fn), *baselines.items()):
            t = time.perf_counter()
            for _ in range(loads):
                f()
            rates[name].append(loads / (time.perf_counter() - t))
    out = {"case": statistics.median(rates["case"]), "runs": [round(r, 2) for r in rates["case"]]}
    for name in baselines:
        out[name] = statistics.median(rates[name])
        out[name + "_ratio"] = statistics.median(a / b for a, b in zip(rates["case"], rates[name]))
    return out


def loader_rows(outs: dict, runs: int, loads: int) -> None:
    from sqs.data.dataset import ShardDataset

    sources = [f.read_bytes() for f in source_files()]
    rc = ResizeCrop.fit(900, 1600, *SMALL)
    full = lambda: [decode_jpeg(d) for d in sources]  # noqa: E731
    reduced = lambda: [resize_crop(decode_jpeg(d, rc.scale)[0], 900, 1600, rc) for d in sources]  # noqa: E731
    cases = [
        ("864x1600", ShardDataset(outs[(PAPER, "jpeg")]), 1, 3.0, {"full": full}),
        ("864x1600 + 432x800 targets", ShardDataset(outs[(PAPER, "jpeg")], target_scale=0.5), 1, None,
         {"full": full}),
        ("256x704 x 8 frames", ShardDataset(outs[(SMALL, "frames")], past_frames=7, train=False), 8, 2.0,
         {"full": full, "reduced": reduced}),
    ]
    for name, ds, frames, target, baselines in cases:
        # a baseline decodes one keyframe's six source JPEGs: `frames` of them make one item
        m = paired(lambda: ds[0], baselines, loads, runs)
        row = {"bench": "loader", "case": name, "keyframes_per_s": round(m["case"], 2), "runs": m["runs"]}
        for b in baselines:
            what = {"full": "source_full_decode", "reduced": "source_reduced_decode_resize"}[b]
            row[f"{what}_keyframes_per_s"] = round(m[b] / frames, 2)
            row[f"ratio_to_{what}"] = round(m[b + "_ratio"] * frames, 2)
        if target:
            row |= {"target_per_core": target, "met": m["case"] >= target}
        emit(**row)


def frame_store_write_rows(pkl_sweeps: Path, work: Path, runs: int) -> None:
    """Frames/s one core writes into a frame store (read, decode, resize/crop, encode), for ingest core-hours."""
    from sqs.data.frame_store import scene_frames, write_frame_store
    from sqs.data.ingest import read_source

    samples, _ = read_source(pkl_sweeps, "mmdet3d", sweeps=True)
    frames = scene_frames(samples, [c.channel for c in samples[0].cameras])
    count = sum(len(f) for f in frames.values())
    for size in (PAPER, SMALL):
        rates = []
        for r in range(runs):
            t = time.perf_counter()
            write_frame_store(work / f"write_{size[0]}_{r}.zarr", "bench", frames, size, ImageCodec())
            rates.append(count / (time.perf_counter() - t))
        emit(bench="frame_store_write", size=list(size), frames=count, frames_per_s=round(statistics.median(rates), 1),
             runs=[round(x, 1) for x in rates])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--loads", type=int, default=12)
    parser.add_argument("--skip-loss", action="store_true", help="no pre-training step per JPEG quality")
    args = parser.parse_args()
    import ray
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    work = Path(tempfile.mkdtemp(prefix="sqs-data-scale-"))
    try:
        emit(bench="setup", cpu=os.cpu_count(), sample=str(SAMPLE), runs=args.runs, loads=args.loads,
             default_quality=DEFAULT_QUALITY)
        quality_rows(source_files(), args.skip_loss)
        (work / "plain").mkdir()
        (work / "sweeps").mkdir()
        plain, sweeps = make_source(work / "plain", 0), make_source(work / "sweeps", 48)
        outs = storage_rows(work, plain, sweeps, occupancy_bytes(work))
        loader_rows(outs, args.runs, args.loads)
        frame_store_write_rows(sweeps, work, max(1, args.runs // 2))
    finally:
        ray.shutdown()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
