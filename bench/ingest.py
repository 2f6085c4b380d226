"""Ingest throughput: 1600x900 nuScenes keyframes -> 256x704 shards, beside two baselines measured in the same run.

    python bench/ingest.py [--samples 64] [--shard-size 8] [--repeats 3] [--decode-repeats 7] [--decode-only]

Prints JSON lines. Inputs are the real keyframe in ../shared/data/nuscenes-sample, listed `--samples` times in an
mmdet3d info pickle (real JPEGs and a real sweep; the page cache holds them, as it would on a warm node).
Baselines:
  floor      decoding the six JPEGs at full size, nothing else (one process)
  reference  per camera what the devkit's `map_pointcloud_to_image` does (read the sweep, four in-place float32
             rotate/translate steps, pinhole, mask) plus a resize and a separate file write per camera
Rates are samples/s, medians over `--repeats` runs; each ingest run writes a fresh output folder.

The decode rows time ingest's JPEG decode (`sqs.data.images.decode_jpeg`: header checks, strict libjpeg-turbo
through simplejpeg) against the cv2.imdecode path it replaced (reduced-size imdecode, BGR -> RGB), on the six real
1600x900 JPEGs at the scales ingest uses for 256x704 and 128x352 shards and at full size: ms per image, medians of
`--decode-repeats` runs that alternate the two image by image, strict / cv2 of the medians and the median of each
run's strict / cv2 (paired: steadier on a loaded machine). Single-threaded OpenCV, as in ingest's shard tasks.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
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

from sqs.data.geometry import invert  # noqa: E402
from sqs.data.images import ResizeCrop, decode_jpeg, jpeg_size, reduction  # noqa: E402
from sqs.data.mmdet3d import load_infos, read_samples  # noqa: E402


def replicated_infos(folder: Path, n: int) -> Path:
    """An info pickle listing the real keyframe n times (distinct tokens), with its files linked beside it."""
    for f in SAMPLE.iterdir():
        if f.suffix in (".jpg", ".bin"):
            (folder / f.name).symlink_to(f)
    infos = load_infos(PKL)
    entry = infos["data_list"][0]
    infos["data_list"] = [{**entry, "token": f"{entry['token'][:24]}{i:08d}"} for i in range(n)]
    path = folder / "nuscenes_infos_train.pkl"
    path.write_bytes(pickle.dumps(infos))
    return path


def floor(sample, n: int) -> float:
    """samples/s of decoding the six full-size JPEGs alone."""
    data = [Path(c.path).read_bytes() for c in sample.cameras]
    t = time.perf_counter()
    for _ in range(n):
        for d in data:
            cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR)
    return n / (time.perf_counter() - t)


def cv2_decode(data: bytes, min_scale: float) -> np.ndarray:
    """The decode ingest used before strict decoding, the baseline: the same header walk, then cv2.imdecode at
    libjpeg's reduced size (which lets corrupt-data warnings pass) and BGR -> RGB."""
    factor = reduction(*jpeg_size(data), min_scale)
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2,
            4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}[factor]
    if b"\xff\xd9" not in data[-64:]:
        raise ValueError("truncated JPEG (no end-of-image marker)")
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), flag), cv2.COLOR_BGR2RGB)


def paired_ms(data: list[bytes], min_scale: float, loops: int) -> tuple[float, float]:
    """ms per image of (cv2 baseline, strict decode), alternating image by image and which goes first, so that a
    load change on a shared machine falls on both alike."""
    total = {cv2_decode: 0.0, decode_jpeg: 0.0}
    for k in range(loops * len(data)):
        pair = (cv2_decode, decode_jpeg) if k % 2 == 0 else (decode_jpeg, cv2_decode)
        for decode in pair:
            t = time.perf_counter()
            decode(data[k % len(data)], min_scale)
            total[decode] += time.perf_counter() - t
    n = loops * len(data)
    return total[cv2_decode] / n * 1e3, total[decode_jpeg] / n * 1e3


def decode_rows(sample, repeats: int, loops: int = 4) -> list[dict]:
    """Strict decode vs the cv2 baseline on the keyframe's JPEGs, per output size: medians over `repeats` runs."""
    data = [Path(c.path).read_bytes() for c in sample.cameras]
    outputs = {"256x704": ResizeCrop.fit(900, 1600, 256, 704).scale,
               "128x352": ResizeCrop.fit(900, 1600, 128, 352).scale, "full": 1.0}
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    runs = {name: {"cv2": [], "strict": []} for name in outputs}
    try:
        for scale in outputs.values():
            paired_ms(data, scale, 1)  # warm both paths
        for _ in range(repeats):
            for name, scale in outputs.items():
                old, new = paired_ms(data, scale, loops)
                runs[name]["cv2"].append(old)
                runs[name]["strict"].append(new)
    finally:
        cv2.setNumThreads(threads)
    rows = []
    for name, scale in outputs.items():
        image, _, _ = decode_jpeg(data[0], scale)
        diff = np.concatenate([np.abs(decode_jpeg(d, scale)[0].astype(int) - cv2_decode(d, scale)).ravel()
                               for d in data])  # over all six images
        old, new = statistics.median(runs[name]["cv2"]), statistics.median(runs[name]["strict"])
        rows.append({"bench": "ingest", "path": "decode", "output": name, "min_scale": scale,
                     "decoded": f"{image.shape[1]}x{image.shape[0]}", "images": len(data), "repeats": repeats,
                     "cv2_ms": round(old, 3), "strict_ms": round(new, 3), "strict_vs_cv2": round(new / old, 3),
                     "strict_vs_cv2_paired": round(statistics.median(
                         n / o for o, n in zip(runs[name]["cv2"], runs[name]["strict"])), 3),
                     "target": "strict_vs_cv2 <= 1.10", "max_abs_diff": int(diff.max()),
                     "mean_abs_diff": round(float(diff.mean()), 4),
                     "runs_cv2": [round(v, 3) for v in runs[name]["cv2"]],
                     "runs_strict": [round(v, 3) for v in runs[name]["strict"]]})
    return rows


