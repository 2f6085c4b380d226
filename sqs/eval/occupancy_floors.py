"""Occupancy floors: what a predictor that never looks at the cameras scores, the bar a trained model must clear.

    counts = LabelCounts()
    for grid in train_grids: counts.add(grid)               # (X, Y, Z) uint8 labels, one training sample each
    floors(counts, val_grids)                               # {"frequency_prior": {...}, "ground_only": {...}}

Each floor is one fixed grid, predicted for every evaluated sample and scored with the project's own metric
(sqs.eval.occupancy_metric: geometric IoU, mIoU over the 16 classes, mIoU over the classes present, in percent):

- frequency prior: per voxel, what the training grids hold there most often. A voxel is occupied when at least
  half of the training grids that label it (label not noise) hold a class there; its class is the class they
  hold most often (ties: the lowest label). A model that scores no better has learnt where things usually are,
  not what the cameras show.
- ground only: per column (i, j), the ground voxel the training grids hold most often: of that column's voxels
  labelled with a ground class (driveable_surface, other_flat, sidewalk, terrain) in any training grid, the
  (height k, class) pair counted most often (ties: the lowest k, then the lowest label); every other voxel
  empty, and a column where no training grid has ground stays empty. Where the ground lies at one height, as
  under a level LiDAR, this is a full ground layer with the usual ground class of each column.

Labels are the shards' SurroundOcc labels (sqs.data.surroundocc): 0 empty, 1..16 classes, 255 noise. Noise in a
training grid says nothing about a voxel and is not counted; noise in an evaluated grid is ignored by the metric.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from sqs.data.surroundocc import CLASSES, NOISE
from sqs.eval.occupancy_metric import OccupancyMetric

LABELS = 17  # 0 empty, 1..16 classes
GROUND = tuple(CLASSES.index(name) for name in ("driveable_surface", "other_flat", "sidewalk", "terrain"))


class LabelCounts:
    """How often each label occurs at each voxel over a set of grids: (X, Y, Z, 17) int32, noise not counted.

    The shape is the first grid's; 200 x 200 x 16 grids take 44 MB of counts, whatever the number of grids.
    """

    def __init__(self):
        self.counts: np.ndarray | None = None
        self.grids = 0

    def add(self, labels, name: str = "") -> None:
        """Count one grid: (X, Y, Z) integer labels (0..16 or 255). `name` (a sample token) names it in errors."""
        labels = np.asarray(labels)
        what = f"occupancy of {name}" if name else "occupancy grid"
        if labels.ndim != 3 or not np.issubdtype(labels.dtype, np.integer):
            raise ValueError(f"{what}: expected an (X, Y, Z) integer array, got {labels.shape} {labels.dtype}")
        if self.counts is None:
            self.counts = np.zeros(labels.shape + (LABELS,), dtype=np.int32)
        if labels.shape != self.counts.shape[:3]:
            raise ValueError(f"{what}: shape {labels.shape}, the grids counted so far are {self.counts.shape[:3]}")
        bad = ((labels >= LABELS) & (labels != NOISE)) | (labels < 0)
        if bad.any():
            voxel = tuple(int(v) for v in np.argwhere(bad)[0])
            raise ValueError(f"{what}: label {int(labels[voxel])} at voxel {voxel}, expected 0..16 or {NOISE} (noise)")
        for label in np.unique(labels):
            if label != NOISE:
                self.counts[..., label] += labels == label
        self.grids += 1

    def _counted(self) -> np.ndarray:
        if self.counts is None:
            raise ValueError("no training grid counted: a floor needs at least one labelled training sample")
        return self.counts

    def frequency_prior(self) -> np.ndarray:
        """(X, Y, Z) uint8: per voxel the label the counted grids hold most often (module docstring)."""
        counts = self._counted()
        known = counts.sum(axis=-1)
        occupied = known - counts[..., 0]
        label = 1 + np.argmax(counts[..., 1:], axis=-1)
        return np.where((known > 0) & (2 * occupied >= known), label, 0).astype(np.uint8)

    def ground_only(self) -> np.ndarray:
        """(X, Y, Z) uint8: per column the most frequent ground voxel and class, all else empty (module docstring)."""
        counts = self._counted()
        x, y, z = counts.shape[:3]
        ground = counts[..., list(GROUND)].reshape(x, y, z * len(GROUND))  # per column: (k, class) pairs, k-major
        best = np.argmax(ground, axis=-1)
        has = np.take_along_axis(ground, best[..., None], axis=-1)[..., 0] > 0
        i, j = np.nonzero(has)
        k, c = np.divmod(best[i, j], len(GROUND))
        prediction = np.zeros((x, y, z), dtype=np.uint8)
        prediction[i, j, k] = np.asarray(GROUND, dtype=np.uint8)[c]
        return prediction


def _scores(metric: OccupancyMetric) -> dict:
    result = metric.compute()
    return {"iou": result["iou"], "miou": result["miou"], "miou_present": result["miou_present"]}


def floors(counts: LabelCounts, targets: Iterable) -> dict:
    """{"frequency_prior": scores, "ground_only": scores, "train_samples", "samples"} of the counted training
    grids on the target grids (X, Y, Z): scores are {"iou", "miou", "miou_present"} in percent (miou_present NaN
    when no target has a class), accumulated over the targets as a model's evaluation is; the two counts say how
    many grids went into the counts and into the scores. The targets are read once, one at a time."""
    predictions = {"frequency_prior": counts.frequency_prior(), "ground_only": counts.ground_only()}
    metrics = {name: OccupancyMetric() for name in predictions}
    for target in targets:
        for name, prediction in predictions.items():
            metrics[name].update(prediction, target)
    samples = metrics["frequency_prior"].samples
    if samples == 0:
        raise ValueError("no grid to evaluate: a floor needs at least one evaluated sample")
    return {**{name: _scores(metric) for name, metric in metrics.items()}, "train_samples": counts.grids,
            "samples": samples}


def read_grids(data_root: str | Path, tokens: list[str] | None = None, split: str | None = None,
               max_samples: int = 0):
    """Yield (token, (X, Y, Z) uint8 occupancy, 200 x 200 x 16 from ingest) of an ingest output's samples, read
    from their shards alone (not the images).

    `tokens` picks samples by token, in that order (each must exist); otherwise `split` picks a samples.parquet
    split ("" or None: every sample) in the table's order, its first `max_samples` when that is > 0 (the order
    and the cut of sqs.data.dataset.ShardDataset and sqs.infer.evaluate_occupancy).
    """
    import pyarrow.parquet as pq
    import zarr

    root = Path(data_root)
    rows = pq.read_table(root / "samples.parquet", columns=["token", "split", "shard", "row"]).to_pylist()
    if tokens is not None:
        by_token = {r["token"]: r for r in rows}
        missing = [t for t in tokens if t not in by_token]
        if missing:
            raise KeyError(f"{root}/samples.parquet: no sample {missing[0]!r} ({len(missing)} of the "
                           f"{len(tokens)} tokens asked for are missing)")
        rows = [by_token[t] for t in tokens]
    elif split:
        rows = [r for r in rows if r["split"] == split]
        if not rows:
            raise ValueError(f"{root}/samples.parquet: no samples in split {split!r}")
    if tokens is None and max_samples > 0:
        rows = rows[:max_samples]
    groups = {}
    for row in rows:
        shard = row["shard"]
        if shard not in groups:
            groups[shard] = zarr.open_group(str(root / "shards" / shard), mode="r")
        if "occupancy" not in groups[shard]:
            raise ValueError(f"{root}/shards/{shard}: no occupancy array (sample {row['token']}); the floors need "
                             f"occupancy labels")
        yield row["token"], np.asarray(groups[shard]["occupancy"][row["row"]])


def dataset_floors(data_root: str | Path, train_tokens: list[str], split: str | None, max_samples: int = 0) -> dict:
    """`floors` of an ingest output: counted over the samples `train_tokens`, scored on `split` (its first
    `max_samples` when > 0), as `read_grids` picks them."""
    counts = LabelCounts()
    for token, grid in read_grids(data_root, tokens=train_tokens):
        counts.add(grid, token)
    return floors(counts, (grid for _, grid in read_grids(data_root, split=split, max_samples=max_samples)))
