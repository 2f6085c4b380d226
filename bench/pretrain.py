"""Pre-training throughput of the `demo` preset: samples/s on 1 and 2 Ray Train workers, and one step split into
encoder, decoder, render and backward.

    python bench/pretrain.py [--steps 12] [--repeats 5] [--skip-workers] [--skip-split] [--data DIR]

Prints JSON lines. The data are synthetic keyframes (1 scene, 4 samples, 450 x 800 cameras) ingested into
256 x 704 shards, the size the demo preset expects to halve to its 128 x 352 input.
- workers: `sqs.train.pretrain.fit` with the demo preset for `--steps` steps, one sample per worker per step
  (global batch = workers), one torch thread per worker and one CPU each, so 2 workers use 2 cores. The
  figure is the median over the run's steps after the first of (global batch / step time), rank 0's clock,
  data loading, forward, backward, DDP's all-reduce and the optimiser included. Ray Train's start-up is not.
- allreduce: the gloo all-reduce of the demo model's gradient size between 2 such workers, alone.
- split: one process, `--threads` torch threads, the demo model on one sample; forward hooks time the encoder
  (backbone + FPN) and the decoder (anchors + decoder layers + Gaussian decoding); render = the loss (render
  into 6 cameras + targets); backward; optimiser step. Medians over `--repeats` steps after one warm-up step.
  total_cpu_s is the step's CPU time (this process): on a shared machine the figure that time-sharing does not
  inflate.
`--data DIR` makes the data there once and reuses it. The `sqs` measured is the one under $SQS_SOURCE if set,
else this checkout's (bench/compare.py sets it to measure a baseline commit in the same run).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, os.environ.get("SQS_SOURCE") or str(ROOT))  # bench/compare.py
os.environ.setdefault("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "0.2")
os.environ.setdefault("RAY_TRAIN_ENABLE_PREEMPTION_WATCHER", "0")
os.environ.setdefault("RAY_TRAIN_ENABLE_PRINT_PATCH", "0")

import torch  # noqa: E402

from sqs.data.resize import network_inputs  # noqa: E402
from sqs.train.pretrain import fit  # noqa: E402
from sqs.train.pretrain_config import PretrainConfig  # noqa: E402


def emit(**fields) -> None:
    print(json.dumps(fields), flush=True)


def make_data(folder: Path) -> Path:
    if (folder / "dataset" / "manifest.json").exists():
        return folder / "dataset"
    import ray

    from sqs.data.ingest import ingest
    from sqs.data.synthetic import write_dataset

    write_dataset(folder / "nuscenes", scenes=1, samples_per_scene=4, image_size=(450, 800))
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    ingest(folder / "nuscenes", "nuscenes", folder / "dataset", image_size=(256, 704), progress=False)
    return folder / "dataset"


def bench_workers(data: Path, workers: int, steps: int, folder: Path) -> dict:
    from ray.train import FailureConfig, ScalingConfig

    cfg = PretrainConfig(preset="demo", steps=steps, batch_size=workers, checkpoint_every=steps,
                         preview_every=steps, log_every=1)  # fmt: skip
    scaling = ScalingConfig(num_workers=workers, resources_per_worker={"CPU": 1})
    t = time.perf_counter()
    out = folder / f"out{workers}"
    summary = fit(cfg, str(data), out, scaling_config=scaling, threads=1, storage_path=str(folder / f"work{workers}"),
                  failure_config=FailureConfig(controller_failure_limit=0))  # fmt: skip
    wall = time.perf_counter() - t
    step_s = [json.loads(line)["step_s"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    return {"bench": "pretrain_workers", "preset": "demo", "workers": workers, "samples_per_worker": 1,
            "threads_per_worker": 1, "steps": steps, "samples_per_s": summary["samples_per_s"],
            "median_step_s": round(statistics.median(step_s[1:]), 3), "fit_wall_s": round(wall, 1)}  # fmt: skip


def _allreduce_worker(config: dict) -> dict | None:
    import ray.train
    import torch.distributed as dist

    from sqs.model.pretrainer import SQSPretrainer

    torch.set_num_threads(1)
    model = SQSPretrainer(PretrainConfig(preset="demo").model_config())
    grads = torch.zeros(sum(p.numel() for p in model.parameters() if p.requires_grad))
    times = []
    for _ in range(config["repeats"] + 1):
        dist.barrier()
        t = time.perf_counter()
        dist.all_reduce(grads)
        times.append(time.perf_counter() - t)
    if ray.train.get_context().get_world_rank() == 0:
        return {"numel": grads.numel(), "seconds": statistics.median(times[1:])}
    return None


def bench_allreduce(repeats: int, folder: Path) -> dict:
    """gloo all-reduce of one demo model's worth of float32 gradients between 2 workers (what DDP adds per
    step, less what it overlaps with backward)."""
    from ray.train import FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    result = TorchTrainer(_allreduce_worker, train_loop_config={"repeats": repeats},
                          scaling_config=ScalingConfig(num_workers=2, resources_per_worker={"CPU": 1}),
                          run_config=RunConfig(name="allreduce", storage_path=str(folder / "allreduce"),
                                               failure_config=FailureConfig(controller_failure_limit=0))).fit()  # fmt: skip
    r = result.return_value
    return {"bench": "pretrain_allreduce", "preset": "demo", "workers": 2, "backend": "gloo",
            "gradient_mb": round(r["numel"] * 4 / 2**20, 1), "seconds": round(r["seconds"], 4)}  # fmt: skip


def bench_split(data: Path, repeats: int, threads: int) -> dict:
    from sqs.data.dataset import ShardDataset
    from sqs.model.pretrainer import SQSPretrainer
    from sqs.train.optim import build_optimizer
    from sqs.train.reconstruction_loss import reconstruction_loss

    torch.set_num_threads(threads)
    cfg = PretrainConfig(preset="demo")
    item = ShardDataset(data)[0]
    b = {k: item[k][None] for k in ("images", "depth", "intrinsics", "cam2lidar")}
    torch.manual_seed(0)
    model = SQSPretrainer(cfg.model_config()).train()
    optimizer = build_optimizer(model, cfg.lr, cfg.weight_decay, cfg.backbone_lr_mult)
    loss_cfg = cfg.loss_config()
    marks = {}

    def mark(name):
        def hook(*_):
            marks[name] = time.perf_counter()

        return hook

    model.backbone.register_forward_pre_hook(mark("encoder_start"))
    model.fpn.register_forward_hook(mark("encoder_end"))
    rows = []
    for _ in range(repeats + 1):
        c0 = time.process_time()
        t0 = time.perf_counter()
        images, intrinsics = network_inputs(b["images"], b["intrinsics"], cfg.input_size)
        out = model(images, intrinsics, b["cam2lidar"])
        t_forward = time.perf_counter()
        loss = reconstruction_loss(out.gaussians, b["images"], b["depth"], b["intrinsics"], b["cam2lidar"], loss_cfg)
        t_loss = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.total.backward()
        t_backward = time.perf_counter()
        optimizer.step()
        t_end = time.perf_counter()
        c_end = time.process_time()
        rows.append({"total_cpu": c_end - c0, "input_resize": marks["encoder_start"] - t0,
                     "encoder": marks["encoder_end"] - marks["encoder_start"],
                     "decoder": t_forward - marks["encoder_end"], "render": t_loss - t_forward,
                     "backward": t_backward - t_loss, "optimizer": t_end - t_backward,
                     "total": t_end - t0})  # fmt: skip
    rows = rows[1:]
    medians = {f"{k}_s": round(statistics.median(r[k] for r in rows), 4) for k in rows[0]}
    return {"bench": "pretrain_step_split", "preset": "demo", "threads": threads, "repeats": repeats,
            "input": list(cfg.input_size), "render": list(loss_cfg.render_size), "cameras": int(b["images"].shape[1]),
            "gaussians": cfg.model.num_gaussians, **medians}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=12, help="steps per Ray Train run")
    parser.add_argument("--repeats", type=int, default=5, help="timed steps of the split")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the split")
    parser.add_argument("--skip-workers", action="store_true")
    parser.add_argument("--skip-split", action="store_true")
    parser.add_argument("--data", type=Path, help="folder for the data, made once and reused")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="sqs-bench-pretrain-") as tmp:
        folder = Path(tmp)
        data = make_data(args.data or folder)
        if not args.skip_split:
            emit(**bench_split(data, args.repeats, args.threads))
        if not args.skip_workers:
            one = bench_workers(data, 1, args.steps, folder)
            emit(**one)
            two = bench_workers(data, 2, args.steps, folder)
            emit(**two)
            speedup = two["samples_per_s"] / one["samples_per_s"]
            emit(bench="pretrain_scaling", preset="demo", speedup_2_over_1=round(speedup, 3), target=1.7)
            emit(**bench_allreduce(args.repeats, folder))


if __name__ == "__main__":
    main()
