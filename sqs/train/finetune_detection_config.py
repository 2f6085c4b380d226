"""Detection fine-tuning's configuration (DetectionFinetuneConfig, a Recipe) and its named presets, each a
complete value; no torch here. The head is sqs/train/finetune_detection.py.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated

from sqs.config import NON_NEGATIVE, POSITIVE, as_tuples, resolve_preset
from sqs.model import detector_config as detectors
from sqs.model.detector_config import DetectorConfig
from sqs.model.interaction_config import InteractionConfig
from sqs.train.photometric_config import PhotometricConfig
from sqs.train.modes import check_mode, loads_backbone, uses_queries
from sqs.train.recipe import PAPER_BACKBONE_LR_MULT, PAPER_BATCH, PAPER_LR, Recipe, lr_for_batch


@dataclass(frozen=True)
class DetectionAugmentConfig:
    """SparseBEV's detection augmentations (sqs/train/detection_augment.py), R50 704 x 256's values by default.

    enabled: off keeps the stored images as they are (the demo and the tests). resize: the range of the resize
    factor against source_hw (H, W pixels, nuScenes' 900 x 1600); final_hw: the crop fed to the network; flip:
    left-right image flip with probability 1/2 (the cameras follow, the world does not mirror); rotation: the BEV
    rotation range ±rad; scale: the BEV scale range.
    """

    enabled: bool = False
    resize: Annotated[tuple[float, float], POSITIVE] = (0.38, 0.55)
    source_hw: Annotated[tuple[int, int], POSITIVE] = (900, 1600)
    final_hw: Annotated[tuple[int, int], POSITIVE] = (256, 704)
    flip: bool = True
    rotation: Annotated[float, NON_NEGATIVE] = 0.3925
    scale: Annotated[tuple[float, float], POSITIVE] = (0.95, 1.05)

    def __post_init__(self):
        for name in ("resize", "scale"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"finetune_detection.augment.{name}: {(lo, hi)} must be (low, high) with low <= high")


@dataclass(frozen=True)
class DetectionFinetuneConfig(Recipe):
    """A Recipe (sqs/train/recipe.py) and the detector's own fields; None = the preset's (PRESETS).

    mode: scratch | backbone | queries | sqs (sqs/train/modes.py); "" = the pipeline branch's variant label
        (scratch without one).
    model: the detector (a DetectorConfig; a table sets some fields over the preset's); its interaction's
        `enabled` and widths follow the mode and the export.
    offset_lr_mult: the LR factor of the adaptive sampling offsets (SparseBEV's paramwise_cfg).
    augment: SparseBEV's image and BEV augmentations (DetectionAugmentConfig; a table sets some fields).
    photometric: SparseBEV's colour augmentation (its `GpuPhotoMetricDistortion`, the same draws as
        GaussianFormer's per-camera distortion, sqs/train/photometric.py), each image of each frame its own draw.
    """

    preset: str = "demo"
    mode: str = ""
    model: DetectorConfig | None = None
    offset_lr_mult: Annotated[float, NON_NEGATIVE] | None = None
    augment: DetectionAugmentConfig | None = None
    photometric: PhotometricConfig | None = None

    def __post_init__(self):
        resolve_preset(self, "finetune_detection", nested=("model", "augment", "photometric"))
        if isinstance(self.model.interaction, dict):  # a nested table of the model's table
            interaction = InteractionConfig(**as_tuples(self.model.interaction))
            object.__setattr__(self, "model", dataclasses.replace(self.model, interaction=interaction))
        check_mode(self.mode, "finetune_detection")
        self.check_recipe("finetune_detection")

    @property
    def loads_backbone(self) -> bool:
        return loads_backbone(self.mode or "scratch")

    @property
    def interacts(self) -> bool:
        return uses_queries(self.mode or "scratch")


PRESETS: dict[str, DetectionFinetuneConfig] = {}  # filled below, each a complete value
PAPER_PRESETS = ("paper", "r50_400q_36ep", "r101_1408x512")  # SparseBEV's configurations (the paper's rows)
DetectionFinetuneConfig.presets = PRESETS
_COMMON = dict(split="train", label_fraction=1.0, label_seed=0, weight_decay=0.01, clip_grad_norm=35.0,
               backbone_weights="", backbone_format="mmdet", backbone_weights_style="pytorch",
               backbone_weights_dcn=(False, False, False, False),
               backbone_weights_ignore=("neck.*", "rpn_head.*", "roi_head.*"),  # nuImages Cascade Mask R-CNN's
               backbone_key_prefix="",
               offset_lr_mult=0.1, seed=0, fail_at_step=0, skip_nonfinite=0, precision="fp32",
               autocast_scope="model", loss_scale="dynamic", schedule_by="step",
               augment=DetectionAugmentConfig(),
               photometric=PhotometricConfig())
# SparseBEV's schedule (configs/r50_nuimg_704x256.py): AdamW 2e-4 at a global batch of 8, 500 warm-up steps from
# 1/3 of the peak, cosine to 1e-3 of it moved once per epoch (mmcv's by_epoch=True), clip 35; 8 frames and its
# image and BEV augmentations.
_SPARSEBEV = dict(steps=0, batch_size=PAPER_BATCH, lr=PAPER_LR, warmup_steps=500, warmup_init_lr=1 / 3 * PAPER_LR,
                  min_lr_ratio=1e-3,
                  checkpoint_every=2000, log_every=10, flip_prob=0.0, loader_workers=2)
# mmcv's fp16 as SparseBEV runs it (`fp16 = dict(loss_scale=512)`: @auto_fp16 on extract_img_feat only, the
# head in float32, Fp16OptimizerHook's static scale 512); CUDA only, float32 on CPU. With it mmcv's per-epoch cosine.
_SPARSEBEV_AUG = {"augment": DetectionAugmentConfig(enabled=True), "photometric": PhotometricConfig(enabled=True),
                  "precision": "fp16", "autocast_scope": "encoder", "loss_scale": "static", "schedule_by": "epoch"}
_R50 = dataclasses.replace(detectors.PRESETS["paper"], num_frames=8, grad_checkpoint=True)
_R101 = dataclasses.replace(detectors.PRESETS["paper_r101"], num_frames=8, grad_checkpoint=True)
PRESETS.update({
    # SparseBEV R50 704 x 256, 900 queries, 24 epochs (configs/r50_nuimg_704x256.py).
    "paper": DetectionFinetuneConfig(
        preset="paper", model=_R50, epochs=24.0, backbone_lr_mult=PAPER_BACKBONE_LR_MULT, **_SPARSEBEV,
        **(_COMMON | _SPARSEBEV_AUG)),
    # The paper's Table 2 R50 row: 400 queries, 36 epochs (configs/r50_nuimg_704x256_400q_36ep.py).
    "r50_400q_36ep": DetectionFinetuneConfig(
        preset="r50_400q_36ep", model=dataclasses.replace(_R50, num_queries=400), epochs=36.0,
        backbone_lr_mult=PAPER_BACKBONE_LR_MULT, **_SPARSEBEV, **(_COMMON | _SPARSEBEV_AUG)),
    # The R101 row at 1408 x 512 (configs/r101_nuimg_1408x512.py): twice the resize, 5 levels; its backbone trains
    # at 0.2 x (that config's `img_backbone` lr_mult), the one recipe whose upstream ratio is not 0.1.
    "r101_1408x512": DetectionFinetuneConfig(
        preset="r101_1408x512", model=_R101, epochs=24.0, backbone_lr_mult=0.2, **_SPARSEBEV,
        **(_COMMON | _SPARSEBEV_AUG | {"augment": DetectionAugmentConfig(enabled=True, resize=(0.76, 1.1),
                                                                     final_hw=(512, 1408))})),
    # Minutes on 2 CPU cores on 256 x 704 shards, at SparseBEV's optimiser: its peak LR scaled to the batch of 2
    # (5e-5) and the backbone at 0.1 x in every mode, scratch included, so a loaded backbone keeps what
    # pre-training learnt (issue 27). Its detector trains every backbone layer and BatchNorm in both branches
    # (detector_config's "demo"), as the demo pre-training does: scratch gets no frozen random stem.
    "demo": DetectionFinetuneConfig(
        preset="demo", model=detectors.PRESETS["demo"], steps=300, epochs=0.0, batch_size=2, lr=lr_for_batch(2),
        warmup_steps=30, warmup_init_lr=1 / 3 * lr_for_batch(2), min_lr_ratio=1e-2,
        backbone_lr_mult=PAPER_BACKBONE_LR_MULT, checkpoint_every=100, log_every=1, flip_prob=0.5, loader_workers=0,
        **_COMMON),
    # Seconds: the tiny detector on 64 x 176 shards (tests, the smoke pipeline); the same optimiser at batch 1.
    "tiny": DetectionFinetuneConfig(
        preset="tiny", model=detectors.PRESETS["tiny"], steps=4, epochs=0.0, batch_size=1, lr=lr_for_batch(1),
        warmup_steps=0, warmup_init_lr=lr_for_batch(1), min_lr_ratio=0.1, backbone_lr_mult=PAPER_BACKBONE_LR_MULT,
        checkpoint_every=4, log_every=1, flip_prob=0.0, loader_workers=0, **_COMMON),
})  # fmt: skip
