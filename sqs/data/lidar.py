"""LiDAR sweeps: nuScenes `.pcd.bin` files, float32 x, y, z, intensity, ring in the sensor frame."""

from __future__ import annotations

import os

import numpy as np

from sqs.data.files import open_regular

POINT_FIELDS = 5
POINT_BYTES = POINT_FIELDS * 4
# A real nuScenes sweep is ~35k points, 0.7 MB (34688 points in ../shared/data/nuscenes-sample); 16 MiB is
# ~840k points, far above any sweep yet small enough that reading a wrong or hostile file stays cheap.
MAX_SWEEP_BYTES = 16 << 20
# metres: automotive LiDARs see ~250 m; a coordinate past this is a file that is not float32 points
MAX_COORDINATE_M = 1e4


def load_sweep(path: str, max_bytes: int = MAX_SWEEP_BYTES, max_coordinate: float = MAX_COORDINATE_M) -> np.ndarray:
    """(N, 5) float32 points of a `.pcd.bin`, non-finite rows removed.

    ValueError if the file is not a regular file (a FIFO, `/dev/zero`: see sqs.data.files), is empty, larger than
    `max_bytes`, not a whole number of 20-byte points, has no finite point, or has a finite x, y or z beyond
    +-`max_coordinate` metres.
    """
    too_large = f"LiDAR sweep is larger than {max_bytes} bytes ({max_bytes // POINT_BYTES} points)"
    with open_regular(path, "LiDAR sweep") as f:
        if os.fstat(f.fileno()).st_size > max_bytes:  # a sparse file of any size is cheap to make: not read
            raise ValueError(too_large)
        raw = f.read(max_bytes + 1)  # bounded even if it grows while read
    if not raw:
        raise ValueError("empty LiDAR sweep")
    if len(raw) > max_bytes:
        raise ValueError(too_large)
    if len(raw) % POINT_BYTES:
        raise ValueError(f"truncated LiDAR sweep: {len(raw)} bytes is not a whole number of "
                         f"{POINT_BYTES}-byte points")
    points = np.frombuffer(raw, dtype=np.float32).reshape(-1, POINT_FIELDS)
    points = points[np.isfinite(points).all(axis=1)]  # a copy, so writable
    if len(points) == 0:
        raise ValueError(f"LiDAR sweep has no finite point (all {len(raw) // POINT_BYTES} have NaN or inf)")
    far = np.abs(points[:, :3]).max(axis=1) > max_coordinate
    if far.any():
        i = int(np.argmax(far))
        raise ValueError(f"LiDAR sweep has {int(far.sum())} points beyond {max_coordinate:g} m, e.g. "
                         f"x, y, z = {points[i, 0]:.3g}, {points[i, 1]:.3g}, {points[i, 2]:.3g}: not float32 points?")
    return points