def reference(sample, n: int, out: Path) -> float:
    """samples/s of the devkit-style path: per camera, reload, transform step by step in float32, project, write."""
    rc = ResizeCrop.fit(900, 1600, 256, 704)
    # The devkit's four hops: lidar -> ego -> global -> ego at the camera time -> camera. The info format keeps
    # only the composed lidar2cam, so the last hop absorbs the camera-time ego pose; the arithmetic is the same.
    hops_of = []
    for cam in sample.cameras:
        lidar2cam = invert(cam.cam2lidar)
        hops = [sample.lidar2ego, sample.ego2global, invert(sample.ego2global),
                lidar2cam @ invert(sample.lidar2ego)]
        hops_of.append([(T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)) for T in hops])
    t = time.perf_counter()
    for i in range(n):
        for c, cam in enumerate(sample.cameras):
            pts = np.fromfile(sample.lidar_path, dtype=np.float32).reshape(-1, 5)[:, :4].T.copy()  # (4, N)
            for R, tr in hops_of[c]:
                pts[:3] = R @ pts[:3]  # LidarPointCloud.rotate, in float32 as the devkit
                pts[:3] += tr[:, None]  # LidarPointCloud.translate
            depths = pts[2].copy()
            view = np.eye(4)
            view[:3, :3] = cam.intrinsics
            uvw = (view @ np.vstack([pts[:3], np.ones((1, pts.shape[1]))]))[:3]
            uv = uvw / uvw[2:3]
            mask = (depths > 1.0) & (uv[0] > 1) & (uv[0] < 1599) & (uv[1] > 1) & (uv[1] < 899)
            image = cv2.imdecode(np.fromfile(cam.path, np.uint8), cv2.IMREAD_COLOR)
            image = cv2.resize(image, (704, 396), interpolation=cv2.INTER_AREA)[rc.crop_y:]
            depth = np.zeros((256, 704), np.float16)
            u = (uv[0, mask] * rc.scale).astype(int)
            v = (uv[1, mask] * rc.scale - rc.crop_y).astype(int)
            ok = (v >= 0) & (v < 256) & (u >= 0) & (u < 704)
            depth[v[ok], u[ok]] = depths[mask][ok]
            np.save(out / f"{i}_{c}_img.npy", image)
            np.save(out / f"{i}_{c}_depth.npy", depth)
    return n / (time.perf_counter() - t)


def ingest_rate(pkl: Path, workers: int, shard_size: int, out: Path) -> float:
    from sqs.data.ingest import ingest

    summary = ingest(pkl, "mmdet3d", out, shard_size=shard_size, workers=workers, progress=False)
    return summary.samples_per_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--shard-size", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--decode-repeats", type=int, default=7)
    parser.add_argument("--decode-only", action="store_true", help="only the decode rows (no Ray)")
    args = parser.parse_args()

    (sample,) = [s for s in read_samples(PKL)]
    for row in decode_rows(sample, args.decode_repeats):
        print(json.dumps(row), flush=True)
    if args.decode_only:
        return

    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pkl = replicated_infos(tmp, args.samples)
        ingest_rate(pkl, 2, args.shard_size, tmp / "warmup")  # start and warm the Ray workers once
        rates = {"floor": [], "reference": [], "ingest_1_worker": [], "ingest_2_workers": []}
        for r in range(args.repeats):
            rates["floor"].append(floor(sample, min(args.samples, 32)))
            ref_out = tmp / f"ref{r}"
            ref_out.mkdir()
            rates["reference"].append(reference(sample, min(args.samples, 16), ref_out))
            rates["ingest_1_worker"].append(ingest_rate(pkl, 1, args.shard_size, tmp / f"w1_{r}"))
            rates["ingest_2_workers"].append(ingest_rate(pkl, 2, args.shard_size, tmp / f"w2_{r}"))
    ray.shutdown()
    med = {k: statistics.median(v) for k, v in rates.items()}
    common = {"samples": args.samples, "shard_size": args.shard_size, "input": "1600x900", "output": "256x704",
              "cpus": os.cpu_count(), "repeats": args.repeats}
    for name, values in rates.items():
        print(json.dumps({"bench": "ingest", "path": name, "samples_per_s": round(med[name], 2),
                          "runs": [round(v, 2) for v in values], **common}))
    print(json.dumps({
        "bench": "ingest", "path": "ratios",
        "one_worker_vs_floor": round(med["ingest_1_worker"] / med["floor"], 3),
        "two_vs_one_worker": round(med["ingest_2_workers"] / med["ingest_1_worker"], 3),
        "two_workers_vs_reference": round(med["ingest_2_workers"] / med["reference"], 3),
        "one_worker_vs_reference": round(med["ingest_1_worker"] / med["reference"], 3),
        "targets": {"one_worker_vs_floor": ">= 1/1.3 = 0.77", "two_vs_one_worker": ">= 1.8",
                    "vs_reference": ">= 5"},
        **common,
    }))


if __name__ == "__main__":
    main()
