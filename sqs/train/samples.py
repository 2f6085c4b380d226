"""The samples a training head (or its evaluation) reads: a subset of a ShardDataset, with each sample's
exported Gaussian queries when the model reads them, and the collate that stacks a batch.

    samples = TrainingSamples(dataset, positions, exported)    # exported: sqs.model.exported_queries or None
    samples.set_epoch(e); item = samples[i]; batch = samples.collate([item, ...])
    positions = data_subset(len(dataset), fraction, seed, interval)    # which samples a run reads

A head subclasses it for what its task adds: the keys stacked into (B, ...) tensors (`stack`), those cast to
float32 (`as_float`), those kept as lists (`keep`), and `add(item, row)` for per-sample targets.
"""

from __future__ import annotations

import torch
from torch.utils.data import Dataset

from sqs.data.dataset import ShardDataset
from sqs.train.labels import label_subset


class TrainingSamples(Dataset):
    """Items: the ShardDataset item of each position (its flip following the epoch), plus "pretrained" (the
    export's kept Gaussians of the same view, numpy) when `exported` is given. Batches: `stack` keys as
    (B, ...) tensors, `keep` keys as lists, "tokens", and "pretrained" as one PretrainedQueries padded to the
    batch's largest count."""

    stack: tuple[str, ...] = ("images", "intrinsics", "cam2lidar")
    as_float: tuple[str, ...] = ("intrinsics", "cam2lidar")
    keep: tuple[str, ...] = ()

    def __init__(self, dataset: ShardDataset, positions: list[int], exported=None):
        self.dataset, self.positions, self.exported = dataset, list(positions), exported

    def __len__(self) -> int:
        return len(self.positions)

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def __getitem__(self, i: int) -> dict:
        position = self.positions[i]
        item, row = self.dataset[position], self.dataset.rows[position]
        self.add(item, row)
        if self.exported is not None:
            item["pretrained"] = self.exported.sample(row["shard"], row["row"], bool(item["flipped"]), item["token"])
        return item

    def add(self, item: dict, row: dict) -> None:
        """What a head adds to (or checks in) one item; `row` is its samples.parquet row."""

    def collate(self, items: list[dict]) -> dict:
        batch = {k: torch.stack([it[k] for it in items]) for k in self.stack}
        for k in self.as_float:
            batch[k] = batch[k].float()
        for k in self.keep:
            batch[k] = [it[k] for it in items]
        batch["tokens"] = [it["token"] for it in items]
        if self.exported is not None:
            batch["pretrained"] = self.exported.batch([it["pretrained"] for it in items])
        return batch


def data_subset(num_samples: int, fraction: float, seed: int, interval: int = 1) -> list[int]:
    """The positions (sorted) a run trains on: every `interval`-th sample in samples.parquet order (the SQS fork's
    `load_interval`: `data_infos[::interval]`), then the first ceil(fraction x n) of one permutation seeded by
    `seed` (sqs.train.labels.label_subset). Nested both ways: for one seed the 25 % subset lies inside the 50 %
    one, and interval 4's samples lie inside interval 2's. With interval 1 it is exactly the label subset of the
    same fraction and seed, so a pre-training on `data_fraction = f` and a fine-tuning on `label_fraction = f`
    with the same seed see the same samples."""
    if interval < 1:
        raise ValueError(f"load_interval: expected 1 or more, got {interval}")
    strided = list(range(0, num_samples, interval))
    return [strided[i] for i in label_subset(len(strided), fraction, seed)]
