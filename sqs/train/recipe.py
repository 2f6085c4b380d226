"""The training recipe: what every training run (pre-training and each fine-tuning) shares.

    @dataclass(frozen=True)
    class OccupancyFinetuneConfig(Recipe):   # the recipe's fields, then the head's own (model, loss, ...)
        ...

A run's configuration is its recipe plus what its model needs; the recipe's fields are the same names with the
same meaning in every stage (`pretrain.lr`, `finetune_occupancy.lr`, `finetune_detection.lr`).

Presets. Each configuration class has named presets (its `presets`, the PRESETS of its module), every one a
complete value (every field set, nested tables included) written out in one place. A configuration names one
(`preset = "demo"`) and sets what differs; a field it leaves out (None) is the preset's, so a preset is the one
place to read a run's values from (`sqs config PIPELINE.toml STAGE` prints them with where each came from). A
pipeline loader (sqs/config.py) starts from the named preset, so that
`model = { num_gaussians = 600 }` changes that field of the preset's model and keeps the rest. After construction every
field is concrete, and the resolved value is a fixed point: building it again from `dataclasses.asdict` of
itself gives it back (the stage's cache key hashes it).

This module imports no torch: the stages' parameter classes are read whenever a pipeline is loaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar
from typing import Annotated

from sqs.config import FRACTION, NON_NEGATIVE, POSITIVE, PROBABILITY, OneOf, Range

# 140 x the paper's longest schedule (20 epochs of 28,130 samples at batch 8 is 70,000 steps): at 0.1 s a step,
# faster than any preset's, 10^7 steps run 12 days; a count past it (steps = 1e12) is a typo that would run on
MAX_STEPS = 10_000_000
MAX_EPOCHS = 10_000  # epochs x samples / batch_size must still be at most MAX_STEPS (total_steps)

WEIGHT_FORMATS = ("mmdet", "torchvision", "sqs")  # sqs.model.backbone_weights.FORMATS
RANDOM = "random"  # backbone_weights that says "random init" explicitly
# Presets that start from a checkpoint (the paper's: "paper", "paper_*"): a configuration built on one must name
# the file or say "random"; the presets themselves leave the path to the user ("", the file is not redistributed).
WEIGHTS_REQUIRED_PREFIX = "paper"

# What mmdetection3d's FCOS3D ResNet-101-DCN checkpoint (`fcos3d_r101_caffe_fpn_gn-head_dcn_2x8_1x_nus-mono3d`) is:
# caffe style, DCNv2 in stages 3 and 4, with its FPN (256 wide, not this model's) and its mono-3D head beside the
# backbone, under a detector's `backbone.*` / `neck.*` / `bbox_head.*`.
FCOS3D_WEIGHTS = dict(backbone_format="mmdet", backbone_weights_style="caffe",
                      backbone_weights_dcn=(False, False, True, True),
                      backbone_weights_ignore=("neck.*", "bbox_head.*"), backbone_key_prefix="")  # fmt: skip
# The same network as DETR3D converted it (GaussianFormer's `ckpts/r101_dcn_fcos3d_pretrain.pth`, which its configs
# load into `img_backbone`): `img_backbone.*` and `img_neck.*`, no head (checkpoints/README.md).
FCOS3D_DETR3D_WEIGHTS = dict(FCOS3D_WEIGHTS, backbone_weights_ignore=("img_neck.*",), backbone_key_prefix="img_")
# Both papers' fine-tuning optimiser (GaussianFormer `config/_base_/misc.py`, SparseBEV
# `configs/r50_nuimg_704x256.py`): AdamW peak 2e-4 at a global batch of 8, the image backbone at 0.1 x that.
PAPER_LR, PAPER_BATCH, PAPER_BACKBONE_LR_MULT = 2e-4, 8, 0.1


def lr_for_batch(batch_size: int, lr: float = PAPER_LR, batch: int = PAPER_BATCH) -> float:
    """The paper's peak LR (`lr` at a global batch of `batch`) scaled linearly to `batch_size` (the linear scaling
    rule that mmdet's `auto_scale_lr` applies): the LR of the presets that train on smaller batches."""
    return lr * batch_size / batch


# A torchvision ImageNet ResNet: pytorch style, no DCN, its classifier beside the trunk.
TORCHVISION_WEIGHTS = dict(backbone_format="torchvision", backbone_weights_style="pytorch",
                           backbone_weights_dcn=(False, False, False, False), backbone_weights_ignore=("fc.*",),
                           backbone_key_prefix="")


