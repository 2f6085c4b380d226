"""Sparse depth maps: each LiDAR return projected into a camera; the nearest return wins its pixel."""

from __future__ import annotations

import numpy as np

from sqs.data.geometry import invert


def project_depths(points: np.ndarray, cam2lidar: np.ndarray, K: np.ndarray, height: int, width: int,
                   depth_range: tuple[float, float] = (1.0, 50.0)) -> np.ndarray:
    """Depth images (C, height, width) float32: camera-space z in metres of the nearest return, 0 where none.

    points: (N, >=3) LiDAR frame, metres. cam2lidar: (C, 4, 4). K: (C, 3, 3) pixels of the (height, width)
    images, pixel (i, j) covering [i, i+1) x [j, j+1). Only returns with z in [near, far) of `depth_range` count.
    """
    C = len(cam2lidar)
    u, v, z = project_points(points, cam2lidar, K)  # (C, N) each
    near, far = depth_range
    col, row = np.floor(u), np.floor(v)
    keep = (z >= near) & (z < far) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    cam = np.broadcast_to(np.arange(C)[:, None], keep.shape)[keep]
    pixel = (cam * height + row[keep].astype(np.int64)) * width + col[keep].astype(np.int64)
    z = z[keep]
    order = np.lexsort((z, pixel))  # by pixel, nearest first
    pixel, z = pixel[order], z[order]
    first = np.ones(len(pixel), dtype=bool)
    first[1:] = pixel[1:] != pixel[:-1]
    depth = np.zeros(C * height * width, dtype=np.float32)
    depth[pixel[first]] = z[first]
    return depth.reshape(C, height, width)


def project_depth(points: np.ndarray, cam2lidar: np.ndarray, K: np.ndarray, height: int, width: int,
                  depth_range: tuple[float, float] = (1.0, 50.0)) -> np.ndarray:
    """One camera's depth image (height, width): `project_depths` with cam2lidar (4, 4) and K (3, 3)."""
    return project_depths(points, cam2lidar[None], K[None], height, width, depth_range)[0]


def project_points(points: np.ndarray, cam2lidar: np.ndarray, K: np.ndarray):
    """Pinhole projection of LiDAR-frame points (N, >=3) into cameras: (u, v, z), each (N,) for one camera
    (cam2lidar (4, 4), K (3, 3)) or (C, N) for several (cam2lidar (C, 4, 4), K (C, 3, 3)). z may be <= 0."""
    single = np.ndim(cam2lidar) == 2
    cam2lidar, K = np.atleast_3d(cam2lidar).reshape(-1, 4, 4), np.asarray(K).reshape(-1, 3, 3)
    lidar2cam = np.stack([invert(T) for T in cam2lidar])
    xyz = lidar2cam[:, :3, :3] @ points[:, :3].T.astype(np.float64) + lidar2cam[:, :3, 3:]  # (C, 3, N)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (K[:, 0, 0, None] * x + K[:, 0, 1, None] * y) / z + K[:, 0, 2, None]
        v = K[:, 1, 1, None] * y / z + K[:, 1, 2, None]
    return (u[0], v[0], z[0]) if single else (u, v, z)
