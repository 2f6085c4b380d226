"""Occupancy fine-tuning's configuration (OccupancyFinetuneConfig, a Recipe) and its named presets, each a
complete value; no torch here. The head is sqs/train/finetune_occupancy.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from sqs.config import IMAGE_SIDE, resolve_preset
from sqs.model.interaction_config import InteractionConfig
from sqs.model.pretrainer_config import PAPER_BACKBONE, ModelConfig
from sqs.train.memory_floor import check_step_floor
from sqs.train.modes import check_mode
from sqs.train.occupancy_loss_config import OccupancyLossConfig
from sqs.train.photometric_config import PhotometricConfig
from sqs.train.recipe import (FCOS3D_WEIGHTS, PAPER_BACKBONE_LR_MULT, PAPER_BATCH, PAPER_LR,
                              TORCHVISION_WEIGHTS, Recipe, lr_for_batch)

# The occupancy Gaussians' layout: class scores, no colour (OccupancyConfig.gaussian_net); without the head's
# empty Gaussian the scores include the empty class (gs144000's 18).
LAYOUT = {"has_color": False, "num_semantics": 16, "sh_degree": None}  # 16: NUM_SEMANTIC_CLASSES
LAYOUT_NO_EMPTY = dict(LAYOUT, num_semantics=18)  # 18: NUM_DIRECT_SEMANTICS (sqs/model/occupancy_model.py)


@dataclass(frozen=True)
class OccupancyFinetuneConfig(Recipe):
    """A Recipe (sqs/train/recipe.py) and the occupancy model's own fields; None = the preset's (PRESETS).

    mode: scratch | backbone | queries | sqs (sqs/train/modes.py); "" in a pipeline = the branch's variant label.
    model: the Gaussian network (a ModelConfig; a table sets some fields over the preset's); depth, embed_dims
        and fpn_strides must match the pre-training's when the backbone is loaded; its layout fields are LAYOUT
        (LAYOUT_NO_EMPTY without the empty Gaussian).
    empty_gaussian: the head's learnt empty Gaussian (GaussianFormer's `with_empty`: True in gs25600; False in
        gs144000, whose Gaussians score the empty class themselves).
    interaction: the query interaction (k, num_heads, dropout, layers, knn_chunk); `enabled` and the widths
        follow the mode and the export.
    loss: OccupancyLossConfig (ce_weight, lovasz_weight, class_weighted, all_layers).
    input_size: (H, W) the images are resized to before the network.
    photometric: GaussianFormer's per-camera colour distortion (a PhotometricConfig, sqs/train/photometric.py),
        seeded by (seed, epoch, sample, camera); on in the paper presets, off in the demo.
    """

    preset: str = "demo"
    mode: str = ""
    model: ModelConfig | None = None
    empty_gaussian: bool | None = None
    interaction: InteractionConfig | None = None
    loss: OccupancyLossConfig | None = None
    input_size: Annotated[tuple[int, int], IMAGE_SIDE] | None = None
    photometric: PhotometricConfig | None = None

    def __post_init__(self):
        resolve_preset(self, "finetune_occupancy", nested=("model", "interaction", "loss", "photometric"))
        check_mode(self.mode, "finetune_occupancy")
        layout = LAYOUT if self.empty_gaussian else LAYOUT_NO_EMPTY
        wrong = [k for k, v in layout.items() if getattr(self.model, k) != v]
        if wrong:
            raise ValueError(f"finetune_occupancy.model: {wrong} are fixed by the occupancy layout ({layout}, "
                             f"empty_gaussian = {self.empty_gaussian})")  # fmt: skip
        self.check_recipe("finetune_occupancy")
        check_step_floor("finetune_occupancy", self.model, self.input_size)


PRESETS: dict[str, OccupancyFinetuneConfig] = {}  # filled below, each a complete value
OccupancyFinetuneConfig.presets = PRESETS
_DEMO_NET = ModelConfig(depth=18, backbone_norm="batch", frozen_stages=0, embed_dims=64, num_gaussians=1000,
                        sh_degree=None, has_color=False, num_semantics=16, scale_range=(0.08, 1.0),
                        ffn_dims=256, image_size=(256, 704))  # fmt: skip
MEMORY_SAVERS = dict(grad_checkpoint=True, sampling_chunk=4096)  # the paper presets' memory savers
_PAPER = dict(
    split="train", label_fraction=1.0, label_seed=0, steps=0, epochs=20.0, batch_size=PAPER_BATCH, lr=PAPER_LR,
    warmup_steps=500, warmup_init_lr=1e-6, min_lr_ratio=0.1, schedule_by="step", weight_decay=0.01,
    clip_grad_norm=35.0, backbone_lr_mult=PAPER_BACKBONE_LR_MULT,
    backbone_weights="", **FCOS3D_WEIGHTS, checkpoint_every=2000, log_every=10, seed=0, flip_prob=0.5,
    loader_workers=2, fail_at_step=0, skip_nonfinite=0, precision="fp32", interaction=InteractionConfig(),
    empty_gaussian=True,
    autocast_scope="model", loss_scale="dynamic",
    loss=OccupancyLossConfig(),
    input_size=(864, 1600), photometric=PhotometricConfig(enabled=True),
)  # fmt: skip
PRESETS.update({
    # GaussianFormer-25600's recipe (4 decoder layers, 25,600 Gaussians of 0.08-0.64 m, D = 128) on the paper's
    # image encoder (FCOS3D's ResNet-101-DCN, caffe style; GaussianFormer's FPN, strides 8-64), so the paper
    # pre-training's backbone and FPN load as they are; batch 8 over the GPUs (1 per GPU in its config);
    # GaussianFormer's photometric distortion.
    # Backbone checkpointing and chunked sampling (GaussianFormer's with_cp): without them a step keeps 25 GiB for
    # backward, over a 24 GB GPU; with them 13 GiB (bench/memory.py, docs/scale.md).
    "paper": OccupancyFinetuneConfig(preset="paper", model=ModelConfig(num_layers=4, **PAPER_BACKBONE, **LAYOUT,
                                                                       **MEMORY_SAVERS), **_PAPER),
    # Table 1's baseline row (29.83 IoU / 19.10 mIoU): GaussianFormer with 144,000 Gaussians, as
    # config/nuscenes_gs144000.py builds it (docs/reference-model.md §2.13): scales 0.08-0.32 m, steps of at most
    # (2, 2, 0.5) m, no opacity (`include_opa=False`), no empty Gaussian (`with_empty=False`: 18 class scores,
    # empty and GaussianFormer's noise channel among them), identity-activated scores, the sparse conv without
    # its output projection, the loss on every decoder layer (`apply_loss_type='all'`, the layers' mean); the
    # same backbone and recipe.
    "paper_gs144000": OccupancyFinetuneConfig(
        preset="paper_gs144000",
        model=ModelConfig(num_layers=4, num_gaussians=144_000, scale_range=(0.08, 0.32), unit_xyz=(2.0, 2.0, 0.5),
                          has_opacity=False, semantics_activation="identity", self_encoding_proj=False,
                          **PAPER_BACKBONE, **LAYOUT_NO_EMPTY, **MEMORY_SAVERS),
        **dict(_PAPER, empty_gaussian=False, loss=OccupancyLossConfig(all_layers=True))),
    # Minutes on 2 CPU cores: the demo network with 1,000 Gaussians of 0.08-1.0 m on 128 x 352 inputs, 300 steps
    # of 1 sample with a short warm-up, at the paper's optimiser: its peak LR scaled to the batch of 1 (2.5e-5)
    # and the backbone at 0.1 x, in every mode, scratch included (issue 27: the former 5e-3 at backbone x 1 moved
    # the conv weights by 0.99 of their norm in 100 steps and overwrote what pre-training had put there). The
    # empty Gaussian starts at weight 10, so at this LR the class scores take longer to lift voxels off "empty".
    "demo": OccupancyFinetuneConfig(
        preset="demo", split="train", label_fraction=1.0, label_seed=0, steps=300, epochs=0.0, batch_size=1,
        lr=lr_for_batch(1), warmup_steps=30, warmup_init_lr=1e-6, min_lr_ratio=0.1, schedule_by="step",
        weight_decay=0.01,
        clip_grad_norm=35.0, backbone_lr_mult=PAPER_BACKBONE_LR_MULT, backbone_weights="", **TORCHVISION_WEIGHTS,
        checkpoint_every=100, log_every=1,
        seed=0, flip_prob=0.5, loader_workers=0, fail_at_step=0, skip_nonfinite=0, precision="fp32", model=_DEMO_NET,
        empty_gaussian=True,
        autocast_scope="model", loss_scale="dynamic",
        interaction=InteractionConfig(gaussian_dims=64, param_dims=14),
        loss=OccupancyLossConfig(), input_size=(128, 352), photometric=PhotometricConfig(enabled=False),
    ),
})  # fmt: skip
