"""Occupancy fine-tuning (the paper's Tables 1 and 3, Fig. 4): the occupancy head of the fine-tuning loop.

    fit(OCCUPANCY, cfg, data, export, out, scaling_config=..., storage_path=...)   # sqs/train/loop.py

Modes (sqs/train/modes.py; the rows of the paper's Table 3): scratch (GaussianFormer alone), backbone, queries,
sqs. "Starts as in scratch" is `backbone_weights` (a torchvision / mmdetection ResNet checkpoint, e.g. the FCOS3D
R101 GaussianFormer starts from) or random init when it is empty, for every mode that does not load the
pre-trained one. A step resizes the images to `input_size`, runs the occupancy model
(sqs/model/occupancy_model.py) and its loss (sqs/train/occupancy_loss.py: CE + Lovász); each logged step also
gives the batch's IoU and mIoU of present classes. The `paper` preset is GaussianFormer's training recipe
(docs/reference-model.md §2.11): AdamW 2e-4, weight decay 0.01, backbone x 0.1, 500 warm-up steps, cosine to
0.1 x, clip 35, 20 epochs, random flip. Evaluation: sqs/infer/evaluate_occupancy.py.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch

from sqs.data.dataset import ShardDataset
from sqs.data.resize import network_inputs
from sqs.eval.occupancy_metric import OccupancyMetric
from sqs.infer.exported_queries import BACKBONE, ExportedQueries
from sqs.model.interaction_config import InteractionConfig
from sqs.model.occupancy_model import NUM_SEMANTIC_CLASSES, OccupancyConfig, OccupancyModel
from sqs.model.pretrainer import ModelConfig
from sqs.train.loop import Head, read_export_config, read_output
from sqs.train.modes import check_mode, loads_backbone, uses_queries
from sqs.train.occupancy_loss import OccupancyLossConfig, occupancy_loss
from sqs.train.recipe import Recipe, as_tuples, resolve_preset
from sqs.train.run import load_backbone
from sqs.train.samples import TrainingSamples

# The occupancy Gaussians' layout: class scores, no colour (OccupancyConfig.gaussian_net).
LAYOUT = {"has_color": False, "num_semantics": NUM_SEMANTIC_CLASSES, "sh_degree": None}


@dataclass(frozen=True)
class OccupancyFinetuneConfig(Recipe):
    """A Recipe (sqs/train/recipe.py) and the occupancy model's own fields; None = the preset's (PRESETS).

    mode: scratch | backbone | queries | sqs (sqs/train/modes.py); "" in a pipeline = the branch's variant label.
    model: the Gaussian network (a ModelConfig; a table sets some fields over the preset's); depth, embed_dims
        and fpn_strides must match the pre-training's when the backbone is loaded; its layout fields are LAYOUT.
    interaction: the query interaction (k, num_heads, dropout, layers, knn_chunk); `enabled` and the widths
        follow the mode and the export.
    loss: OccupancyLossConfig (ce_weight, lovasz_weight, class_weighted).
    input_size: (H, W) the images are resized to before the network.
    """

    preset: str = "demo"
    mode: str = ""
    model: ModelConfig | None = None
    interaction: InteractionConfig | None = None
    loss: OccupancyLossConfig | None = None
    input_size: tuple[int, int] | None = None

    def __post_init__(self):
        resolve_preset(self, PRESETS, "finetune_occupancy", nested=("model", "interaction", "loss"))
        check_mode(self.mode, "finetune_occupancy")
        wrong = [k for k, v in LAYOUT.items() if getattr(self.model, k) != v]
        if wrong:
            raise ValueError(f"finetune_occupancy.model: {wrong} are fixed by the occupancy layout ({LAYOUT})")
        self.check_recipe("finetune_occupancy")


PRESETS: dict[str, OccupancyFinetuneConfig] = {}  # filled below, each a complete value
_DEMO_NET = ModelConfig(depth=18, backbone_norm="batch", frozen_stages=0, embed_dims=64, num_gaussians=1000,
                        sh_degree=None, has_color=False, num_semantics=NUM_SEMANTIC_CLASSES, scale_range=(0.08, 1.0),
                        ffn_dims=256, image_size=(256, 704))  # fmt: skip
PRESETS.update({
    # GaussianFormer-25600's recipe (4 decoder layers, 25,600 Gaussians of 0.08-0.64 m, D = 128) on the paper's
    # image encoder (ResNet-101, FPN strides 4-32), so the paper pre-training's backbone loads as it is; batch 8
    # over the GPUs (1 per GPU in its config).
    "paper": OccupancyFinetuneConfig(
        preset="paper", split="train", label_fraction=1.0, label_seed=0, steps=0, epochs=20.0, batch_size=8,
        lr=2e-4, warmup_steps=500, warmup_init_lr=1e-6, min_lr_ratio=0.1, weight_decay=0.01, clip_grad_norm=35.0,
        backbone_lr_mult=0.1, backbone_weights="", checkpoint_every=2000, log_every=10, seed=0, flip_prob=0.5,
        loader_workers=2, fail_at_step=0, skip_nonfinite=0, model=ModelConfig(num_layers=4, **LAYOUT),
        interaction=InteractionConfig(), loss=OccupancyLossConfig(), input_size=(864, 1600),
    ),
    # Minutes on 2 CPU cores: the demo network with 1,000 Gaussians of 0.08-1.0 m on 128 x 352 inputs, 300 steps
    # of 1 sample at a higher peak LR with a short warm-up. The high LR is what a few hundred steps need: the
    # empty Gaussian starts at weight 10, so every voxel begins as "empty" and the class scores must grow by
    # several units before any voxel flips (at 1e-3, 300 steps barely start; at 5e-3 the train-set IoU passes 45%).
    "demo": OccupancyFinetuneConfig(
        preset="demo", split="train", label_fraction=1.0, label_seed=0, steps=300, epochs=0.0, batch_size=1,
        lr=5e-3, warmup_steps=30, warmup_init_lr=1e-6, min_lr_ratio=0.1, weight_decay=0.01, clip_grad_norm=35.0,
        backbone_lr_mult=1.0, backbone_weights="", checkpoint_every=100, log_every=1, seed=0, flip_prob=0.5,
        loader_workers=0, fail_at_step=0, skip_nonfinite=0, model=_DEMO_NET,
        interaction=InteractionConfig(gaussian_dims=64, param_dims=14),
        loss=OccupancyLossConfig(), input_size=(128, 352),
    ),
})  # fmt: skip


class OccupancySamples(TrainingSamples):
    """Training samples (sqs/train/samples.py) with their occupancy (X, Y, Z) uint8 labels stacked too."""

    stack = ("images", "intrinsics", "cam2lidar", "occupancy")

    def add(self, item: dict, row: dict) -> None:
        if "occupancy" not in item:
            raise KeyError(f"{self.dataset.root}: sample {item['token']} has no occupancy labels")


class Occupancy(Head):
    """The occupancy head of the training loop (sqs/train/loop.py)."""

    name = "finetune_occupancy"

    def model_config(self, cfg: OccupancyFinetuneConfig, export_meta: dict | None) -> OccupancyConfig:
        """The model's configuration; the interaction is enabled for the query modes, its widths and range from
        the export's config.json."""
        check_mode(cfg.mode, "finetune_occupancy", empty_ok=False)
        interaction = dataclasses.replace(cfg.interaction, enabled=uses_queries(cfg.mode), shared=False)
        if interaction.enabled:
            if export_meta is None:
                raise ValueError(f"finetune_occupancy mode {cfg.mode!r} reads exported queries: it needs an export "
                                 "input")  # fmt: skip
            interaction = dataclasses.replace(interaction, gaussian_dims=export_meta["feature_dims"],
                                              param_dims=export_meta["param_dims"],
                                              pc_range=tuple(export_meta["pc_range"]))  # fmt: skip
        return OccupancyConfig(net=cfg.model, interaction=interaction)

    def build(self, cfg: OccupancyFinetuneConfig, export_dir: str | Path | None) -> tuple[OccupancyModel, dict]:
        """The occupancy model of `cfg.mode`, its backbone loaded as the mode says (module docstring)."""
        model = OccupancyModel(self.model_config(cfg, read_export_config(export_dir)))
        if loads_backbone(cfg.mode):
            if export_dir is None:
                raise ValueError(f"finetune_occupancy mode {cfg.mode!r} loads the pre-trained backbone: it needs an "
                                 "export input")  # fmt: skip
            path = Path(export_dir) / BACKBONE
            model.load_backbone(torch.load(path, map_location="cpu", weights_only=True), str(path))
        elif cfg.backbone_weights:
            load_backbone(model.net.backbone, cfg.backbone_weights, "finetune_occupancy.backbone_weights")
        return model, {}

    def model_from_config(self, config: dict) -> OccupancyModel:
        return OccupancyModel(OccupancyConfig(net=ModelConfig(**as_tuples(config["net"])),
                                              interaction=InteractionConfig(**as_tuples(config["interaction"])),
                                              empty_scalar_init=config["empty_scalar_init"],
                                              pairs_per_chunk=config["pairs_per_chunk"]))  # fmt: skip

    def samples(self, cfg, dataset: ShardDataset, positions: list[int], export_dir, model) -> OccupancySamples:
        exported = ExportedQueries(export_dir) if export_dir and model.placement else None
        return OccupancySamples(dataset, positions, exported)

    def losses(self, cfg: OccupancyFinetuneConfig, model):
        def step(model, batch: dict):
            images, intrinsics = network_inputs(batch["images"], batch["intrinsics"], cfg.input_size)
            out = model(images, intrinsics, batch["cam2lidar"], batch.get("pretrained"))
            return occupancy_loss(out.logits, batch["occupancy"], cfg.loss), out

        return step

    def batch_metrics(self, output, batch: dict) -> dict:
        """The batch's geometric IoU and mIoU over its present classes (None when none is present), %."""
        metric = OccupancyMetric()
        metric.update(output.logits.detach().argmax(-1), batch["occupancy"])
        scores = metric.compute()
        present = scores["miou_present"]
        return {"batch_iou": scores["iou"], "batch_miou_present": None if present != present else present}


OCCUPANCY = Occupancy()


def read_finetuned(folder: str | Path) -> tuple[OccupancyModel, OccupancyFinetuneConfig]:
    """A finetune_occupancy output folder -> (the model with its weights, in eval mode; its configuration)."""
    model, config = read_output(OCCUPANCY, folder)
    return model, OccupancyFinetuneConfig(**config["finetune"])
