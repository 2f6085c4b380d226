"""SurroundOcc occupancy: sparse (N, 4) [x_idx, y_idx, z_idx, label] `.npy` files, densified on a fixed grid."""

from __future__ import annotations

import io

import numpy as np

from sqs.data.files import MAX_OCCUPANCY_BYTES, read_capped

GRID = (200, 200, 16)  # voxels of 0.5 m over [-50, -50, -5, 50, 50, 3] m, LiDAR frame
POINT_CLOUD_RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
VOXEL_SIZE = 0.5
NOISE = 255  # SurroundOcc's loader maps file label 0 (noise) to 255 = ignore; absent voxels are 0 = empty
CLASSES = [
    "empty", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
    "vegetation",
]


def load_occupancy(path: str) -> np.ndarray:
    """Dense uint8 (200, 200, 16) labels of a SurroundOcc file; ValueError naming what is wrong."""
    sparse = _sparse_voxels(read_capped(path, MAX_OCCUPANCY_BYTES, "occupancy file"))
    idx, label = sparse[:, :3], sparse[:, 3]
    if (idx < 0).any() or (idx >= np.array(GRID)).any():
        raise ValueError(f"voxel indices outside the {GRID} grid")
    if (label < 0).any() or (label > 16).any():
        raise ValueError("labels outside 0..16")
    dense = np.zeros(GRID, dtype=np.uint8)
    dense[idx[:, 0], idx[:, 1], idx[:, 2]] = np.where(label == 0, NOISE, label).astype(np.uint8)
    return dense


def _sparse_voxels(data: bytes) -> np.ndarray:
    """The (N, 4) integer array in the bytes of a `.npy` file, its header checked before anything is allocated:
    `np.load` allocates what the header declares, and a header of a few bytes can declare 10^11 rows."""
    fp = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(fp)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f".npy format version {version} (expected 1.0 or 2.0)")
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(fp)
    except (ValueError, SyntaxError) as e:  # the header is a Python literal; a malformed one is a SyntaxError
        raise ValueError(f"not a .npy array ({e})") from None
    if len(shape) != 2 or shape[1] != 4 or dtype.kind not in "iu":
        raise ValueError(f"expected an (N, 4) integer array, got {shape} {dtype}")
    voxels = int(np.prod(GRID))
    if shape[0] > voxels:  # one row per voxel at most
        raise ValueError(f"the header declares {shape[0]} rows, more than the grid's {voxels} voxels")
    body = memoryview(data)[fp.tell():]
    if len(body) != shape[0] * 4 * dtype.itemsize:
        raise ValueError(f"the header declares {shape[0]} rows of {dtype} ({shape[0] * 4 * dtype.itemsize} bytes), "
                         f"the file holds {len(body)}")
    return np.frombuffer(body, dtype=dtype).reshape(shape, order="F" if fortran else "C")


def voxel_centres() -> np.ndarray:
    """(200, 200, 16, 3) metres: the centre of every voxel in the LiDAR frame."""
    axes = [lo + VOXEL_SIZE * (np.arange(n) + 0.5) for lo, n in zip(POINT_CLOUD_RANGE[:3], GRID)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
