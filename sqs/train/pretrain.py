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

import contextlib
import dataclasses
import json
import logging
import math
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from sqs.data.dataset import ShardDataset
from sqs.data.preview import colorize_depth, write_png
from sqs.model import pretrainer
from sqs.model.pretrainer import ModelConfig, SQSPretrainer
from sqs.train import loss as losses
from sqs.train.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint, step_seed
from sqs.train.loss import LossConfig, LossOutput, depth_abs_rel, psnr, reconstruction_loss
from sqs.train.optim import Schedule, build_optimizer, clip_gradients, set_lr

log = logging.getLogger("sqs.train.pretrain")

METRICS = "metrics.jsonl"
PREVIEWS = "previews"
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
        for f in dataclasses.fields(self):
            if f.name not in ("preset", "model", "loss") and getattr(self, f.name) is None:
                setattr(self, f.name, base[f.name])
        self.model = dataclasses.asdict(_replace(pretrainer.PRESETS[self.preset], {**base["model"], **self.model},
                                                 "pretrain.model"))  # fmt: skip
        self.loss = dataclasses.asdict(_replace(losses.PRESETS[self.preset], {**base["loss"], **self.loss},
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
        return ModelConfig(**_tuples(self.model))

    def loss_config(self) -> LossConfig:
        return LossConfig(**_tuples(self.loss))

    def total_steps(self, num_samples: int) -> int:
        return self.steps if self.steps > 0 else math.ceil(self.epochs * num_samples / self.batch_size)


def _tuples(value):
    """Lists (as TOML and JSON give them) -> tuples, recursively, for the frozen configs' tuple fields."""
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return tuple(_tuples(v) for v in value)
    return value


def _replace(base, changes: dict, where: str):
    names = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown {type(base).__name__} field "
                         f"(known: {', '.join(sorted(names))})")  # fmt: skip
    return dataclasses.replace(base, **_tuples(changes))


# -- data ------------------------------------------------------------------------------------------------------


class StepBatches:
    """One rank's batches, step after step, as lists of (epoch, sample index); usable as a DataLoader's
    batch_sampler. Epoch e is DistributedSampler's (seed, e) permutation, padded to a multiple of the world
    size, and this rank's slice of it; batches run on across epoch ends. Starts at step `start_step`."""

    def __init__(self, num_samples: int, rank: int, world_size: int, per_rank: int, seed: int, start_step: int = 0):
        self.sampler = DistributedSampler(range(num_samples), num_replicas=world_size, rank=rank, shuffle=True,
                                          seed=seed, drop_last=False)  # fmt: skip
        self.per_rank, self.start = per_rank, start_step * per_rank

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        per_epoch = len(self.sampler)
        position, epoch, order = self.start, -1, []
        while True:
            batch = []
            for _ in range(self.per_rank):
                e, offset = divmod(position, per_epoch)
                if e != epoch:
                    self.sampler.set_epoch(e)
                    epoch, order = e, list(self.sampler)
                batch.append((e, order[offset]))
                position += 1
            yield batch


class EpochIndexed(Dataset):
    """A ShardDataset addressed by (epoch, index), so that a sample's flip follows its epoch even inside
    DataLoader worker processes."""

    def __init__(self, dataset: ShardDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        epoch, index = key
        self.dataset.set_epoch(epoch)
        return self.dataset[index]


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


@dataclass
class WorkerEnv:
    """What the loop needs from its surroundings; the defaults are one process without Ray.

    rank, world_size: this worker among all; device: where it computes; wrap: model -> the model to train
    (DDP in Ray Train); report(metrics, checkpoint_folder or None): called by every rank at every checkpoint
    step (rank 0 passes the folder it wrote; the folder is deleted after the call); checkpoint: a checkpoint
    folder to resume from, or None.
    """

    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")
    wrap: Callable[[nn.Module], nn.Module] = lambda model: model
    report: Callable[[dict, str | None], None] = lambda metrics, folder: None
    checkpoint: str | None = None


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
        load_backbone(model.backbone, cfg.backbone_weights)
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
    speeds = []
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
            values = mean_over_ranks(values, world, device)  # every rank joins this all_reduce
            if step > resumed_from + 1:  # the attempt's first step pays for warm-up
                speeds.append(cfg.batch_size / seconds)
            last = {"step": step, "epoch": round(step * cfg.batch_size / len(dataset), 4), "lr": lr, **values,
                    "samples_per_s": round(cfg.batch_size / seconds, 4), "step_s": round(seconds, 4),
                    "resumed_from": resumed_from}  # fmt: skip
            if run_log:
                run_log.write(last)
                log.info("pretrain step %d/%d loss %s psnr %s dB abs_rel %s %s samples/s", step, total, last["loss"],
                         last["psnr"], last["depth_abs_rel"], last["samples_per_s"])  # fmt: skip
        if run_log and (step % cfg.preview_every == 0 or step == total):
            run_log.preview(step, loss, cfg.preview_cameras)
        if checkpointing:
            with tempfile.TemporaryDirectory(prefix="sqs-ckpt-") as folder:
                if rank == 0:
                    save_checkpoint(folder, model, optimizer, schedule, step, cfg.seed, last)
                    if run_log:
                        run_log.store(folder)
                env.report(last, folder if rank == 0 else None)
    if rank != 0:
        return None
    summary = dict(last, steps=total, resumed_from=resumed_from, world_size=world)
    if speeds:
        summary["samples_per_s"] = round(statistics.median(speeds), 4)
    return summary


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


def mean_over_ranks(values: dict[str, float], world_size: int, device: torch.device) -> dict[str, float | None]:
    """Each value's mean over the ranks that have it (NaN = missing); None where no rank has it. `device` is
    where the process group's collectives run (the GPU for NCCL)."""
    x = torch.tensor([v for v in values.values()], dtype=torch.float64)
    have = torch.isfinite(x)
    if world_size > 1:
        both = torch.stack([torch.where(have, x, 0.0), have.double()]).to(device)
        dist.all_reduce(both)
        x, have = (both[0] / both[1].clamp_min(1)).cpu(), both[1].cpu() > 0
    return {k: (round(float(v), 6) if ok else None) for (k, v), ok in zip(zip(values, x.tolist()), have.tolist())}


def load_backbone(backbone: nn.Module, path: str) -> None:
    """Load a torchvision ResNet state dict, or an mmdetection checkpoint (keys under `backbone.` or
    `img_backbone.`), into the backbone, strictly. Files must load with weights_only=True."""
    from sqs.model.backbone import from_mmdet, from_torchvision

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"pretrain.backbone_weights {path}: cannot load with weights_only=True ({e}); "
                         "save its state dict alone with torch.save") from e  # fmt: skip
    state = obj.get("state_dict", obj)
    prefix = next((p for p in ("backbone.", "img_backbone.") if any(k.startswith(p) for k in state)), None)
    weights, _ = from_mmdet(obj, prefix) if prefix else from_torchvision(state)
    try:
        backbone.load_state_dict(weights, strict=True)
    except RuntimeError as e:
        raise ValueError(f"pretrain.backbone_weights {path}: does not fit the ResNet: {e}") from e


# -- metrics file and previews ---------------------------------------------------------------------------------


class RunLog:
    """Rank 0's `metrics.jsonl` and `previews/` in a local folder, and their copies in checkpoint folders."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        (self.folder / PREVIEWS).mkdir(parents=True, exist_ok=True)

    def write(self, line: dict) -> None:
        with open(self.folder / METRICS, "a") as f:
            f.write(json.dumps(line) + "\n")

    def preview(self, step: int, loss: LossOutput, cameras: int) -> None:
        write_png(self.folder / PREVIEWS / f"step_{step:06d}.png", preview_image(loss, cameras))

    def store(self, checkpoint: str | Path) -> None:
        """Copy metrics.jsonl and previews/ into a checkpoint folder."""
        if (self.folder / METRICS).exists():
            shutil.copy2(self.folder / METRICS, Path(checkpoint) / METRICS)
        shutil.copytree(self.folder / PREVIEWS, Path(checkpoint) / PREVIEWS, dirs_exist_ok=True)

    def restore(self, checkpoint: str | Path) -> None:
        """Put a checkpoint's metrics.jsonl (replacing lines written after it) and previews back."""
        copy_logs(checkpoint, self.folder)


def resume(env, model: nn.Module, optimizer, run_log: "RunLog | None") -> tuple[int, dict]:
    """(step, last metrics) of the checkpoint Ray Train handed this attempt, restored into the model, the
    optimiser and rank 0's run log; (0, {}) on a fresh start."""
    if not env.checkpoint:
        return 0, {}
    state = load_checkpoint(env.checkpoint, model, optimizer)
    if run_log:
        run_log.restore(env.checkpoint)
    return state["step"], state["metrics"]


def copy_logs(source: str | Path, dest: str | Path) -> None:
    """metrics.jsonl and previews/ from folder `source` (a checkpoint) into `dest`, replacing metrics.jsonl."""
    source, dest = Path(source), Path(dest)
    (dest / METRICS).unlink(missing_ok=True)
    if (source / METRICS).exists():
        shutil.copy2(source / METRICS, dest / METRICS)
    if (source / PREVIEWS).is_dir():
        shutil.copytree(source / PREVIEWS, dest / PREVIEWS, dirs_exist_ok=True)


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
    import ray.train
    import ray.train.torch

    with contextlib.suppress(Exception):  # "Reporting training result" ignores LoggingConfig (ray.md §2.6)
        import ray.train.v2._internal.execution.context as train_context

        logging.getLogger(train_context.__file__).setLevel(logging.WARNING)
    if config.get("threads"):
        torch.set_num_threads(config["threads"])
    context = ray.train.get_context()
    cfg = PretrainConfig(**config["pretrain"])
    data = config["data"]
    root = data() if callable(data) else data

    def report(metrics: dict, folder: str | None) -> None:
        checkpoint = ray.train.Checkpoint.from_directory(folder) if folder else None
        ray.train.report(metrics, checkpoint=checkpoint)

    def wrap(model: nn.Module) -> nn.Module:  # DDP; the depth-only objective leaves the colour head unused
        unused = cfg.loss_config().objective == "depth"
        return ray.train.torch.prepare_model(model, parallel_strategy_kwargs={"find_unused_parameters": unused})

    checkpoint = ray.train.get_checkpoint()
    with checkpoint.as_directory() if checkpoint else contextlib.nullcontext() as resume:
        env = WorkerEnv(rank=context.get_world_rank(), world_size=context.get_world_size(),
                        device=ray.train.torch.get_device(), wrap=wrap, report=report, checkpoint=resume)  # fmt: skip
        return train(cfg, root, config.get("log_dir"), env)


def fit(cfg: PretrainConfig, data: str | Path | Callable[[], str], out: str | Path, *, scaling_config,
        storage_path: str, storage_filesystem=None, failure_config=None, name: str = "pretrain",
        threads: int | None = None) -> dict:  # fmt: skip
    """Run `train_worker` under a TorchTrainer and write the results into the local folder `out`:
    model.pt (the final model's state dict, plain tensors), config.json, metrics.jsonl, previews/.

    storage_path (in storage_filesystem) keeps Ray Train's checkpoints: calling fit again with the same
    storage_path and name resumes from the last one. threads: torch threads per worker (default: the worker's
    CPUs on CPU, at least 1). Returns rank 0's summary (see `train`).
    """
    from ray.train import CheckpointConfig, RunConfig
    from ray.train.torch import TorchTrainer

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if threads is None and not scaling_config.use_gpu:
        threads = max(1, int((scaling_config.resources_per_worker or {}).get("CPU", 1)))
    run_config = RunConfig(name=name, storage_path=storage_path, storage_filesystem=storage_filesystem,
                           failure_config=failure_config,
                           checkpoint_config=CheckpointConfig(num_to_keep=2))  # fmt: skip
    trainer = TorchTrainer(train_worker, scaling_config=scaling_config, run_config=run_config,
                           train_loop_config={"pretrain": dataclasses.asdict(cfg), "data": data,
                                              "log_dir": str(out.resolve()), "threads": threads})  # fmt: skip
    result = trainer.fit()
    if result.checkpoint is None:
        raise RuntimeError(f"pretrain: Ray Train run {name} in {storage_path} finished without a checkpoint")
    with result.checkpoint.as_directory() as folder:
        state = read_checkpoint(folder)
        copy_logs(folder, out)
    torch.save(state["model"], out / "model.pt")
    summary = result.return_value or dict(state["metrics"], steps=state["step"])
    summary = dict(summary, checkpoint_step=state["step"])
    (out / "config.json").write_text(json.dumps({
        "pretrain": dataclasses.asdict(cfg), "world_size": scaling_config.num_workers,
        "use_gpu": scaling_config.use_gpu, "state_dict_numel": sum(v.numel() for v in state["model"].values()),
    }, indent=2))  # fmt: skip
    return summary
