"""A torch Dataset over ingested shards: random access, safe in DataLoader workers, with a consistent flip.

A horizontally flipped sample is the mirrored world (y -> -y in the LiDAR frame) seen by mirrored cameras:
images and depth maps are flipped left-right, `cam2lidar' = diag(1,-1,1,1) @ cam2lidar @ diag(-1,1,1,1)`,
`cx' = W - cx`; boxes and occupancy are mirrored the same way. Every rotation stays proper and fx positive, so
projecting a flipped world through flipped cameras gives exactly the flipped depth map.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
import zarr

from sqs.data.sample import DETECTION_CLASSES

_MIRROR_WORLD = np.diag([1.0, -1.0, 1.0, 1.0])
_MIRROR_CAMERA = np.diag([-1.0, 1.0, 1.0, 1.0])


class ShardDataset(torch.utils.data.Dataset):
    """Samples of an ingest output folder (`samples.parquet` + `shards/`), optionally one split.

    Each item is a dict of tensors (N cameras, H x W images):
      images (N,H,W,3) uint8 RGB; depth (N,H,W) float32 metres, 0 = no return; intrinsics (N,3,3);
      cam2lidar (N,4,4); lidar2ego, ego2global (4,4); occupancy (X,Y,Z) uint8 when the shards have it;
      boxes: centers (K,3), sizes (K,3) w/l/h, yaws (K,), velocities (K,2), labels (K,) int64 index into
      DETECTION_CLASSES (-1 for none); token (str); flipped (bool).
    `flip_prob` flips a sample with that probability, decided by (seed, epoch, index) so runs are reproducible
    whatever the worker count; call `set_epoch` each epoch.
    """

    def __init__(self, root: str | Path, split: str | None = None, flip_prob: float = 0.0, seed: int = 0):
        self.root = Path(root)
        table = pq.read_table(self.root / "samples.parquet")
        if split is not None:
            table = table.filter(pc.equal(table["split"], split))
        self.rows = table.to_pylist()
        if split is not None and not self.rows:
            splits = sorted(set(pq.read_table(self.root / "samples.parquet", columns=["split"])["split"].to_pylist()))
            raise ValueError(f"{self.root}/samples.parquet: no samples in split {split!r} (splits: {splits})")
        self.flip_prob, self.seed, self.epoch = flip_prob, seed, 0
        self._groups: dict[str, zarr.Group] = {}
        self._pid = None

    def __len__(self) -> int:
        return len(self.rows)

    @staticmethod
    def cameras_of(root: str | Path, shard: str) -> list[str]:
        """The camera channels of a shard, in array order."""
        return list(zarr.open_group(str(Path(root) / "shards" / shard), mode="r").attrs["cameras"])

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _group(self, shard: str) -> zarr.Group:
        if self._pid != os.getpid():  # opened stores must not cross a fork into DataLoader workers
            self._groups, self._pid = {}, os.getpid()
        if shard not in self._groups:
            self._groups[shard] = zarr.open_group(str(self.root / "shards" / shard), mode="r")
        return self._groups[shard]

    def __getitem__(self, index: int) -> dict:
        row = self.rows[index]
        g = self._group(row["shard"])
        i = row["row"]
        item = {
            "token": row["token"],
            "images": g["images"][i],
            "depth": g["depth"][i].astype(np.float32),
            "intrinsics": g["intrinsics"][i],
            "cam2lidar": g["cam2lidar"][i],
            "lidar2ego": g["lidar2ego"][i],
            "ego2global": g["ego2global"][i],
            "boxes": _boxes(row),
        }
        if "occupancy" in g:
            item["occupancy"] = g["occupancy"][i]
        flipped = self.flip_prob > 0 and self._flip_draw(index) < self.flip_prob
        if flipped:
            item = flip_sample(item)
        item["flipped"] = flipped
        return _to_torch(item)

    def _flip_draw(self, index: int) -> float:
        return np.random.default_rng([self.seed, self.epoch, index]).random()


def _boxes(row: dict) -> dict:
    labels = [DETECTION_CLASSES.index(n) if n in DETECTION_CLASSES else -1 for n in row["box_label"]]
    return {
        "centers": np.asarray(row["box_center"], dtype=np.float64).reshape(-1, 3),
        "sizes": np.asarray(row["box_size"], dtype=np.float64).reshape(-1, 3),
        "yaws": np.asarray(row["box_yaw"], dtype=np.float64),
        "velocities": np.asarray(row["box_velocity"], dtype=np.float64).reshape(-1, 2),
        "labels": np.asarray(labels, dtype=np.int64),
    }


def flip_sample(item: dict) -> dict:
    """The mirrored sample (numpy arrays as `ShardDataset` reads them); see the module docstring."""
    out = dict(item)
    width = item["images"].shape[-2]
    out["images"] = np.ascontiguousarray(item["images"][..., ::-1, :])
    out["depth"] = np.ascontiguousarray(item["depth"][..., ::-1])
    K = item["intrinsics"].copy()
    K[..., 0, 2] = width - K[..., 0, 2]
    out["intrinsics"] = K
    out["cam2lidar"] = _MIRROR_WORLD @ item["cam2lidar"] @ _MIRROR_CAMERA
    if "occupancy" in item:
        out["occupancy"] = np.ascontiguousarray(item["occupancy"][:, ::-1])  # y index i <-> 199 - i
    out["boxes"] = flip_boxes(item["boxes"])
    return out


def flip_boxes(boxes: dict) -> dict:
    """Mirror boxes (NumPy arrays or torch tensors) across the LiDAR frame's xz plane: y, yaw and vy change
    sign."""
    out = dict(boxes)
    out["centers"] = _negate_y(boxes["centers"])
    out["yaws"] = -boxes["yaws"]
    out["velocities"] = _negate_y(boxes["velocities"])
    return out


def _negate_y(values):
    """A copy of (..., D) values with column 1 negated."""
    out = values.clone() if torch.is_tensor(values) else np.array(values, copy=True)
    out[..., 1] = -out[..., 1]
    return out


def _to_torch(item):
    if isinstance(item, dict):
        return {k: _to_torch(v) for k, v in item.items()}
    if isinstance(item, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(item))
    return item
