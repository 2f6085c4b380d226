"""Occupancy fine-tuning (the paper's Tables 1 and 3, Fig. 4): the occupancy head of the training loop (its
configuration and presets: sqs/train/finetune_occupancy_config.py).

    fit(OCCUPANCY, cfg, data, export, out, scaling_config=..., storage_path=...)   # sqs/train/loop.py

Modes (sqs/train/modes.py; the rows of the paper's Table 3): scratch (GaussianFormer alone), backbone, queries,
sqs. "Starts as in scratch" is `backbone_weights` (a checkpoint declared by format, style and DCN layout, e.g. the
FCOS3D R101-DCN GaussianFormer starts from; sqs/model/backbone_weights.py) or random init ("random", or "" outside
the paper presets), for every mode that does not load the pre-trained one. A step resizes the images to
`input_size`, runs the occupancy model
(sqs/model/occupancy_model.py) and its loss (sqs/train/occupancy_loss.py: CE + Lovász, on the last decoder layer
or, with `loss.all_layers`, the mean over every layer's); each logged step also gives the batch's IoU and mIoU of
present classes (the last layer's). The `paper` preset is GaussianFormer's training recipe
(docs/reference-model.md §2.11): AdamW 2e-4, weight decay 0.01, backbone x 0.1, 500 warm-up steps, cosine to
0.1 x, clip 35, 20 epochs, random flip, GaussianFormer's per-camera photometric distortion
(sqs/train/photometric.py; docs/reference-model.md §2.12 says which flip and why).
Evaluation: sqs/infer/evaluate_occupancy.py.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from sqs.config import as_tuples
from sqs.data.dataset import ShardDataset
from sqs.data.resize import network_inputs
from sqs.eval.occupancy_metric import OccupancyMetric
from sqs.model.backbone_weights import load_initial_weights
from sqs.model.exported_queries import BACKBONE, ExportedQueries
from sqs.model.interaction_config import InteractionConfig
from sqs.model.occupancy_model import OccupancyConfig, OccupancyModel
from sqs.model.pretrainer_config import ModelConfig
from sqs.train.finetune_occupancy_config import OccupancyFinetuneConfig
from sqs.train.loop import Head, read_export_config, read_output
from sqs.train.modes import check_mode, loads_backbone, uses_queries
from sqs.train.occupancy_loss import occupancy_loss, occupancy_loss_over_layers
from sqs.train.photometric import distort_cameras
from sqs.train.photometric_config import PhotometricConfig
from sqs.train.samples import TrainingSamples


class OccupancySamples(TrainingSamples):
    """Training samples (sqs/train/samples.py) with their occupancy (X, Y, Z) uint8 labels stacked too, and, when
    `photometric` is enabled, each camera's colours distorted (sqs/train/photometric.py; the images become float
    in [0, 1] scale, unclipped), drawn from (seed, epoch, position, camera)."""

    stack = ("images", "intrinsics", "cam2lidar", "occupancy")

    def __init__(self, dataset, positions, exported=None, photometric: PhotometricConfig | None = None,
                 seed: int = 0):  # fmt: skip
        super().__init__(dataset, positions, exported)
        self.photometric, self.seed, self.epoch = photometric, seed, 0

    def set_epoch(self, epoch: int) -> None:
        super().set_epoch(epoch)
        self.epoch = epoch

    def __getitem__(self, i: int) -> dict:
        item = super().__getitem__(i)
        if self.photometric is not None and self.photometric.enabled:
            item["images"] = distort_cameras(item["images"], self.photometric, self.seed, self.epoch,
                                             self.positions[i])  # fmt: skip
        return item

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
        return OccupancyConfig(net=cfg.model, interaction=interaction, empty_gaussian=cfg.empty_gaussian)

    def build(self, cfg: OccupancyFinetuneConfig, export_dir: str | Path | None) -> tuple[OccupancyModel, dict]:
        """The occupancy model of `cfg.mode`, its backbone loaded as the mode says (module docstring)."""
        model = OccupancyModel(self.model_config(cfg, read_export_config(export_dir)))
        if loads_backbone(cfg.mode):
            if export_dir is None:
                raise ValueError(f"finetune_occupancy mode {cfg.mode!r} loads the pre-trained backbone: it needs an "
                                 "export input")  # fmt: skip
            path = Path(export_dir) / BACKBONE
            model.load_backbone(torch.load(path, map_location="cpu", weights_only=True), str(path))
        else:
            load_initial_weights(model.net.backbone, cfg, "finetune_occupancy")
        return model, {}

    def model_from_config(self, config: dict) -> OccupancyModel:
        return OccupancyModel(OccupancyConfig(net=ModelConfig(**as_tuples(config["net"])),
                                              interaction=InteractionConfig(**as_tuples(config["interaction"])),
                                              empty_scalar_init=config["empty_scalar_init"],
                                              pairs_per_chunk=config["pairs_per_chunk"],
                                              # configurations written before the field had the empty Gaussian
                                              empty_gaussian=config.get("empty_gaussian", True)))  # fmt: skip

    def samples(self, cfg, dataset: ShardDataset, positions: list[int], export_dir, model) -> OccupancySamples:
        exported = ExportedQueries(export_dir) if export_dir and model.placement else None
        return OccupancySamples(dataset, positions, exported, cfg.photometric, cfg.seed)

    def losses(self, cfg: OccupancyFinetuneConfig, model):
        def step(model, batch: dict):
            images, intrinsics = network_inputs(batch["images"], batch["intrinsics"], cfg.input_size)
            out = model(images, intrinsics, batch["cam2lidar"], batch.get("pretrained"), all_layers=cfg.loss.all_layers)
            if cfg.loss.all_layers:
                return occupancy_loss_over_layers(out.layer_logits, batch["occupancy"], cfg.loss), out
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
