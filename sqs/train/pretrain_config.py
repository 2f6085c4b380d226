"""Pre-training's configuration (PretrainConfig, a Recipe) and its named presets, each a complete value; no
torch here (a stage's parameters are read whenever a pipeline is loaded). The run is sqs/train/pretrain.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from sqs.config import FRACTION, IMAGE_SIDE, NON_NEGATIVE, POSITIVE, resolve_preset
from sqs.model.pretrainer_config import PAPER_BACKBONE, ModelConfig
from sqs.train.memory_floor import check_step_floor
from sqs.train.recipe import FCOS3D_WEIGHTS, TORCHVISION_WEIGHTS, Recipe
from sqs.train.reconstruction_loss_config import LossConfig


@dataclass(frozen=True)
class PretrainConfig(Recipe):
    """A Recipe (sqs/train/recipe.py: optimiser, schedule, length, batch, checkpoints, seeds, the share of the
    samples used) and pre-training's own fields; a field left None is the preset's (PRESETS, "demo" or "paper").
    The worker count comes from the pipeline's `train` table.

    model: the network (a ModelConfig; a table sets some fields over the preset's, e.g. {num_gaussians = 500}).
    loss: the reconstruction loss (a LossConfig: objective, weights, render_size, ...), likewise.
    input_size: (H, W) pixels the images are resized to before the network (intrinsics scaled with them);
        the loss's targets still come from the stored images. A model, input and render size whose step needs
        more than a GPU holds are refused (sqs/train/memory_floor.py).
    anchor_lr_mult: the LR factor of the K learnable anchors (`anchors.anchor`, shared by every sample) against
        the rest of the network; 1 is the paper's. Below 1 the per-sample refinement has to do more of the
        placing; 0 keeps the anchors at their initialisation (on pipelines/geometry.toml that moved the Gaussians
        more between samples and no nearer the surfaces: docs/results.md, "The next changes on the pool").
    preview_every: steps between render previews (the last step always writes one); preview_cameras: cameras
        of the first sample shown per preview.
    data_fraction, data_seed, load_interval: the share of the split pre-trained on (sqs.train.samples.data_subset):
        every load_interval-th sample (the SQS fork's `load_interval`, 2 in its pre-training config), then a
        data_seed-seeded nested share of them. The paper's ablations (Table 3) pre-train on a quarter of the
        training data: data_fraction = 0.25 with data_seed = the fine-tuning's label_seed selects the very quarter
        that fine-tuning's label_fraction = 0.25 selects. Pre-training has no labels, so its label_fraction stays 1.
    """

    preset: str = "demo"
    model: ModelConfig | None = None
    loss: LossConfig | None = None
    input_size: Annotated[tuple[int, int], IMAGE_SIDE] | None = None
    anchor_lr_mult: Annotated[float, NON_NEGATIVE] | None = None
    preview_every: Annotated[int, POSITIVE] | None = None
    preview_cameras: Annotated[int, NON_NEGATIVE] | None = None
    data_fraction: Annotated[float, FRACTION] | None = None
    data_seed: Annotated[int, NON_NEGATIVE] | None = None
    load_interval: Annotated[int, POSITIVE] | None = None

    def __post_init__(self):
        resolve_preset(self, "pretrain", nested=("model", "loss"))
        self.check_recipe("pretrain")
        if self.label_fraction != 1.0:
            raise ValueError(f"pretrain.label_fraction: pre-training reads no labels; its share of the data is "
                             f"data_fraction (got label_fraction = {self.label_fraction})")
        if not 0.0 < self.data_fraction <= 1.0:
            raise ValueError(f"pretrain.data_fraction: expected a share in (0, 1], got {self.data_fraction}")
        if self.load_interval < 1:
            raise ValueError(f"pretrain.load_interval: expected 1 or more, got {self.load_interval}")
        if self.preview_every < 1:
            raise ValueError(f"pretrain.preview_every: expected at least 1, got {self.preview_every}")
        check_step_floor("pretrain", self.model, self.input_size, self.loss.render_size)

    def sample_positions(self, num_samples: int) -> list[int]:
        from sqs.train.samples import data_subset

        return data_subset(num_samples, self.data_fraction, self.data_seed, self.load_interval)

    def name_mults(self) -> dict[str, float]:
        """{parameter name part: LR factor} for sqs.train.optim.build_optimizer: the shared anchors'."""
        return {} if self.anchor_lr_mult == 1.0 else {"anchors": self.anchor_lr_mult}

    def model_config(self) -> ModelConfig:
        return self.model

    def loss_config(self) -> LossConfig:
        return self.loss


PRESETS: dict[str, PretrainConfig] = {}  # filled below, each a complete value
PretrainConfig.presets = PRESETS
PRESETS.update({
    # The paper's schedule (docs/reference-model.md §2.11, §3.3): ResNet-101-DCN (caffe style, from FCOS3D's
    # checkpoint: its path is the user's to set, see FCOS3D_WEIGHTS), K = 25,600, 864 x 1600 rendered at 432 x 800,
    # 20 epochs at a global batch of 8, AdamW 2e-4 with the backbone at 0.1x, 500 warm-up steps, all the data.
    "paper": PretrainConfig(
        preset="paper", model=ModelConfig(**PAPER_BACKBONE), loss=LossConfig(render_size=(432, 800)),
        backbone_weights="", **FCOS3D_WEIGHTS, data_fraction=1.0, data_seed=0, load_interval=1, anchor_lr_mult=1.0,
        input_size=(864, 1600), split="train", label_fraction=1.0, label_seed=0, steps=0, epochs=20.0,
        batch_size=8, lr=2e-4, warmup_steps=500, warmup_init_lr=1e-6, min_lr_ratio=0.1, weight_decay=0.01,
        clip_grad_norm=35.0, backbone_lr_mult=0.1, checkpoint_every=2000, preview_every=1000, preview_cameras=3,
        log_every=10, seed=0, flip_prob=0.5, loader_workers=2, fail_at_step=0, skip_nonfinite=0, precision="fp32",
        autocast_scope="model", loss_scale="dynamic", schedule_by="step",
    ),
    # Minutes on 2 CPU cores: the demo model (ResNet-18, D = 64) with 2,000 Gaussians on 128 x 352 inputs
    # (the 256 x 704 shards halved), rendered at 64 x 176; 200 steps of 2 samples, one per worker. Measured
    # (bench/pretrain.py, 1 thread per worker): about 2.5 s per step on 2 workers, so about 8 minutes; the full
    # 256 x 704 input with 3,000 Gaussians took about 5 s per sample-step. The backbone starts from random
    # weights, so it trains at the full LR; the short run gets a short warm-up and a higher peak (3e-3: one
    # sample is fitted faster and closer to its surfaces than at 1e-3, tests/test_overfit.py), and the opacity
    # sparsity term clears the Gaussians no camera needs (docs/results.md, "Does pre-training learn the scene").
    "demo": PretrainConfig(
        preset="demo", model=ModelConfig(depth=18, backbone_norm="batch", frozen_stages=0, embed_dims=64,
                                         num_gaussians=2000, sh_degree=None, scale_range=(0.1, 2.0), ffn_dims=256,
                                         image_size=(128, 352)),
        loss=LossConfig(render_size=(64, 176), opacity_weight=0.05), backbone_weights="", **TORCHVISION_WEIGHTS,
        data_fraction=1.0, anchor_lr_mult=1.0,
        data_seed=0, load_interval=1, input_size=(128, 352), split="train",
        label_fraction=1.0, label_seed=0, steps=200, epochs=0.0, batch_size=2, lr=3e-3, warmup_steps=30,
        warmup_init_lr=1e-6, min_lr_ratio=0.1, weight_decay=0.01, clip_grad_norm=35.0, backbone_lr_mult=1.0,
        checkpoint_every=50, preview_every=25, preview_cameras=3, log_every=1, seed=0, flip_prob=0.5,
        loader_workers=0, fail_at_step=0, skip_nonfinite=0, precision="fp32", autocast_scope="model",
        loss_scale="dynamic", schedule_by="step",
    ),
})  # fmt: skip
