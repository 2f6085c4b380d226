"""Shards: one zarr v3 group of S samples, written whole by one writer and renamed into place.

Arrays (N cameras, images H x W): `images` uint8 (S,N,H,W,3) RGB, one chunk per sample; `depth` float16
(S,N,H,W) metres, 0 = no return (float16 steps are 3 cm at 50 m, so the far bound itself can appear);
`intrinsics` float64 (S,N,3,3); `cam2lidar` float64 (S,N,4,4); `lidar2ego`, `ego2global` float64 (S,4,4);
`timestamps` int64 (S,) microseconds; optional `occupancy` uint8 (S,X,Y,Z) in SurroundOcc's labels (0 empty,
1-16 classes, 255 noise). Attributes: `tokens`, `cameras`, `image_size`, `resize_crop`, `source`,
`format_version`, `occupancy_labels`, and `quarantine` (what the writer could not use, so a rerun that skips this
shard still reports it).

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

FORMAT_VERSION = 1
OCCUPANCY_LABELS = "surroundocc: 0 empty, 1-16 lidarseg classes, 255 noise/ignore"
TMP_MARK = ".tmp-"

# Images barely compress losslessly (1.1-1.5x), so a fast codec; sparse float16 depth shrinks 20-40x with zstd.
_IMAGE_CODEC = BloscCodec(cname="lz4", clevel=5, shuffle=BloscShuffle.shuffle)
_DEPTH_CODEC = ZstdCodec(level=3)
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
        compressor = _IMAGE_CODEC if name == "images" else _DEPTH_CODEC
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
    for name in ("images", "depth", "intrinsics", "cam2lidar"):
        if name not in group:
            raise KeyError(f"{path}: shard has no {name!r} array")
    return group


def read_shard(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Every array of a shard in memory, and its attributes."""
    group = open_shard(path)
    return {name: arr[...] for name, arr in group.arrays()}, dict(group.attrs)


def remove_stale_temporaries(folder: str | Path) -> list[str]:
    """Delete `*.tmp-*` leftovers of killed writers in `folder`; returns their names."""
    removed = []
    for p in Path(folder).glob(f"*{TMP_MARK}*"):
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p.name)
    return removed
