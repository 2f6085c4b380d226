"""Detection fine-tuning (SparseBEV-style, sqs/model/detector.py): the detection head of the training loop (its
configuration and presets: sqs/train/finetune_detection_config.py).

    fit(DETECTION, cfg, data, export, out, scaling_config=..., storage_path=...)   # sqs/train/loop.py

Modes (sqs/train/modes.py; the paper's Table 2 rows, and the ablation's): scratch (the detector alone, its
backbone from `backbone_weights`, e.g. SparseBEV's nuImages R50, or random), backbone (+ the pre-trained backbone,
and FPN where its width matches, from the export's `backbone.pt`), queries (+ the query interaction with the
exported Gaussian queries), sqs (both: the paper's "SparseBEV + SQS").
Label fractions: `label_fraction` keeps that share of the training samples, chosen by `label_seed` exactly as the
occupancy fine-tuning chooses them (sqs.train.labels: nested across fractions); the chosen tokens are written to
labelled_samples.json.

The loop is sqs/train/loop.py's; a step here is forward (with query denoising) and the Hungarian-matched
focal + L1 loss on every decoder step (sqs/train/detection_loss.py). The `paper` preset is SparseBEV's schedule
and multipliers: peak 2e-4, backbone x 0.1, the sampling offsets x 0.1 (`offset_lr_mult`), weight decay 0.01,
500 warm-up steps from 1/3 of the peak, cosine to 1e-3 of the peak, clip 35.

Inference: sqs/infer/predict_detection.py. Ground truth for training follows SparseBEV's filters (`make_targets`:
detection classes, >= 1 LiDAR point, centre inside the BEV range). A flipped sample (the dataset's consistent
mirror) reads the export's flipped view, what the frozen model infers from the mirrored images
(sqs/infer/export.py; an export without it mirrors the plain view's geometry and keeps its features).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from sqs.config import as_tuples
from sqs.data.dataset import ShardDataset
from sqs.model.backbone_weights import load_initial_weights
from sqs.model.detector import SparseBEVDetector
from sqs.model.detector_config import DetectorConfig
from sqs.model.exported_queries import BACKBONE, ExportedQueries
from sqs.model.interaction_config import InteractionConfig
from sqs.train.detection_augment import augment, require_cover
from sqs.train.detection_loss import DetectionLoss, make_targets
from sqs.train.finetune_detection_config import DetectionAugmentConfig, DetectionFinetuneConfig
from sqs.train.loop import Head, read_export_config, read_output
from sqs.train.photometric import distort_cameras
from sqs.train.photometric_config import PhotometricConfig
from sqs.train.samples import TrainingSamples

DENOISING_TERMS = ("loss_cls_dn", "loss_bbox_dn")  # undefined for a batch without denoising queries
AUGMENT_STREAM = 1  # the augmentation's random stream, apart from the dataset's flip draw (seed, epoch, index)


# -- data ------------------------------------------------------------------------------------------------------


class DetectionSamples(TrainingSamples):
    """Training samples (sqs/train/samples.py) with their training targets (`make_targets`, in the detector's
    `pc_range`) kept as lists, with the frames needed for global-frame results. With `augment` enabled, each
    item gets SparseBEV's image and BEV augmentations (sqs/train/detection_augment.py), drawn from (the dataset's
    seed, epoch, position) when `training` (from shards that cover the augmentation, `detection_augment.cover_hw`),
    the deterministic test-time resize and crop otherwise; with
    `photometric` enabled and `training`, every image's colours distorted (its own draw; float images in [0, 1]
    scale, not clipped)."""

    keep = ("targets", "lidar2ego", "ego2global")

    def __init__(self, dataset: ShardDataset, positions: list[int], pc_range, exported=None,
                 augment: DetectionAugmentConfig | None = None, training: bool = True,
                 photometric: PhotometricConfig | None = None):  # fmt: skip
        super().__init__(dataset, positions, exported)
        self.pc_range = tuple(pc_range)
        self.augment, self.training, self.photometric = augment, training, photometric
        if dataset.past_frames > 0:
            self.stack = TrainingSamples.stack + ("time_diff",)

    def add(self, item: dict, row: dict) -> None:
        points = torch.as_tensor(row["box_num_lidar_pts"], dtype=torch.long)
        item["targets"] = make_targets(item["boxes"], self.pc_range, points)

    def __getitem__(self, i: int) -> dict:
        item = with_past_frames(super().__getitem__(i))
        d, position = self.dataset, self.positions[i]
        if self.augment is not None and self.augment.enabled:
            rng = np.random.default_rng([d.seed, d.epoch, position, AUGMENT_STREAM]) if self.training else None
            if self.training:  # a crop must not reach source pixels the shard lacks
                require_cover(tuple(item["images"].shape[1:3]), self.augment, f"{d.root}: sample {item['token']}")
            item = augment(item, self.augment, rng)
        if self.training and self.photometric is not None and self.photometric.enabled:
            item["images"] = distort_cameras(item["images"], self.photometric, d.seed, d.epoch, position)
        return item


def with_past_frames(item: dict) -> dict:
    """An item with past frames (ShardDataset `past_frames` > 0) as the detector reads T = 1 + P frames: images
    (T N, H, W, 3), intrinsics (T N, 3, 3), cam2lidar (T N, 4, 4) frame-major from the keyframe back, and
    time_diff (T,) float32 seconds (0 for the keyframe). An item without them is returned as it is."""
    if "past_images" not in item:
        return item
    out = dict(item)
    for name in ("images", "intrinsics", "cam2lidar"):
        out[name] = torch.cat([item[name][None], item["past_" + name].to(item[name].dtype)]).flatten(0, 1)
    out["time_diff"] = torch.cat([torch.zeros(1), item["past_age"].float()])
    for name in [k for k in out if k.startswith("past_")]:
        del out[name]
    return out


class Detection(Head):
    """The detection head of the training loop (sqs/train/loop.py)."""

    name = "finetune_detection"

    def model_config(self, cfg: DetectionFinetuneConfig, export_meta: dict | None) -> DetectorConfig:
        """The detector's configuration; with the interaction, its Gaussian widths and range from the export."""
        interaction = dataclasses.replace(cfg.model.interaction, enabled=cfg.interacts)
        if cfg.interacts:
            if export_meta is None:
                raise ValueError(f"finetune_detection mode {cfg.mode!r} needs the export stage's output")
            interaction = dataclasses.replace(interaction, gaussian_dims=int(export_meta["feature_dims"]),
                                              param_dims=int(export_meta["param_dims"]),
                                              pc_range=tuple(export_meta["pc_range"]))  # fmt: skip
        return dataclasses.replace(cfg.model, interaction=interaction)

    def build(self, cfg: DetectionFinetuneConfig, export_dir: str | Path | None) -> tuple[SparseBEVDetector, dict]:
        """The detector of `cfg`: `backbone_weights` first, then for the backbone variants the export's backbone
        (and its FPN where the widths agree: SparseBEV's D = 256 against a pre-training D of 128 leaves the FPN
        freshly initialised). Returns (model, what was loaded)."""
        if (cfg.interacts or cfg.loads_backbone) and export_dir is None:
            raise ValueError(f"finetune_detection mode {cfg.mode!r} needs the export stage's output")
        model = SparseBEVDetector(self.model_config(cfg, read_export_config(export_dir) if cfg.interacts else None))
        loaded = {"backbone_weights": cfg.initial_weights(), "export_backbone": False, "export_fpn": False}
        if cfg.initial_weights():
            load_initial_weights(model.backbone, cfg, "finetune_detection")
        if cfg.loads_backbone:
            path = Path(export_dir) / BACKBONE
            state = torch.load(path, map_location="cpu", weights_only=True)
            loaded.update(export_backbone=True, export_fpn=model.load_encoder(state, str(path), fpn_if_fits=True))
        return model, loaded

    def model_from_config(self, config: dict) -> SparseBEVDetector:
        fields = as_tuples(config)
        return SparseBEVDetector(DetectorConfig(**dict(fields, interaction=InteractionConfig(**fields["interaction"]))))

    def samples(self, cfg, dataset: ShardDataset, positions: list[int], export_dir, model) -> DetectionSamples:
        queries = ExportedQueries(export_dir) if cfg.interacts else None
        return DetectionSamples(dataset, positions, model.cfg.pc_range, queries, cfg.augment,
                                photometric=cfg.photometric)

    def dataset_options(self, cfg: DetectionFinetuneConfig) -> dict:
        return {"past_frames": cfg.model.num_frames - 1}

    def name_mults(self, cfg: DetectionFinetuneConfig) -> dict:
        return {"sampling_offset": cfg.offset_lr_mult}

    def to_device(self, batch: dict, device) -> dict:
        out = dict(batch)
        for k in ("images", "intrinsics", "cam2lidar", "time_diff"):
            if k in batch:
                out[k] = batch[k].to(device, non_blocking=True)
        out["targets"] = [{k: v.to(device, non_blocking=True) for k, v in t.items()} for t in batch["targets"]]
        if "pretrained" in batch:
            out["pretrained"] = batch["pretrained"].to(device, non_blocking=True)
        return out

    def losses(self, cfg: DetectionFinetuneConfig, model: SparseBEVDetector):
        criterion = DetectionLoss(model.cfg.num_classes).to(next(model.parameters()).device)

        def step(model, batch: dict):
            out = model(batch["images"], batch["intrinsics"], batch["cam2lidar"], batch["targets"],
                        batch.get("pretrained"), batch.get("time_diff"))  # fmt: skip
            terms = criterion(out, batch["targets"])
            if out.denoising is None:
                terms.update({k: None for k in DENOISING_TERMS})
            return terms, out

        return step


DETECTION = Detection()


def load_trained(folder: str | Path, map_location="cpu") -> tuple[SparseBEVDetector, dict]:
    """A fitted detector from a finetune_detection output folder (model.pt + config.json), in eval mode; and
    its config.json."""
    return read_output(DETECTION, folder, map_location)
