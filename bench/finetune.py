"""Fine-tuning step time of the demo's four branches: occupancy and detection, each from scratch and with SQS.

    python bench/finetune.py [--steps 8] [--data DIR]

Prints one JSON line per branch. The settings are pipelines/demo.toml's (occupancy: 600 Gaussians; detection:
64 wide, 196 queries, batch 2; 128 x 352 inputs; one torch thread, one process): each branch takes `--steps`
training steps as sqs.train.loop does (loading the batch, forward and loss, backward, clipping, the optimiser;
no Ray, no checkpoints), and the figures are the medians after the first step of each step's wall time and of
its CPU time (this process's: on a shared machine the figure that time-sharing does not inflate).
The data are the demo's ingest and an export of a 4-step pre-training (`sqs run pipelines/demo.toml --only
export`), made under `--data` once and reused (a temporary folder without it). Which `sqs` is measured: the
one under $SQS_SOURCE if set, else this checkout (bench/compare.py sets it to measure a baseline commit).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, os.environ.get("SQS_SOURCE") or str(ROOT))

import torch  # noqa: E402

DEMO = ROOT / "pipelines" / "demo.toml"
EXPORT_SETTINGS = ["pretrain.steps=4", "pretrain.checkpoint_every=4", "pretrain.preview_every=4",
                   "pretrain.warmup_steps=1"]  # fmt: skip


def make_data(folder: Path) -> tuple[Path, Path]:
    """(ingest output, export output) of the demo pipeline with a 4-step pre-training, under `folder`."""
    run = folder / "run"
    if not list(run.glob("export/*/manifest.json")):
        sets = [arg for s in EXPORT_SETTINGS for arg in ("--set", s)]
        subprocess.run([sys.executable, "-m", "sqs.cli", "run", str(DEMO), "--root", str(run), *sets, "--only",
                        "export"], check=True, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))  # fmt: skip
    (ingest,) = [p.parent / "dataset" for p in run.glob("ingest/*/manifest.json")]
    (export,) = [p.parent for p in run.glob("export/*/manifest.json")]
    return ingest, export


def branches(steps: int):
    from sqs.train.finetune_detection import Detection
    from sqs.train.finetune_detection_config import DetectionFinetuneConfig
    from sqs.train.finetune_occupancy import Occupancy
    from sqs.train.finetune_occupancy_config import OccupancyFinetuneConfig

    common = dict(preset="demo", steps=steps, warmup_steps=1, checkpoint_every=steps, log_every=1)
    for mode in ("scratch", "sqs"):
        yield "occupancy", mode, Occupancy(), OccupancyFinetuneConfig(
            mode=mode, model={"num_gaussians": 600}, input_size=(128, 352), **common)
        yield "detection", mode, Detection(), DetectionFinetuneConfig(
            mode=mode, model={"embed_dims": 64, "ffn_dims": 128, "num_queries": 196, "image_size": (128, 352)},
            **common)  # fmt: skip


def step_seconds(head, cfg, ingest: Path, export: Path | None, steps: int) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds of `steps` training steps of one branch: batch loading, forward and loss, backward,
    gradient clipping and the optimiser step, as sqs.train.loop runs them (one process, no Ray)."""
    from sqs.data.dataset import ShardDataset
    from sqs.train.optim import build_optimizer, clip_gradients

    dataset = ShardDataset(ingest, split="train", seed=cfg.seed, **head.dataset_options(cfg))
    torch.manual_seed(cfg.seed)
    model, _ = head.build(cfg, export)
    samples = head.samples(cfg, dataset, list(range(len(dataset))), export, model)
    optimizer = build_optimizer(model, cfg.lr, cfg.weight_decay, cfg.backbone_lr_mult, name_mults=head.name_mults(cfg))
    step_fn = head.losses(cfg, model)
    model.train()
    samples.set_epoch(0)
    wall, cpu = [], []
    for step in range(steps):
        t, c = time.perf_counter(), time.process_time()
        items = [samples[(step * cfg.batch_size + i) % len(samples)] for i in range(cfg.batch_size)]
        batch = head.to_device(samples.collate(items), "cpu")
        terms, _ = step_fn(model, batch)
        optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        clip_gradients(model.parameters(), cfg.clip_grad_norm)
        optimizer.step()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--data", type=Path, help="folder for the data, made once and reused")
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="sqs-bench-finetune-") as tmp:
        ingest, export = make_data(args.data or Path(tmp))
        for task, mode, head, cfg in branches(args.steps):
            wall, cpu = step_seconds(head, cfg, ingest, export if mode == "sqs" else None, args.steps)
            print(json.dumps({"bench": "finetune_step", "task": task, "mode": mode, "steps": args.steps,
                              "batch": cfg.batch_size, "threads": 1,
                              "median_step_s": round(statistics.median(wall[1:]), 4),
                              "median_step_cpu_s": round(statistics.median(cpu[1:]), 4)}), flush=True)


if __name__ == "__main__":
    main()