@dataclass(frozen=True)
class Recipe:
    """Optimiser, schedule, length, batch, checkpointing, seeds and the labelled share of one training run.

    preset: the named complete configuration the fields left None come from.
    split: the samples.parquet split trained on ("" = every sample).
    label_fraction: the share of the split's samples used, in (0, 1], chosen by label_seed and nested across
        fractions (sqs.train.labels). Pre-training reads no labels: it keeps 1 and takes its share with
        data_fraction / load_interval instead (sqs/train/pretrain_config.py); `sample_positions` says which.
    steps: optimiser steps, at most MAX_STEPS; 0 = epochs x samples / batch_size, rounded up. epochs: used when
        steps is 0 (at most MAX_EPOCHS).
    batch_size: the global batch (samples per step over all workers); must divide by the worker count.
    lr, warmup_steps, warmup_init_lr, min_lr_ratio: the schedule (sqs.train.optim.Schedule): a linear warm-up
        from warmup_init_lr (an LR, not a ratio) to lr, then a cosine to min_lr_ratio x lr.
    schedule_by: "step" (the cosine moves every step, GaussianFormer's timm scheduler) or "epoch" (once per epoch
        of the labelled samples, mmcv's `by_epoch=True` that SparseBEV's configs use; sqs/train/optim.py).
    weight_decay: AdamW's. clip_grad_norm: max total gradient L2 norm (0 = off).
    backbone_lr_mult: the image backbone's LR as a fraction of the rest's.
    backbone_weights: the checkpoint the backbone starts from where the run does not load a pre-trained one:
        a path, "random" (random init, said explicitly), or "" (random init; refused on the paper's presets
        (WEIGHTS_REQUIRED_PREFIX), which start from a checkpoint: a paper run must name it or say "random").
    backbone_format: how the file names its keys: "mmdet" | "torchvision" | "sqs" (sqs/model/backbone_weights.py).
    backbone_weights_style, backbone_weights_dcn: what the file is: its ResNet style ("caffe" | "pytorch") and
        its DCN layout per stage (layer1..4); a network or file that disagrees is an error naming the keys.
    backbone_weights_ignore: fnmatch patterns of the file's keys that are not the backbone's (an FCOS3D
        checkpoint's "neck.*", "bbox_head.*"); loading fails unless the unmatched keys are exactly these.
    backbone_key_prefix: what the file puts before the format's `backbone.` / `neck.`: "" (a detector's keys,
        mmdetection3d's FCOS3D file) or "img_" (`img_backbone.*`, DETR3D's converted FCOS3D file that GaussianFormer
        loads; FCOS3D_DETR3D_WEIGHTS declares it). `sqs weights-info FILE` says which a file has.
    checkpoint_every, log_every: intervals in steps (the last step always does both).
    seed: model init, data order, flips, dropout. flip_prob: the consistent horizontal flip's probability.
    precision: "fp32" | "bf16" | "fp16", the autocast on CUDA (sqs/train/mixed_precision.py; fp16 with a loss
        scaler at 512); on CPU the loop trains in float32 whatever it says. bf16 is refused on a GPU without it.
    autocast_scope: "model" (the forward and the loss under autocast) | "encoder" (the image encoder alone, its
        features handed on in float32: mmcv's fp16 as SparseBEV runs it).
    loss_scale: fp16's scaler: "static" (512 throughout, mmcv's Fp16OptimizerHook(loss_scale=512.)) | "dynamic"
        (torch's GradScaler from 512).
    loader_workers: DataLoader processes per worker (0 = load in the training process; results do not change).
    fail_at_step: test hook, 0 = off. The last rank raises InjectedFailure in step `fail_at_step` (after its
        backward pass) on an attempt that did not start from a checkpoint, so with fail_at_step >
        checkpoint_every the failure happens once, after the first checkpoint, and the restarted attempt
        resumes from it and finishes.
    skip_nonfinite: how many steps with a non-finite loss term or gradient norm the run may skip (no optimiser
        step; counted as `nonfinite_steps` in the metrics); 0 = the first one fails the run, naming the step,
        the term and the batch's samples.
    """

    presets: ClassVar[dict] = {}  # each configuration class's own: name -> complete value

    preset: str = ""
    split: str | None = None
    label_fraction: Annotated[float, FRACTION] | None = None
    label_seed: Annotated[int, NON_NEGATIVE] | None = None
    steps: Annotated[int, Range(ge=0, le=MAX_STEPS)] | None = None
    epochs: Annotated[float, Range(ge=0, le=MAX_EPOCHS)] | None = None
    batch_size: Annotated[int, POSITIVE] | None = None
    lr: Annotated[float, POSITIVE] | None = None
    warmup_steps: Annotated[int, NON_NEGATIVE] | None = None
    warmup_init_lr: Annotated[float, NON_NEGATIVE] | None = None
    min_lr_ratio: Annotated[float, PROBABILITY] | None = None
    schedule_by: Annotated[str, OneOf(("step", "epoch"))] | None = None
    weight_decay: Annotated[float, NON_NEGATIVE] | None = None
    clip_grad_norm: Annotated[float, NON_NEGATIVE] | None = None
    backbone_lr_mult: Annotated[float, NON_NEGATIVE] | None = None
    backbone_weights: str | None = None
    backbone_format: Annotated[str, OneOf(WEIGHT_FORMATS)] | None = None
    backbone_weights_style: Annotated[str, OneOf(("pytorch", "caffe"))] | None = None
    backbone_weights_dcn: tuple[bool, bool, bool, bool] | None = None
    backbone_weights_ignore: tuple[str, ...] | None = None
    backbone_key_prefix: Annotated[str, OneOf(("", "img_"))] | None = None
    checkpoint_every: Annotated[int, POSITIVE] | None = None
    log_every: Annotated[int, POSITIVE] | None = None
    seed: Annotated[int, NON_NEGATIVE] | None = None
    flip_prob: Annotated[float, PROBABILITY] | None = None
    loader_workers: Annotated[int, NON_NEGATIVE] | None = None
    fail_at_step: Annotated[int, NON_NEGATIVE] | None = None
    skip_nonfinite: Annotated[int, NON_NEGATIVE] | None = None
    precision: Annotated[str, OneOf(("fp32", "bf16", "fp16"))] | None = None
    autocast_scope: Annotated[str, OneOf(("model", "encoder"))] | None = None
    loss_scale: Annotated[str, OneOf(("dynamic", "static"))] | None = None

    def total_steps(self, num_samples: int) -> int:
        """steps, else epochs x num_samples / batch_size rounded up; ValueError past MAX_STEPS (the samples are
        known only once the data is)."""
        if self.steps > 0:
            return self.steps
        steps = math.ceil(self.epochs * num_samples / self.batch_size)
        if steps > MAX_STEPS:
            raise ValueError(f"epochs: {self.epochs:g} epochs of {num_samples:,} samples at batch_size "
                             f"{self.batch_size} are {steps:,} steps, more than {MAX_STEPS:,} (sqs/train/recipe.py)")
        return steps

    def steps_per_epoch(self, num_samples: int) -> int:
        """Schedule's steps_per_epoch: 0 for schedule_by "step", else the steps one pass over num_samples takes."""
        return math.ceil(num_samples / self.batch_size) if self.schedule_by == "epoch" else 0

    def sample_positions(self, num_samples: int) -> list[int]:
        """The split's sample positions this run trains on: the label subset (sqs/train/labels.py)."""
        from sqs.train.labels import label_subset

        return label_subset(num_samples, self.label_fraction, self.label_seed)

    def initial_weights(self) -> str | None:
        """The backbone checkpoint to load, or None for random init ("" or "random")."""
        return None if self.backbone_weights in ("", RANDOM) else self.backbone_weights

    def weight_declaration(self) -> dict:
        """load_backbone's keyword arguments for `backbone_weights` (sqs/model/backbone_weights.py)."""
        return {"format": self.backbone_format, "style": self.backbone_weights_style,
                "dcn_stages": self.backbone_weights_dcn, "ignore": self.backbone_weights_ignore,
                "key_prefix": self.backbone_key_prefix}  # fmt: skip

    def check_weights(self, where: str) -> None:
        """A configuration built on a paper preset (WEIGHTS_REQUIRED_PREFIX) (not the preset value itself) must set
        backbone_weights."""
        preset = type(self).presets.get(self.preset)
        if preset is None or preset is self:
            return  # a preset being built (its table is filled after), or one without presets
        if self.preset.startswith(WEIGHTS_REQUIRED_PREFIX) and self.backbone_weights == "":
            raise ValueError(f"{where}.backbone_weights: the {self.preset!r} preset starts from a checkpoint (the "
                             "paper's FCOS3D ResNet-101-DCN for occupancy, nuImages for detection); set it to the "
                             f"file's path, or to {RANDOM!r} to train from random weights on purpose")

    def check_recipe(self, where: str) -> None:
        """The recipe's own range checks; errors name `where` (the config table) and the field."""
        if not 0.0 < self.label_fraction <= 1.0:
            raise ValueError(f"{where}.label_fraction: expected a share in (0, 1], got {self.label_fraction}")
        if self.steps <= 0 and self.epochs <= 0:
            raise ValueError(f"{where}: set steps or epochs (both are 0)")
        for name in ("batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{where}.{name}: expected at least 1, got {getattr(self, name)}")
        if self.fail_at_step and self.fail_at_step <= self.checkpoint_every:
            raise ValueError(f"{where}.fail_at_step ({self.fail_at_step}) must come after the first checkpoint "
                             f"(checkpoint_every = {self.checkpoint_every}), or the restart fails again")
        if self.skip_nonfinite < 0:
            raise ValueError(f"{where}.skip_nonfinite: expected 0 or more, got {self.skip_nonfinite}")
        self.check_weights(where)
