"""Sparse depth maps: each LiDAR return projected into a camera; the nearest return wins its pixel."""

from __future__ import annotations

import numpy as np

from sqs.data.geometry import invert


def project_depth(points: np.ndarray, cam2lidar: np.ndarray, K: np.ndarray, height: int, width: int,
                  depth_range: tuple[float, float] = (1.0, 50.0)) -> np.ndarray:
    """Depth image (height, width) float32: camera-space z in metres of the nearest return, 0 where none.

    points: (N, >=3) LiDAR frame, metres. cam2lidar: (4, 4). K: (3, 3) pixels of this (height, width) image, with
    pixel (i, j) covering [i, i+1) x [j, j+1). Returns with z in [near, far) of `depth_range` only.
    """
    u, v, z = project_points(points, cam2lidar, K)
    near, far = depth_range
    col, row = np.floor(u), np.floor(v)
    keep = (z >= near) & (z < far) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    pixel = row[keep].astype(np.int64) * width + col[keep].astype(np.int64)
    z = z[keep]
    order = np.lexsort((z, pixel))  # by pixel, nearest first
    pixel, z = pixel[order], z[order]
    first = np.ones(len(pixel), dtype=bool)
    first[1:] = pixel[1:] != pixel[:-1]
    depth = np.zeros(height * width, dtype=np.float32)
    depth[pixel[first]] = z[first]
    return depth.reshape(height, width)


def project_points(points: np.ndarray, cam2lidar: np.ndarray, K: np.ndarray):
    """Pinhole projection of LiDAR-frame points: (u, v, z) arrays (N,), u/v in pixels, z metres (may be <= 0)."""
    lidar2cam = invert(cam2lidar)
    xyz = points[:, :3].astype(np.float64) @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
    z = xyz[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * xyz[:, 0] / z + K[0, 1] * xyz[:, 1] / z + K[0, 2]
        v = K[1, 1] * xyz[:, 1] / z + K[1, 2]
    return u, v, z
