"""SQS pre-training: the per-worker loop for Ray Train, its configuration, and the launcher.

    fit(cfg, data, out, scaling_config=..., storage_path=...)   # TorchTrainer over `train_worker`; writes `out`
    train(cfg, data_root, log_dir, env)                         # the loop itself (one rank), also without Ray

Every worker builds the same model (same seed), wraps it in DDP (`ray.train.torch.prepare_model`: gloo on CPU,
NCCL on GPU) and reads its own share of the samples: each epoch is a `DistributedSampler` permutation of the
dataset seeded by (seed, epoch), cut into one strided slice per rank. `batch_size` is the global batch; each
rank takes batch_size / world_size samples per step. A step is: resize the images to `input_size`, forward,
reconstruction loss at the loss's render size, backward, clip, AdamW step under the warm-up + cosine schedule.

Determinism: the data order is a function of (seed, epoch), the flips of (seed, epoch, sample) (ShardDataset),
the dropout of (seed, rank, step) (the loop reseeds torch every step), so a run resumed from a checkpoint
repeats the uninterrupted run's steps exactly on CPU.

Rank 0 writes `metrics.jsonl` (one JSON object per logged step) and `previews/step_NNNNNN.png` into `log_dir`
as it goes, and copies both into every checkpoint; a restart puts the checkpoint's copies back, so after a
failure the file holds each step once, from the attempt that counts. `fit` writes the final checkpoint's copies
into `out` (they are also correct when rank 0 ran on another machine) with `model.pt` (the model's plain
state dict) and `config.json`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader

from sqs.data.dataset import ShardDataset
from sqs.data.preview import colorize_depth
from sqs.model import pretrainer
from sqs.model.pretrainer import ModelConfig, SQSPretrainer
from sqs.train import loss as losses
from sqs.train.checkpoint import step_seed
from sqs.train.loss import LossConfig, LossOutput, depth_abs_rel, psnr, reconstruction_loss
from sqs.train.optim import Schedule, build_optimizer, clip_gradients, set_lr
from sqs.train.run import (EpochIndexed, RunLog, StepBatches, StepLog, WorkerEnv, as_tuples, checkpoint,
                           fill_from_preset, launch, load_backbone, local, mean_over_ranks, ray_worker_env,
                           replace_fields, resume)  # fmt: skip

log = logging.getLogger("sqs.train.pretrain")

PREVIEW_MIN_WIDTH = 176  # pixels per preview tile, at least

# Field values of the two named configurations; `model` and `loss` are overrides of the model's and the loss's
# preset of the same name (sqs.model.pretrainer.PRESETS, sqs.train.loss.PRESETS).
PRESETS: dict[str, dict] = {
    # The paper's schedule (reference/model.md §2.11, §3.3): ResNet-101, K = 25,600, 864 x 1600 rendered at
    # 432 x 800, 20 epochs at a global batch of 8, AdamW 2e-4 with the backbone at 0.1x, 500 warm-up steps.
    "paper": dict(
        model={}, loss={}, backbone_weights="", input_size=(864, 1600), split="train", steps=0, epochs=20.0,
        batch_size=8, lr=2e-4, warmup_steps=500, warmup_init_lr=1e-6, min_lr_ratio=0.1, weight_decay=0.01,
        clip_grad_norm=35.0, backbone_lr_mult=0.1, checkpoint_every=2000, preview_every=1000, preview_cameras=3,
        log_every=10, seed=0, flip_prob=0.5, loader_workers=2, fail_at_step=0,
    ),
    # Minutes on 2 CPU cores: the demo model (ResNet-18, D = 64) with 2,000 Gaussians on 128 x 352 inputs
    # (the 256 x 704 shards halved), rendered at 64 x 176; 200 steps of 2 samples, one per worker. Measured
    # (bench/pretrain.py, 1 thread per worker): about 2.5 s per step on 2 workers, so about 8 minutes; the full
    # 256 x 704 input with 3,000 Gaussians took about 5 s per sample-step. The backbone starts from random
    # weights, so it trains at the full LR; the short run gets a short warm-up and a higher peak.
    "demo": dict(
        model={"num_gaussians": 2000, "image_size": (128, 352)}, loss={}, backbone_weights="",
        input_size=(128, 352), split="train", steps=200, epochs=0.0, batch_size=2, lr=1e-3, warmup_steps=30,
        warmup_init_lr=1e-6, min_lr_ratio=0.1, weight_decay=0.01, clip_grad_norm=35.0, backbone_lr_mult=1.0,
        checkpoint_every=50, preview_every=25, preview_cameras=3, log_every=1, seed=0, flip_prob=0.5,
        loader_workers=0, fail_at_step=0,
    ),
}  # fmt: skip


@dataclass
class PretrainConfig:
    """Everything that determines a pre-training run (the worker count comes from the pipeline's `train` table).

    A field left None takes the value of `preset` ("demo" or "paper", see PRESETS); after construction every
    field is concrete, and `model` / `loss` hold every field of the resolved ModelConfig / LossConfig.

    preset: the named configuration the other fields start from.
    model: ModelConfig fields over the model preset of the same name (e.g. {"num_gaussians": 500}).
    loss: LossConfig fields over the loss preset of the same name (objective, weights, render_size, ...).
    backbone_weights: a torchvision or mmdetection ResNet checkpoint for the backbone ("" = random init).
    input_size: (H, W) pixels the images are resized to before the network (intrinsics scaled with them);
        the loss's targets still come from the stored images.
    split: the samples.parquet split trained on ("" = every sample).
    steps: optimiser steps; 0 = epochs x samples / batch_size, rounded up.
    epochs: used when steps is 0.
    batch_size: the global batch (samples per step over all workers); must divide by the worker count.
    lr, warmup_steps, warmup_init_lr, min_lr_ratio: the schedule (sqs.train.optim.Schedule).
    weight_decay: AdamW's. clip_grad_norm: max total gradient L2 norm (0 = off).
    backbone_lr_mult: the backbone's LR as a fraction of the rest's.
    checkpoint_every, preview_every, log_every: intervals in steps (the last step always does all three).
    preview_cameras: cameras of the first sample shown per preview.
    seed: model init, data order, flips, dropout. flip_prob: the consistent horizontal flip's probability.
    loader_workers: DataLoader processes per worker (0 = load in the training process; results do not change).
    fail_at_step: test hook, 0 = off. The last rank raises InjectedFailure in step `fail_at_step` (after its
        backward pass) on an attempt that did not start from a checkpoint, so with fail_at_step >
        checkpoint_every the failure happens once, after the first checkpoint, and the restarted attempt
        resumes from it and finishes.
    """

    preset: str = "demo"
    model: dict = field(default_factory=dict)
    loss: dict = field(default_factory=dict)
    backbone_weights: str | None = None
    input_size: tuple[int, int] | None = None
    split: str | None = None
    steps: int | None = None
    epochs: float | None = None
    batch_size: int | None = None
    lr: float | None = None
    warmup_steps: int | None = None
    warmup_init_lr: float | None = None
    min_lr_ratio: float | None = None
    weight_decay: float | None = None
    clip_grad_norm: float | None = None
    backbone_lr_mult: float | None = None
    checkpoint_every: int | None = None
    preview_every: int | None = None
    preview_cameras: int | None = None
    log_every: int | None = None
    seed: int | None = None
    flip_prob: float | None = None
    loader_workers: int | None = None
    fail_at_step: int | None = None

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"pretrain.preset: expected one of {sorted(PRESETS)}, got {self.preset!r}")
        base = PRESETS[self.preset]
        fill_from_preset(self, base, keep=("preset", "model", "loss"))
        self.model = dataclasses.asdict(replace_fields(pretrainer.PRESETS[self.preset],
                                                       {**base["model"], **self.model}, "pretrain.model"))
        self.loss = dataclasses.asdict(replace_fields(losses.PRESETS[self.preset], {**base["loss"], **self.loss},
                                                      "pretrain.loss"))  # fmt: skip
        self.input_size = tuple(self.input_size)
        if self.steps <= 0 and self.epochs <= 0:
            raise ValueError("pretrain: set steps or epochs (both are 0)")
        for name in ("batch_size", "checkpoint_every", "preview_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"pretrain.{name}: expected at least 1, got {getattr(self, name)}")
        if self.fail_at_step and self.fail_at_step <= self.checkpoint_every:
            raise ValueError(f"pretrain.fail_at_step ({self.fail_at_step}) must come after the first checkpoint "
                             f"(checkpoint_every = {self.checkpoint_every}), or the restart fails again")

    def model_config(self) -> ModelConfig:
        return ModelConfig(**as_tuples(self.model))

    def loss_config(self) -> LossConfig:
        return LossConfig(**as_tuples(self.loss))

    def total_steps(self, num_samples: int) -> int:
        return self.steps if self.steps > 0 else math.ceil(self.epochs * num_samples / self.batch_size)


# -- data ------------------------------------------------------------------------------------------------------


def collate(items: list[dict]) -> dict:
    """Stack what training uses: images (B,N,H,W,3) uint8, depth (B,N,H,W) metres, intrinsics (B,N,3,3),
    cam2lidar (B,N,4,4); tokens: list of B sample tokens."""
    batch = {k: torch.stack([it[k] for it in items]) for k in ("images", "depth", "intrinsics", "cam2lidar")}
    batch["tokens"] = [it["token"] for it in items]
    return batch


def network_inputs(images: Tensor, intrinsics: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """(B,N,H,W,3) uint8 images and their (B,N,3,3) intrinsics at `size` (H', W'): as stored when the sizes
    match, else antialiased bilinear resizes in [0, 1] with the intrinsics scaled to them."""
    hw = tuple(images.shape[2:4])
    if hw == tuple(size):
        return images, intrinsics
    return losses.resize_images(images, size), losses.scale_intrinsics(intrinsics, hw, size)


# -- the loop --------------------------------------------------------------------------------------------------


class InjectedFailure(RuntimeError):
    """Raised by the `fail_at_step` test hook."""


def train(cfg: PretrainConfig, data_root: str | Path, log_dir: str | Path | None = None,
          env: WorkerEnv | None = None) -> dict | None:  # fmt: skip
    """Run (or resume) pre-training on one rank. Returns rank 0's summary (final metrics, steps, resumed_from,
    median samples/s of this attempt); None on the other ranks."""
    env = env or WorkerEnv()
    rank, world, device = env.rank, env.world_size, env.device
    if cfg.batch_size % world:
        raise ValueError(f"pretrain.batch_size ({cfg.batch_size}) must be a multiple of the {world} workers")
    dataset = ShardDataset(data_root, split=cfg.split or None, flip_prob=cfg.flip_prob, seed=cfg.seed)
    total = cfg.total_steps(len(dataset))
    loss_cfg = cfg.loss_config()

    torch.manual_seed(cfg.seed)  # the same initial weights on every rank (DDP also broadcasts rank 0's)
    model = SQSPretrainer(cfg.model_config())
    if cfg.backbone_weights:
        load_backbone(model.backbone, cfg.backbone_weights, "pretrain.backbone_weights")
    model.to(device)
    optimizer = build_optimizer(model, cfg.lr, cfg.weight_decay, cfg.backbone_lr_mult)
    schedule = Schedule(cfg.lr, cfg.warmup_steps, total, cfg.warmup_init_lr, cfg.min_lr_ratio)
    run_log = RunLog(log_dir) if rank == 0 and log_dir is not None else None
    step, last = resume(env, model, optimizer, run_log)
    resumed_from = step
    model = env.wrap(model)
    model.train()
    sampler = StepBatches(len(dataset), rank, world, cfg.batch_size // world, cfg.seed, step)
    batches = iter(DataLoader(EpochIndexed(dataset), batch_sampler=sampler, collate_fn=collate,
                              num_workers=cfg.loader_workers, persistent_workers=cfg.loader_workers > 0))  # fmt: skip
    step_log = StepLog(cfg.batch_size, len(dataset), resumed_from)
    while step < total:
        t0 = time.perf_counter()
        batch = {k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in next(batches).items()}
        torch.manual_seed(step_seed(cfg.seed, rank, step))  # dropout: a function of (seed, rank, step)
        lr = schedule(step)
        set_lr(optimizer, lr)
        images, intrinsics = network_inputs(batch["images"], batch["intrinsics"], cfg.input_size)
        out = model(images, intrinsics, batch["cam2lidar"])
        loss = reconstruction_loss(out.gaussians, batch["images"], batch["depth"], batch["intrinsics"],
                                   batch["cam2lidar"], loss_cfg)  # fmt: skip
        optimizer.zero_grad(set_to_none=True)
        loss.total.backward()
        if cfg.fail_at_step == step + 1 and env.checkpoint is None and rank == world - 1:
            # After backward: DDP's all-reduce has waited for every rank, so each has handed Ray Train its
            # last report and the checkpoint is registered before the failure is seen.
            raise InjectedFailure(f"pretrain: fail_at_step={cfg.fail_at_step} on rank {rank} (test hook)")
        grad_norm = clip_gradients(model.parameters(), cfg.clip_grad_norm)
        optimizer.step()
        step += 1

        checkpointing = step % cfg.checkpoint_every == 0 or step == total
        if step % cfg.log_every == 0 or checkpointing:
            values = loss_metrics(loss, grad_norm)
            seconds = time.perf_counter() - t0
            values = mean_over_ranks(values, world, device)
            last = step_log.record(step, lr, values, seconds)
            if run_log:
                run_log.write(last)
                log.info("pretrain step %d/%d loss %s psnr %s dB abs_rel %s %s samples/s", step, total, last["loss"],
                         last["psnr"], last["depth_abs_rel"], last["samples_per_s"])  # fmt: skip
        if run_log and (step % cfg.preview_every == 0 or step == total):
            run_log.preview(step, preview_image(loss, cfg.preview_cameras))
        if checkpointing:
            checkpoint(env, run_log, model, optimizer, schedule, step, cfg.seed, last)
    if rank != 0:
        return None
    return dict(last, steps=total, resumed_from=resumed_from, world_size=world, **step_log.median())


def loss_metrics(loss: LossOutput, grad_norm: Tensor) -> dict[str, float]:
    """The logged numbers of one step: each loss term, PSNR (dB) of the rendered RGB, depth AbsRel on LiDAR
    pixels (None when the batch has none), the gradient norm before clipping."""
    return {
        "loss": loss.total.item(),
        "rgb": loss.rgb.item(),
        "depth": loss.depth.item(),
        "psnr": psnr(loss.render.rgb, loss.target_rgb).item(),
        "depth_abs_rel": depth_abs_rel(loss.render.depth, loss.target_depth).item(),
        "grad_norm": float(grad_norm),
    }


# -- previews --------------------------------------------------------------------------------------------------


def preview_image(loss: LossOutput, cameras: int = 3) -> np.ndarray:
    """(rows * h * z, 4 * w * z, 3) uint8 RGB: for the first `cameras` cameras of the batch's first sample, one row of
    input image | rendered RGB | LiDAR depth | rendered depth, at render size, depth in OpenCV's TURBO map (near
    red, far blue, no value black). Both depths share one scale, up to the largest LiDAR depth shown. z is the
    smallest whole zoom making a tile at least PREVIEW_MIN_WIDTH wide."""
    n = min(cameras, loss.target_rgb.shape[1])
    target = loss.target_rgb[0, :n].detach().float().cpu().numpy()
    rendered = loss.render.rgb[0, :n].detach().float().clamp(0, 1).cpu().numpy()
    lidar = loss.target_depth[0, :n].detach().float().cpu().numpy()
    depth = loss.render.depth[0, :n].detach().float().cpu().numpy()
    max_depth = float(lidar.max()) if lidar.max() > 0 else float(depth.max())
    rows = []
    for c in range(n):
        tiles = [(target[c] * 255).round().astype(np.uint8), (rendered[c] * 255).round().astype(np.uint8),
                 colorize_depth(lidar[c], max_depth), colorize_depth(depth[c], max_depth)]
        rows.append(np.concatenate(tiles, 1))
    sheet = np.concatenate(rows, 0)
    zoom = max(1, -(-PREVIEW_MIN_WIDTH // target.shape[2]))  # small render sizes get whole-pixel enlargement
    return sheet.repeat(zoom, 0).repeat(zoom, 1) if zoom > 1 else sheet


# -- Ray Train -------------------------------------------------------------------------------------------------


def train_worker(config: dict) -> dict | None:
    """Ray Train's function on every worker. config: {"pretrain": PretrainConfig fields, "data": the dataset
    folder, or a zero-argument callable returning it on the worker's machine, "log_dir": rank 0's live folder
    or None, "threads": torch threads per worker or None}."""
    cfg = PretrainConfig(**config["pretrain"])
    # DDP must not wait for the colour head's gradients when the depth-only objective leaves it unused.
    with ray_worker_env(config, find_unused_parameters=cfg.loss_config().objective == "depth") as env:
        return train(cfg, local(config["data"]), config.get("log_dir"), env)


def fit(cfg: PretrainConfig, data: str | Path | Callable[[], str], out: str | Path, *, scaling_config,
        storage_path: str, storage_filesystem=None, failure_config=None, name: str = "pretrain",
        threads: int | None = None) -> dict:  # fmt: skip
    """Run `train_worker` under a TorchTrainer and write the results into the local folder `out`:
    model.pt (the final model's state dict, plain tensors), config.json, metrics.jsonl, previews/.

    storage_path (in storage_filesystem) keeps Ray Train's checkpoints: calling fit again with the same
    storage_path and name resumes from the last one. threads: torch threads per worker (default: the worker's
    CPUs on CPU, at least 1). Returns rank 0's summary (see `train`).
    """
    state, summary = launch(train_worker, {"pretrain": dataclasses.asdict(cfg), "data": data}, out,
                            scaling_config=scaling_config, storage_path=storage_path,
                            storage_filesystem=storage_filesystem, failure_config=failure_config, name=name,
                            threads=threads)  # fmt: skip
    out = Path(out)
    torch.save(state["model"], out / "model.pt")
    (out / "config.json").write_text(json.dumps({
        "pretrain": dataclasses.asdict(cfg), "world_size": scaling_config.num_workers,
        "use_gpu": scaling_config.use_gpu, "state_dict_numel": sum(v.numel() for v in state["model"].values()),
    }, indent=2))  # fmt: skip
    return summary
