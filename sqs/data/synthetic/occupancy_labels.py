"""Semantic occupancy of a keyframe in SurroundOcc's format, by voxelising the analytic world.

Grid: 200 x 200 x 16 voxels of 0.5 m over [-50, -50, -5, 50, 50, 3] in the keyframe's LiDAR frame; voxel (i, j, k)
spans LOWER + VOXEL * [i, i+1) x [j, j+1) x [k, k+1). The file is (N, 4) int64 [i, j, k, label] for occupied voxels,
labels 1..16 (classes.OCCUPANCY_CLASSES); empty voxels are absent.

A voxel belongs to a solid when its centre lies inside it; for a thin solid (under 1 m across in some direction)
when any of its 2 x 2 x 2 sub-sample points (the centres of its octants) does. Either way every solid marks the voxel
holding its own centre: a solid at least 1 m across contains the centre of that voxel (at most 0.43 m away), and a
thin one contains an octant centre of it (one lies within 0.18 m horizontally and 0.125 m vertically of the solid's
centre, and the thinnest object, a cone, is 0.37 m across).

The ground is one voxel thick: in each column, the voxel where the plane z = 0 crosses the column's centre line,
labelled by the road's cross-section there. Solids are written in list order, so later ones (actors) overwrite
earlier ones (statics, ground).
"""

from __future__ import annotations

import numpy as np

from sqs.data.synthetic import road as roads
from sqs.data.synthetic.shapes import box_corners

GRID = (200, 200, 16)
VOXEL = 0.5
LOWER = np.array([-50.0, -50.0, -5.0])
THIN = 1.0  # metres: solids thinner than this in some direction are sub-sampled


def voxel_centres(index: np.ndarray) -> np.ndarray:
    """(N, 3) LiDAR-frame centres (metres) of voxel indices (N, 3)."""
    return LOWER + (np.asarray(index, dtype=np.float64) + 0.5) * VOXEL


def voxelise(shapes: list, labels: list[int], road: roads.Road, lidar2global: np.ndarray) -> np.ndarray:
    """(N, 4) int64 [i, j, k, label] of keyframe occupancy: the ground, then `shapes` (bounded solids) in order.

    `labels` gives each shape's SurroundOcc label; `lidar2global` (4, 4) places the grid.
    """
    grid = np.zeros(GRID, dtype=np.uint8)
    _ground(grid, road, lidar2global)
    global2lidar = np.linalg.inv(lidar2global)
    for shape, label in zip(shapes, labels):
        _solid(grid, shape, label, lidar2global, global2lidar)
    index = np.argwhere(grid > 0)
    return np.concatenate([index, grid[tuple(index.T)][:, None]], axis=1).astype(np.int64)


def _ground(grid: np.ndarray, road: roads.Road, lidar2global: np.ndarray) -> None:
    """Mark, per column, the voxel crossed by the ground plane at the column's centre line."""
    i, j = np.meshgrid(np.arange(GRID[0]), np.arange(GRID[1]), indexing="ij")
    x = LOWER[0] + (i + 0.5) * VOXEL
    y = LOWER[1] + (j + 0.5) * VOXEL
    R, t = lidar2global[:3, :3], lidar2global[:3, 3]
    # Global z of a LiDAR-frame point is R[2] . p + t[2]; solve R[2] . (x, y, z) + t[2] = 0 for z.
    z = -(R[2, 0] * x + R[2, 1] * y + t[2]) / R[2, 2]
    k = np.floor((z - LOWER[2]) / VOXEL).astype(np.int64)
    ok = (k >= 0) & (k < GRID[2])
    points = R @ np.stack([x[ok], y[ok], z[ok]]) + t[:, None]
    _, d = road.to_road(points[0], points[1])
    grid[i[ok], j[ok], k[ok]] = roads.ground_label(d)


def _solid(grid: np.ndarray, shape, label: int, lidar2global: np.ndarray, global2lidar: np.ndarray) -> None:
    """Mark the voxels of the grid that a solid reaches with `label` (see the module's rule)."""
    corners = box_corners(*shape.bounds) @ global2lidar[:3, :3].T + global2lidar[:3, 3]
    lo = np.maximum(np.floor((corners.min(axis=0) - LOWER) / VOXEL).astype(int), 0)
    hi = np.minimum(np.ceil((corners.max(axis=0) - LOWER) / VOXEL).astype(int), GRID)
    if (hi <= lo).any():
        return
    per_axis = 2 if 2 * min(shape.bounds[1]) < THIN else 1
    offsets = (np.arange(per_axis) + 0.5) / per_axis  # within a voxel, in voxels
    axes = [LOWER[a] + VOXEL * (np.arange(lo[a], hi[a])[:, None] + offsets).ravel() for a in range(3)]
    sub = np.stack(np.meshgrid(*axes, indexing="ij"))  # (3, ...) LiDAR frame, per_axis samples per voxel and axis
    inside = shape.inside(np.tensordot(lidar2global[:3, :3], sub, axes=1) + lidar2global[:3, 3, None, None, None])
    n = hi - lo
    hit = inside.reshape(n[0], per_axis, n[1], per_axis, n[2], per_axis).any(axis=(1, 3, 5))
    block = grid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    block[hit] = label
