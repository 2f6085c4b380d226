"""Detection fine-tuning step time on CPU: SparseBEV with 8 frames beside the single-frame model.

    python bench/detection.py [--preset r50_400q_36ep] [--repeats 3] [--threads 2] [--size 256 704]

Prints JSON lines. One process, `--threads` torch threads, batch 1, six cameras of random pixels at `--size`
(the preset's input, 256 x 704 for the R50 row), and the preset's detector with random weights; one step is
forward (query denoising on, with three ground-truth boxes) + the matched loss + backward, and the figure is the
median over `--repeats` steps after one warm-up step. The baseline is the same detector with num_frames = 1 on the
keyframe's six images, measured in the same run; `ratio` is the 8-frame step over the baseline's. The sampling
and mixing see 8 x the points; the backbone sees 8 x the images, which dominates.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from sqs.model.box_coder import encode_boxes  # noqa: E402
from sqs.model.detector import SparseBEVDetector  # noqa: E402
from sqs.train.detection_loss import DetectionLoss  # noqa: E402
from sqs.train.finetune_detection_config import PRESETS  # noqa: E402


def emit(**fields) -> None:
    print(json.dumps(fields), flush=True)


def ring(frames: int, cameras: int, size: tuple[int, int]):
    """Cameras looking out every 360 / cameras degrees, the ego 0.5 m further back in each older frame:
    intrinsics (1, T N, 3, 3), cam2lidar (1, T N, 4, 4), time_diff (1, T) seconds at SparseBEV's test interval."""
    import math

    h, w = size
    K = torch.tensor([[w / 2, 0, w / 2], [0, w / 2, h / 2], [0, 0, 1.0]])
    intrinsics, poses = [], []
    for t in range(frames):
        for i in range(cameras):
            a = 2 * math.pi * i / cameras
            pose = torch.eye(4)
            pose[:3, :3] = torch.tensor([[math.sin(a), 0, math.cos(a)], [-math.cos(a), 0, math.sin(a)], [0, -1.0, 0]])
            pose[0, 3] = -0.5 * t
            intrinsics.append(K)
            poses.append(pose)
    time_diff = torch.arange(frames, dtype=torch.float32)[None] * 0.5  # 6 camera frames at 12 Hz apart
    return torch.stack(intrinsics)[None], torch.stack(poses)[None], time_diff


def step_seconds(cfg, size, repeats: int) -> tuple[float, int]:
    """Median seconds of forward + loss + backward, and the parameter count."""
    torch.manual_seed(0)
    model = SparseBEVDetector(cfg).train()
    criterion = DetectionLoss(cfg.num_classes)
    intrinsics, cam2lidar, time_diff = ring(cfg.num_frames, 6, size)
    images = torch.randint(0, 256, (1, cfg.num_frames * 6, *size, 3), dtype=torch.uint8)
    targets = [{"labels": torch.tensor([0, 1, 8]),
                "boxes": encode_boxes(torch.tensor([[10.0, 2, 0], [-8, 5, 0.5], [3, -4, 0]]),
                                      torch.tensor([[2.0, 4.5, 1.6], [2.5, 7, 3], [0.7, 0.7, 1.7]]),
                                      torch.tensor([0.3, -1.0, 2.0]), torch.zeros(3, 2))}]  # fmt: skip
    times = []
    for _ in range(repeats + 1):
        model.zero_grad(set_to_none=True)
        t = time.perf_counter()
        out = model(images, intrinsics, cam2lidar, targets, time_diff=time_diff if cfg.num_frames > 1 else None)
        terms = criterion(out, targets)
        sum(v for v in terms.values() if v is not None).backward()
        times.append(time.perf_counter() - t)
    return statistics.median(times[1:]), sum(p.numel() for p in model.parameters())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="r50_400q_36ep")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--size", type=int, nargs=2, default=None, help="H W (default: the preset's input)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    recipe = PRESETS[args.preset]
    size = tuple(args.size or recipe.augment.final_hw)
    many = recipe.model
    one = dataclasses.replace(many, num_frames=1)
    base_s, params = step_seconds(one, size, args.repeats)
    emit(bench="detection_step", preset=args.preset, frames=1, queries=one.num_queries, size=list(size),
         threads=args.threads, median_step_s=round(base_s, 3), params=params, role="baseline")
    many_s, params = step_seconds(many, size, args.repeats)
    emit(bench="detection_step", preset=args.preset, frames=many.num_frames, queries=many.num_queries,
         size=list(size), threads=args.threads, median_step_s=round(many_s, 3), params=params,
         ratio=round(many_s / base_s, 2))  # fmt: skip


if __name__ == "__main__":
    main()
