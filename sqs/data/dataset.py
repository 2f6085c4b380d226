"""A torch Dataset over ingested shards: random access, safe in DataLoader workers, with a consistent flip.

A horizontally flipped sample is the mirrored world (y -> -y in the LiDAR frame) seen by mirrored cameras:
images and depth maps are flipped left-right, `cam2lidar' = diag(1,-1,1,1) @ cam2lidar @ diag(-1,1,1,1)`,
`cx' = W - cx`; boxes and occupancy are mirrored the same way. Every rotation stays proper and fx positive, so
projecting a flipped world through flipped cameras gives exactly the flipped depth map.

Past frames. With `past_frames` K > 0 (an ingest with sweeps: the images are in per-scene frame stores,
sqs/data/frame_store.py), an item also holds K past camera frames per camera, chosen by SparseBEV's rule
(sqs/data/past_frames.py: training draws one interval in [4, 8] camera frames, test takes 6, a scene's start
repeats the earliest frame), each with its cam2lidar and lidar2img relative to the keyframe's LiDAR frame, the
ego motion between the frames composed in.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
import zarr

from sqs.data import past_frames as past
from sqs.data.frame_store import FRAMES_DIR, FrameStore
from sqs.data.sample import DETECTION_CLASSES
from sqs.data.shard import read_images

_MIRROR_WORLD = np.diag([1.0, -1.0, 1.0, 1.0])
_MIRROR_CAMERA = np.diag([-1.0, 1.0, 1.0, 1.0])


class ShardDataset(torch.utils.data.Dataset):
    """Samples of an ingest output folder (`samples.parquet` + `shards/`), optionally one split.

    Each item is a dict of tensors (N cameras, H x W images):
      images (N,H,W,3) uint8 RGB; depth (N,H,W) float32 metres, 0 = no return; intrinsics (N,3,3);
      cam2lidar (N,4,4); lidar2ego, ego2global (4,4); occupancy (X,Y,Z) uint8 when the shards have it;
      boxes: centers (K,3), sizes (K,3) w/l/h, yaws (K,), velocities (K,2), labels (K,) int64 index into
      DETECTION_CLASSES (-1 for none); token (str); flipped (bool); lidar2img (N,4,4) pixels of the image.
    With `past_frames` P > 0 (see the module): past_images (P,N,H,W,3) uint8, past_cam2lidar (P,N,4,4),
      past_intrinsics (P,N,3,3), past_lidar2img (P,N,4,4), past_timestamps (P,N) int64 microseconds, and
      past_back (P,) int64, how many camera frames back each is (0: the keyframe itself, at a scene's start),
      past_age (P,) float64 seconds, the keyframe's camera times minus the frame's, averaged over the cameras.
      `train` picks SparseBEV's training rule (a random interval) or its test rule (every 6th frame).
    `target_scale` < 1 adds target_images (N,h,w,3): the images decoded at libjpeg's 1/2, 1/4 or 1/8 while that
      stays >= target_scale (render targets; full size for lossless shards).
    `flip_prob` flips a sample with that probability, decided by (seed, epoch, index) so runs are reproducible
    whatever the worker count, as is the training interval; call `set_epoch` each epoch.
    """

    def __init__(self, root: str | Path, split: str | None = None, flip_prob: float = 0.0, seed: int = 0,
                 past_frames: int = 0, train: bool = True, target_scale: float = 1.0):
        self.root = Path(root)
        table = pq.read_table(self.root / "samples.parquet")
        if split is not None:
            table = table.filter(pc.equal(table["split"], split))
        self.rows = table.to_pylist()
        if split is not None and not self.rows:
            splits = sorted(set(pq.read_table(self.root / "samples.parquet", columns=["split"])["split"].to_pylist()))
            raise ValueError(f"{self.root}/samples.parquet: no samples in split {split!r} (splits: {splits})")
        self.flip_prob, self.seed, self.epoch = flip_prob, seed, 0
        self.past_frames, self.train, self.target_scale = int(past_frames), bool(train), float(target_scale)
        if self.past_frames > 0 and self.rows and not self.rows[0].get("frames"):
            raise ValueError(f"{self.root}: past_frames={past_frames} needs an ingest with sweeps (frame stores); "
                             f"these samples keep their images in their shards")
        self._groups: dict[str, zarr.Group] = {}
        self._stores: dict[str, FrameStore] = {}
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
            self._groups, self._stores, self._pid = {}, {}, os.getpid()
        if shard not in self._groups:
            self._groups[shard] = zarr.open_group(str(self.root / "shards" / shard), mode="r")
        return self._groups[shard]

    def _store(self, name: str) -> FrameStore:
        if name not in self._stores:
            self._stores[name] = FrameStore(self.root / FRAMES_DIR / name)
        return self._stores[name]

    def __getitem__(self, index: int) -> dict:
        row = self.rows[index]
        g = self._group(row["shard"])
        i = row["row"]
        store = self._store(row["frames"]) if row.get("frames") else None
        key_rows = g["frame_index"][i] if store is not None else None
        item = {
            "token": row["token"],
            "images": store.images(key_rows) if store is not None else read_images(g, i),
            "depth": g["depth"][i].astype(np.float32),
            "intrinsics": g["intrinsics"][i],
            "cam2lidar": g["cam2lidar"][i],
            "lidar2ego": g["lidar2ego"][i],
            "ego2global": g["ego2global"][i],
            "boxes": _boxes(row),
        }
        if "occupancy" in g:
            item["occupancy"] = g["occupancy"][i]
        if self.target_scale < 1.0:
            item["target_images"] = (store.images(key_rows, self.target_scale) if store is not None
                                     else read_images(g, i, self.target_scale))
        if self.past_frames > 0 and store is not None:
            item |= self._past(store, key_rows, item["ego2global"] @ item["lidar2ego"], index)
        flipped = self.flip_prob > 0 and self._flip_draw(index) < self.flip_prob
        if flipped:
            item = flip_sample(item)
        item["flipped"] = flipped
        item["lidar2img"] = lidar2img(item["intrinsics"], item["cam2lidar"])
        if "past_cam2lidar" in item:
            item["past_lidar2img"] = lidar2img(item["past_intrinsics"], item["past_cam2lidar"])
        return _to_torch(item)

    def _past(self, store: FrameStore, key_rows: np.ndarray, lidar2global: np.ndarray, index: int) -> dict:
        """The past frames of a keyframe whose cameras are `key_rows` (N,) of `store` (see the class)."""
        rng = np.random.default_rng([self.seed, self.epoch, index, 1])
        back = past.choose(int(key_rows.min()), self.past_frames, self.train, rng)
        rows = past.rows(key_rows, back, store.present)  # (P, N)
        cameras = np.arange(len(key_rows))
        return {
            "past_images": np.stack([store.images(r) for r in rows]),
            "past_cam2lidar": np.stack([store.cam2lidar(r, lidar2global) for r in rows]),
            "past_intrinsics": store.intrinsics[rows, cameras],
            "past_timestamps": store.timestamps[rows, cameras],
            "past_back": np.asarray(back, dtype=np.int64),
            # SparseBEV's time_diff: each past frame's age, seconds, averaged over the cameras
            "past_age": (store.timestamps[key_rows, cameras][None] - store.timestamps[rows, cameras]).mean(1) / 1e6,
        }

    def _flip_draw(self, index: int) -> float:
        return np.random.default_rng([self.seed, self.epoch, index]).random()


def lidar2img(intrinsics: np.ndarray, cam2lidar: np.ndarray) -> np.ndarray:
    """(..., 4, 4) LiDAR-frame homogeneous points -> (u*z, v*z, z, 1) pixels of the image: K padded to 4 x 4
    times inverse(cam2lidar); `intrinsics` (..., 3, 3), `cam2lidar` (..., 4, 4)."""
    K = np.zeros(intrinsics.shape[:-2] + (4, 4))
    K[..., :3, :3] = intrinsics
    K[..., 3, 3] = 1.0
    return K @ np.linalg.inv(cam2lidar)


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
    for name in ("images", "target_images", "past_images"):
        if name in item:
            out[name] = np.ascontiguousarray(item[name][..., ::-1, :])
    out["depth"] = np.ascontiguousarray(item["depth"][..., ::-1])
    for prefix in ("", "past_"):
        if prefix + "intrinsics" not in item:
            continue
        K = item[prefix + "intrinsics"].copy()
        K[..., 0, 2] = width - K[..., 0, 2]
        out[prefix + "intrinsics"] = K
        out[prefix + "cam2lidar"] = _MIRROR_WORLD @ item[prefix + "cam2lidar"] @ _MIRROR_CAMERA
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
