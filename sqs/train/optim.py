"""Optimiser, learning-rate schedule and gradient clipping of SQS pre-training.

What GaussianFormer's training loop (which the SQS fork's pretrain.py reuses) does, docs/reference-model.md §2.11:
AdamW with weight decay 0.01 on every parameter; peak LR 2e-4; the image backbone at 0.1 x the LR; a linear
warm-up over 500 steps from 1e-6; cosine decay to 0.1 x the peak by the last step, stepped every iteration;
gradients clipped to a total L2 norm of 35.

The backbone multiplier lives in the param groups: every group carries `lr_mult`, and `set_lr` writes
`lr * lr_mult` into each group, so the schedule stays one number per step.
Departure: timm's cosine (GaussianFormer) counts the cosine from step 0 underneath the warm-up; here it starts
where the warm-up ends (timm's `warmup_prefix=True`), so the peak is actually reached.

SparseBEV's cosine (`configs/r50_nuimg_704x256.py`, `lr_config = dict(policy='CosineAnnealing', by_epoch=True)`,
mmcv `runner/hooks/lr_updater.py`) moves once per epoch: every step of epoch e (counted from 0) after the warm-up
gets the cosine at e / epochs, so the last epoch trains at cos((E - 1) / E), above the minimum. `steps_per_epoch`
selects that (the recipe's `schedule_by = "epoch"`); 0 keeps the per-step cosine.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class Schedule:
    """The learning rate at each optimiser step: linear warm-up, then cosine.

    peak_lr: the LR reached when the warm-up ends; warmup_steps: its length (0: start at the peak);
    total_steps: the run's length; warmup_init_lr: the LR of step 0; min_lr_ratio: the last step's LR as a
    fraction of the peak (per step; per epoch the floor the cosine heads for); steps_per_epoch: 0 for a cosine
    that moves every step, else the steps of one epoch, the cosine moving once per epoch as mmcv's by_epoch.
    """

    peak_lr: float
    warmup_steps: int
    total_steps: int
    warmup_init_lr: float = 1e-6
    min_lr_ratio: float = 0.1
    steps_per_epoch: int = 0

    def __call__(self, step: int) -> float:
        """LR for the update that follows `step` completed updates (step 0 is the first update)."""
        if step < self.warmup_steps:
            return self.warmup_init_lr + (self.peak_lr - self.warmup_init_lr) * step / self.warmup_steps
        progress = self._epoch_progress(step) if self.steps_per_epoch > 0 else self._step_progress(step)
        min_lr = self.min_lr_ratio * self.peak_lr
        return min_lr + 0.5 * (self.peak_lr - min_lr) * (1.0 + math.cos(math.pi * progress))

    def _step_progress(self, step: int) -> float:
        decay_steps = max(1, self.total_steps - 1 - self.warmup_steps)  # the last update gets the minimum
        return min(1.0, (step - self.warmup_steps) / decay_steps)

    def _epoch_progress(self, step: int) -> float:
        epochs = max(1, math.ceil(self.total_steps / self.steps_per_epoch))
        return min(1.0, (step // self.steps_per_epoch) / epochs)

    def to_dict(self) -> dict:
        return asdict(self)


def build_optimizer(model: nn.Module, lr: float, weight_decay: float = 0.01, backbone_lr_mult: float = 1.0,
                    betas: tuple[float, float] = (0.9, 0.999),
                    name_mults: dict[str, float] | None = None) -> torch.optim.AdamW:  # fmt: skip
    """AdamW over the trainable parameters of `model` in groups: "backbone" (the parameters under
    `model.backbone`, LR x backbone_lr_mult), one group per `name_mults` key (parameters whose dotted name has
    `key` as one or more whole parts, "anchors" matching "anchors.anchor", LR x its value: SparseBEV's paramwise_cfg
    gives the sampling offsets 0.1) and "rest". Frozen parameters (requires_grad False) are left out; empty groups
    too.

    Weight decay applies to every parameter, norms and biases included, as in GaussianFormer's config.
    The update is torch's fused AdamW (one kernel over all the parameters; on CPU ~10x faster than the loop over
    them, the same update up to float rounding: tests/test_optim.py).
    """
    name_mults = name_mults or {}
    backbone = getattr(model, "backbone", None)
    backbone_ids = {id(p) for p in backbone.parameters()} if backbone is not None else set()
    groups = {"backbone": [], **{key: [] for key in name_mults}, "rest": []}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if id(p) in backbone_ids:
            groups["backbone"].append(p)
        else:
            groups[next((key for key in name_mults if f".{key}." in f".{name}."), "rest")].append(p)
    mults = {"backbone": backbone_lr_mult, **name_mults, "rest": 1.0}
    param_groups = [{"params": ps, "name": name, "lr_mult": mults[name], "lr": lr * mults[name]}
                    for name, ps in groups.items() if ps]  # fmt: skip
    fused = all(p.device.type in ("cpu", "cuda") for group in param_groups for p in group["params"])
    return torch.optim.AdamW(param_groups, lr=lr, betas=betas, weight_decay=weight_decay, fused=fused)


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Write `lr` x each group's `lr_mult` into the groups."""
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("lr_mult", 1.0)


def clip_gradients(parameters: Iterable[Tensor], max_norm: float) -> Tensor:
    """Scale the gradients so that their total L2 norm is at most `max_norm` (0 or less: no clipping).
    Returns the total norm before clipping, for logging."""
    params = [p for p in parameters if p.grad is not None]
    if not params:
        return torch.zeros(())
    if max_norm <= 0:
        return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in params]))
    return torch.nn.utils.clip_grad_norm_(params, max_norm)
