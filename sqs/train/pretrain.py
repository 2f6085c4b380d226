"""SQS pre-training: its head of the training loop and the launcher (its configuration and presets:
sqs/train/pretrain_config.py).

    fit(cfg, data, out, scaling_config=..., storage_path=...)   # TorchTrainer over the loop; writes `out`
    train(cfg, data_root, log_dir, env)                         # the loop itself (one rank), also without Ray

The loop is sqs/train/loop.py's (the one every fine-tuning head runs too): every worker builds the same model
(same seed), DDP wraps it, each rank reads its strided slice of a (seed, epoch) permutation, `batch_size` is the
global batch. A step here is: resize the images to `input_size`, forward, the reconstruction loss at the loss's
render size (RGB and depth L1, sqs/train/reconstruction_loss.py), backward, clip, AdamW under the warm-up +
cosine schedule.
Each logged step also gives the render's PSNR and the depth AbsRel; every `preview_every` steps rank 0 writes
`previews/step_NNNNNN.png` (input | render | LiDAR depth | rendered depth).

Determinism: the data order is a function of (seed, epoch), the flips of (seed, epoch, sample) (ShardDataset),
the dropout of (seed, rank, step) (the loop reseeds torch every step), so a run resumed from a checkpoint
repeats the uninterrupted run's steps exactly on CPU. `fit` writes `model.pt` (the model's plain state dict,
checked finite), `config.json`, metrics.jsonl and previews/ from the final checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from sqs.data.dataset import ShardDataset
from sqs.data.preview import colorize_depth
from sqs.data.resize import network_inputs
from sqs.model.backbone_weights import load_initial_weights
from sqs.model.pretrainer import SQSPretrainer
from sqs.train import loop
from sqs.train.launch import launch
from sqs.train.pretrain_config import PretrainConfig
from sqs.train.reconstruction_loss import LossOutput, depth_abs_rel, psnr, reconstruction_loss
from sqs.train.samples import TrainingSamples
from sqs.train.worker_env import WorkerEnv

PREVIEW_MIN_WIDTH = 176  # pixels per preview tile, at least


# -- the head of the training loop -----------------------------------------------------------------------------


class ReconstructionSamples(TrainingSamples):
    """Training samples (sqs/train/samples.py) with their LiDAR depth maps stacked too; the camera matrices
    stay in their stored precision."""

    stack = ("images", "depth", "intrinsics", "cam2lidar")
    as_float = ()


class Reconstruction(loop.Head):
    """Pre-training as a head of the training loop (sqs/train/loop.py): the SQS network, rendered into the
    cameras and compared with the images and the LiDAR depth (sqs/train/reconstruction_loss.py)."""

    name = "pretrain"

    def build(self, cfg: PretrainConfig, export_dir=None) -> tuple[SQSPretrainer, dict]:
        model = SQSPretrainer(cfg.model)
        load_initial_weights(model.backbone, cfg, "pretrain")
        return model, {}

    def samples(self, cfg, dataset: ShardDataset, positions: list[int], export_dir, model) -> ReconstructionSamples:
        return ReconstructionSamples(dataset, positions)

    def losses(self, cfg: PretrainConfig, model):
        def step(model, batch: dict):
            images, intrinsics = network_inputs(batch["images"], batch["intrinsics"], cfg.input_size)
            out = model(images, intrinsics, batch["cam2lidar"])
            loss = reconstruction_loss(out.gaussians, batch["images"], batch["depth"], batch["intrinsics"],
                                       batch["cam2lidar"], cfg.loss)  # fmt: skip
            return {"loss": loss.total, "rgb": loss.rgb, "depth": loss.depth}, loss

        return step

    def batch_metrics(self, loss: LossOutput, batch: dict) -> dict:
        """PSNR (dB) of the rendered RGB; depth AbsRel on LiDAR pixels (None when the batch has none)."""
        abs_rel = depth_abs_rel(loss.render.depth, loss.target_depth).item()
        return {"psnr": psnr(loss.render.rgb, loss.target_rgb).item(),
                "depth_abs_rel": None if math.isnan(abs_rel) else abs_rel}  # fmt: skip

    def preview(self, cfg: PretrainConfig, step: int, total: int, loss: LossOutput) -> np.ndarray | None:
        if step % cfg.preview_every == 0 or step == total:
            return preview_image(loss, cfg.preview_cameras)
        return None

    def name_mults(self, cfg: PretrainConfig) -> dict[str, float]:
        return cfg.name_mults()

    def find_unused_parameters(self, cfg: PretrainConfig) -> bool:
        # DDP must not wait for the colour head's gradients when the depth-only objective leaves it unused.
        return cfg.loss.objective == "depth"


RECONSTRUCTION = Reconstruction()


def train(cfg: PretrainConfig, data_root: str | Path, log_dir: str | Path | None = None,
          env: WorkerEnv | None = None, progress: Callable[..., None] | None = None) -> dict | None:  # fmt: skip
    """Run (or resume) pre-training on one rank (sqs.train.loop.train with this head). Returns rank 0's summary
    (final metrics, steps, resumed_from, median samples/s of this attempt); None on the other ranks."""
    return loop.train(RECONSTRUCTION, cfg, data_root, None, log_dir, env, progress)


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


def fit(cfg: PretrainConfig, data: str | Path | Callable[[], str], out: str | Path, *, scaling_config,
        storage_path: str, storage_filesystem=None, failure_config=None, name: str = "pretrain",
        threads: int | None = None, progress: Callable[..., None] | None = None) -> dict:  # fmt: skip
    """Run the loop's `train_worker` under a TorchTrainer and write the results into the local folder `out`:
    model.pt (the final model's state dict, plain tensors), config.json, metrics.jsonl, previews/.

    storage_path (in storage_filesystem) keeps Ray Train's checkpoints: calling fit again with the same
    storage_path and name resumes from the last one. threads: torch threads per worker (default: the worker's
    CPUs on CPU, at least 1). progress: told each step on rank 0 (sqs/progress.py; it must pickle). Returns rank
    0's summary (see `train`).
    """
    state, summary = launch(loop.train_worker, {"head": RECONSTRUCTION, "cfg": cfg, "data": data,
                                                "progress": progress}, out,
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
