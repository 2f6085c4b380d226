"""Occupancy evaluation: a fine-tuned occupancy model over a split, accumulated into IoU / mIoU.

    metric = evaluate(finetune_dir, data_root, export_root, split="val")   # sqs.eval.occupancy_metric.OccupancyMetric
    metric.compute()                                                        # {"iou", "miou", "per_class", ...}

The model reads the samples as in training (sqs/train/finetune_occupancy.py: the training input size, its
exported queries when it uses the interaction), unflipped, one at a time, in eval mode.
"""

from __future__ import annotations

from pathlib import Path

import torch

from sqs.data.dataset import ShardDataset
from sqs.data.resize import network_inputs
from sqs.eval.occupancy_metric import OccupancyMetric
from sqs.model.exported_queries import ExportedQueries
from sqs.train.finetune_occupancy import OCCUPANCY, OccupancySamples, read_finetuned


@torch.no_grad()
def evaluate(finetune_dir: str | Path, data_root: str | Path, export_root: str | Path | None = None,
             split: str | None = "val", device: str | torch.device | None = None,
             max_samples: int = 0) -> OccupancyMetric:  # fmt: skip
    """Run a fine-tuned model over `split` (no flip, the training input size) and accumulate the metric.
    `max_samples` > 0 evaluates only the first ones (a quick look)."""
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model, cfg = read_finetuned(finetune_dir)
    model.to(device).eval()
    uses_queries = bool(model.placement)
    if uses_queries and export_root is None:
        raise ValueError(f"{finetune_dir}: the model uses the query interaction; evaluation needs the export input")
    dataset = ShardDataset(data_root, split=split or None)
    positions = list(range(len(dataset)))[: max_samples or None]
    samples = OccupancySamples(dataset, positions, ExportedQueries(export_root) if uses_queries else None)
    metric = OccupancyMetric()
    for i in range(len(samples)):
        batch = OCCUPANCY.to_device(samples.collate([samples[i]]), device)
        images, intrinsics = network_inputs(batch["images"], batch["intrinsics"], cfg.input_size)
        out = model(images, intrinsics, batch["cam2lidar"], batch.get("pretrained"))
        metric.update(out.logits.argmax(-1), batch["occupancy"])
    return metric
