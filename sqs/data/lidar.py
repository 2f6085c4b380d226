"""LiDAR sweeps: nuScenes `.pcd.bin` files, float32 x, y, z, intensity, ring in the sensor frame."""

from __future__ import annotations

import numpy as np

POINT_FIELDS = 5


def load_sweep(path: str) -> np.ndarray:
    """(N, 5) float32 points of a `.pcd.bin`, non-finite rows removed; ValueError if empty or truncated."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size == 0:
        raise ValueError("empty LiDAR sweep")
    if raw.size % POINT_FIELDS:
        raise ValueError(f"truncated LiDAR sweep: {raw.size * 4} bytes is not a whole number of "
                         f"{POINT_FIELDS * 4}-byte points")
    points = raw.reshape(-1, POINT_FIELDS)
    return points[np.isfinite(points).all(axis=1)]
