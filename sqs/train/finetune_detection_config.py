"""Detection fine-tuning's configuration (DetectionFinetuneConfig, a Recipe) and its named presets, each a
complete value; no torch here. The head is sqs/train/finetune_detection.py.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated

from sqs.model import detector_config as detectors
from sqs.model.detector_config import DetectorConfig
from sqs.model.interaction_config import InteractionConfig
from sqs.pipeline.config import NON_NEGATIVE
from sqs.train.modes import check_mode, loads_backbone, uses_queries
from sqs.train.recipe import Recipe, as_tuples, resolve_preset


@dataclass(frozen=True)
class DetectionFinetuneConfig(Recipe):
    """A Recipe (sqs/train/recipe.py) and the detector's own fields; None = the preset's (PRESETS).

    mode: scratch | backbone | queries | sqs (sqs/train/modes.py); "" = the pipeline branch's variant label
        (scratch without one).
    model: the detector (a DetectorConfig; a table sets some fields over the preset's); its interaction's
        `enabled` and widths follow the mode and the export.
    offset_lr_mult: the LR factor of the adaptive sampling offsets (SparseBEV's paramwise_cfg).
    """

    preset: str = "demo"
    mode: str = ""
    model: DetectorConfig | None = None
    offset_lr_mult: Annotated[float, NON_NEGATIVE] | None = None

    def __post_init__(self):
        resolve_preset(self, "finetune_detection", nested=("model",))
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
DetectionFinetuneConfig.presets = PRESETS
_COMMON = dict(split="train", label_fraction=1.0, label_seed=0, weight_decay=0.01, clip_grad_norm=35.0,
               backbone_weights="", backbone_format="mmdet", backbone_weights_style="pytorch",
               backbone_weights_dcn=(False, False, False, False),
               backbone_weights_ignore=("neck.*", "rpn_head.*", "roi_head.*"),  # nuImages Cascade Mask R-CNN's
               offset_lr_mult=0.1, seed=0, fail_at_step=0, skip_nonfinite=0)
PRESETS.update({
    # SparseBEV R50 704 x 256 (configs/r50_nuimg_704x256.py): 24 epochs at a global batch of 8, warm-up from 1/3.
    "paper": DetectionFinetuneConfig(
        preset="paper", model=detectors.PRESETS["paper"], steps=0, epochs=24.0, batch_size=8, lr=2e-4,
        warmup_steps=500, warmup_init_lr=1 / 3 * 2e-4, min_lr_ratio=1e-3, backbone_lr_mult=0.1,
        checkpoint_every=2000, log_every=10, flip_prob=0.5, loader_workers=2, **_COMMON),
    # Minutes on 2 CPU cores on 256 x 704 shards; the random-init backbone trains at the full LR.
    "demo": DetectionFinetuneConfig(
        preset="demo", model=detectors.PRESETS["demo"], steps=300, epochs=0.0, batch_size=2, lr=1e-3,
        warmup_steps=30, warmup_init_lr=1 / 3 * 1e-3, min_lr_ratio=1e-2, backbone_lr_mult=1.0, checkpoint_every=100,
        log_every=1, flip_prob=0.5, loader_workers=0, **_COMMON),
    # Seconds: the tiny detector on 64 x 176 shards (tests, the smoke pipeline).
    "tiny": DetectionFinetuneConfig(
        preset="tiny", model=detectors.PRESETS["tiny"], steps=4, epochs=0.0, batch_size=1, lr=2e-3,
        warmup_steps=0, warmup_init_lr=2e-3, min_lr_ratio=0.1, backbone_lr_mult=1.0, checkpoint_every=4,
        log_every=1, flip_prob=0.0, loader_workers=0, **_COMMON),
})  # fmt: skip
