"""Shards: one zarr v3 group of S samples, written whole by one writer and renamed into place.

Arrays (N cameras, images H x W): the images, in one of three forms (sqs/data/image_codec.py), then `depth` float16
(S,N,H,W) metres, 0 = no return (float16 steps are 3 cm at 50 m, so the far bound itself can appear);
`intrinsics` float64 (S,N,3,3); `cam2lidar` float64 (S,N,4,4); `lidar2ego`, `ego2global` float64 (S,4,4);
`timestamps` int64 (S,) microseconds; optional `occupancy` uint8 (S,X,Y,Z) in SurroundOcc's labels (0 empty,
1-16 classes, 255 noise). Attributes: `tokens`, `cameras`, `image_size`, `image_codec`, `source`,
`format_version`, `occupancy_labels`, and `quarantine` (what the writer could not use, so a rerun that skips this
shard still reports it).

The images:
  - JPEG-coded (format 2, the default): `jpeg` uint8 (S,N,L) zero-padded files and `jpeg_length` int32 (S,N)
    (sqs/data/jpeg_array.py), `jpeg_corner` int32 (S,N,2) the (x, y) of the window cut when decoding;
  - in a per-scene frame store (format 2, ingest with sweeps): `frame_index` int32 (S,N), each camera's frame in
    the store that samples.parquet's `frames` column names (sqs/data/frame_store.py); every camera frame is
    stored once, there;
  - lossless (format 1, and format 2 on request): `images` uint8 (S,N,H,W,3) RGB.
`read_images` reads the first and the last; format-1 shards read as before.

Every chunk carries a CRC-32C checksum (zarr's `crc32c` codec, after compression), so a damaged chunk fails to
read, naming the checksum mismatch, instead of decoding as garbage or zeros. The codec list is in each array's
metadata, so shards written before it (FORMAT_VERSION 1 too) read exactly as before, without the check. A
chunk file that is deleted still reads as the fill value: the stage manifest's file list catches that
(sqs/pipeline/verify.py).
"""

from __future__ import annotations

import os
import shutil
import uuid
import warnings
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec, BloscShuffle, Crc32cCodec, ZstdCodec

from sqs.data import image_codec, jpeg_array

FORMAT_VERSION = 2  # 2: JPEG-coded images or a frame store; 1: lossless images only
OCCUPANCY_LABELS = "surroundocc: 0 empty, 1-16 lidarseg classes, 255 noise/ignore"
TMP_MARK = ".tmp-"

# Images barely compress losslessly (1.1-1.5x), so a fast codec; sparse float16 depth shrinks 20-40x with zstd.
_IMAGE_CODEC = BloscCodec(cname="lz4", clevel=5, shuffle=BloscShuffle.shuffle)
_DEPTH_CODEC = ZstdCodec(level=3)
_JPEG_CODEC = ZstdCodec(level=1)  # stores the JPEG bytes as raw blocks, squeezes out the zero padding
_CHECKSUM = Crc32cCodec()  # needs google-crc32c, which zarr itself depends on


def write_shard(path: str | Path, arrays: dict[str, np.ndarray], attrs: dict) -> None:
    """Write a complete shard at `path` atomically: into a temporary name, then one rename.

    A reader never sees a partial shard; a writer killed midway leaves only a `<path>.tmp-<id>` folder behind.
    """
    path = Path(path)
    tmp = path.with_name(f"{path.name}{TMP_MARK}{uuid.uuid4().hex[:8]}")
    group = zarr.open_group(str(tmp), mode="w", zarr_format=3, attributes=attrs)
    for name, data in arrays.items():
        chunks = (1, *data.shape[1:])
        compressor = {"images": _IMAGE_CODEC, "jpeg": _JPEG_CODEC}.get(name, _DEPTH_CODEC)
        # write_empty_chunks: skip zarr's scan of every chunk for all-fill values (it costs more than the write)
        group.create_array(name, data=data, chunks=chunks, compressors=[compressor, _CHECKSUM], fill_value=0,
                           config={"write_empty_chunks": True})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "consolidated metadata is not part of the v3 spec": it is still read
        zarr.consolidate_metadata(str(tmp))
    if path.exists():  # a retried task replacing a shard it completed before dying
        shutil.rmtree(path)
    os.rename(tmp, path)


def open_shard(path: str | Path) -> zarr.Group:
    """Open a shard read-only; KeyError naming the path when a required array is missing."""
    group = zarr.open_group(str(path), mode="r")
    for name in ("depth", "intrinsics", "cam2lidar"):
        if name not in group:
            raise KeyError(f"{path}: shard has no {name!r} array")
    if not any(name in group for name in ("images", "jpeg", "frame_index")):
        raise KeyError(f"{path}: shard has no 'images', 'jpeg' or 'frame_index' array")
    return group


def read_images(group: zarr.Group, i: int, min_scale: float = 1.0) -> np.ndarray:
    """Row i's camera images (N,h,w,3) uint8 RGB, full size, or for JPEG rows at libjpeg's 1/2, 1/4 or 1/8 while
    that stays >= `min_scale` (lossless rows are always full size).

    A shard whose images live in a frame store raises ValueError: read them through the dataset
    (sqs/data/dataset.py), which knows the store.
    """
    if "images" in group:
        return group["images"][i]
    if "jpeg" not in group:
        raise ValueError(f"{group.store}: the images of this shard are in a frame store (see samples.parquet)")
    out_hw = tuple(group.attrs["image_size"])
    files = jpeg_array.unpack(group["jpeg"][i], group["jpeg_length"][i])
    corners = group["jpeg_corner"][i]
    return np.stack([image_codec.decode(f, c, out_hw, min_scale) for f, c in zip(files, corners)])


def read_shard(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Every array of a shard in memory, and its attributes; JPEG-coded images are also decoded into `images`."""
    group = open_shard(path)
    arrays = {name: arr[...] for name, arr in group.arrays()}
    if "jpeg" in arrays:
        arrays["images"] = np.stack([read_images(group, i) for i in range(group["jpeg"].shape[0])])
    return arrays, dict(group.attrs)


def remove_stale_temporaries(folder: str | Path) -> list[str]:
    """Delete `*.tmp-*` leftovers of killed writers in `folder`; returns their names."""
    removed = []
    for p in Path(folder).glob(f"*{TMP_MARK}*"):
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p.name)
    return removed
