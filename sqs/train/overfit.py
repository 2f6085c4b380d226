"""The overfit gate: can the pre-training network fit one sample at all?

Before a pre-training can be asked to generalise, the network, its renderer and its loss must be able to
reconstruct one scene given as many steps as it takes. `overfit` trains the SQS network (sqs/model/pretrainer.py)
on one sample, without Ray, and records the curve of the three gate figures:

- psnr: the rendered RGB against the image at render size (dB);
- depth_abs_rel: the rendered depth against the LiDAR depth, on pixels with a return;
- surface_share: the opacity-weighted share of Gaussians within one voxel of the sample's surfaces
  (sqs/eval/scene_geometry.py: its occupancy labels, else its LiDAR returns voxelised).

The gate (docs/results.md, "Does pre-training learn the scene?"): PSNR >= 24 dB, AbsRel <= 0.15 and a surface
share >= 0.5. `bench/overfit.py` runs it at the demo's size and prints the curve; tests/test_overfit.py holds a
tiny version of it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from sqs.data.resize import network_inputs
from sqs.eval.scene_geometry import surface_grid, surface_share
from sqs.model.pretrainer import SQSPretrainer
from sqs.train.optim import Schedule, build_optimizer, clip_gradients, set_lr
from sqs.train.pretrain_config import PretrainConfig
from sqs.train.reconstruction_loss import depth_abs_rel, psnr, reconstruction_loss

GATE = {"psnr": 24.0, "depth_abs_rel": 0.15, "surface_share": 0.5}


@dataclass(frozen=True)
class OverfitPoint:
    step: int
    seconds: float
    loss: float
    psnr: float
    depth_abs_rel: float
    surface_share: float

    def passes(self) -> bool:
        return (self.psnr >= GATE["psnr"] and self.depth_abs_rel <= GATE["depth_abs_rel"]
                and self.surface_share >= GATE["surface_share"])  # fmt: skip


def overfit(cfg: PretrainConfig, sample: dict, steps: int, every: int = 25, cameras: slice = slice(None),
            progress=None) -> list[OverfitPoint]:  # fmt: skip
    """Train a fresh network (seeded with cfg.seed) on one ShardDataset item for `steps` steps at cfg's LR,
    warm-up and cosine; the point of step 0 and of every `every`-th step (and the last).

    sample: a ShardDataset item (images (N, H, W, 3) uint8, depth, intrinsics, cam2lidar, optional occupancy);
    `cameras` selects the cameras used. progress(point), when given, is called with each point.
    """
    torch.manual_seed(cfg.seed)
    model = SQSPretrainer(cfg.model)
    model.train()
    optimizer = build_optimizer(model, cfg.lr, cfg.weight_decay, cfg.backbone_lr_mult, name_mults=cfg.name_mults())
    schedule = Schedule(cfg.lr, cfg.warmup_steps, steps, cfg.warmup_init_lr, cfg.min_lr_ratio)
    batch = {k: sample[k][cameras][None] for k in ("images", "depth", "intrinsics", "cam2lidar")}
    grid = surface_grid(sample.get("occupancy"), sample["depth"][cameras], sample["intrinsics"][cameras],
                        sample["cam2lidar"][cameras])  # fmt: skip
    images, intrinsics = network_inputs(batch["images"], batch["intrinsics"], cfg.input_size)
    curve, start = [], time.perf_counter()
    for step in range(steps + 1):
        out = model(images, intrinsics, batch["cam2lidar"])
        loss = reconstruction_loss(out.gaussians, batch["images"], batch["depth"], batch["intrinsics"],
                                   batch["cam2lidar"], cfg.loss)  # fmt: skip
        if step % every == 0 or step == steps:
            g = out.gaussians
            point = OverfitPoint(step, time.perf_counter() - start, float(loss.total.detach()),
                                 float(psnr(loss.render.rgb, loss.target_rgb)),
                                 float(depth_abs_rel(loss.render.depth, loss.target_depth)),
                                 surface_share(g.means[0].detach(), g.opacities[0].detach(), grid))
            curve.append(point)
            if progress is not None:
                progress(point)
        if step == steps:
            break
        set_lr(optimizer, schedule(step))
        optimizer.zero_grad(set_to_none=True)
        loss.total.backward()
        clip_gradients(model.parameters(), cfg.clip_grad_norm)
        optimizer.step()
    return curve
