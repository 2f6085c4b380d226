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

Two rules, as the world preset says (worlds.py `StreetPlan.surfaces`):

- filled (the classic world): every voxel of a solid is labelled, its interior too, and the ground in every
  column. A building fills a block of voxels; most of a classic grid's occupied voxels are building interiors.
- surfaces (the varied world): what SurroundOcc's labels hold. Its generator (weiyithu/SurroundOcc
  `tools/generate_occupancy_nuscenes/generate_occupancy_nuscenes.py`; datasets/README.md for the file format)
  accumulates every LiDAR sweep of a scene (the static points in one frame, each object's points in its own
  box, placed again at each keyframe), meshes them by Poisson surface reconstruction, marks the voxels that
  hold the mesh's vertices and gives each the class of the nearest lidarseg-labelled keyframe point: surfaces
  that LiDAR saw, never the inside of a building (docs/synthetic.md). So here a solid is labelled on its surface only: the voxels of it
  with a face neighbour outside it, a shell one voxel thick (neighbours below the ground count as inside, since
  a solid standing on the ground shows no underside; neighbours beyond the grid are tested like any other, so a
  building cut by the grid's top has no false roof). Small solids (a cone, a pedestrian, a pole, a car's 4 x 9 x
  4 voxels but for a few) are almost all surface; a building is its walls, and its roof when it is low enough
  to lie in the grid. Interiors are empty, also where the ground voxel lies inside a solid. The ground is
  labelled where LiDAR driving along the road reaches it: not behind (nor under) a building, i.e. not in the
  strip that a building's length casts away from the road beyond its facade (`screens`), but in the gaps
  between buildings and wherever no building stands.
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


def voxelise(shapes: list, labels: list[int], road: roads.Road, lidar2global: np.ndarray, surfaces: bool = False,
             screens: list = ()) -> np.ndarray:
    """(N, 4) int64 [i, j, k, label] of keyframe occupancy: the ground, then `shapes` (bounded solids) in order.

    `labels` gives each shape's SurroundOcc label; `lidar2global` (4, 4) places the grid. `surfaces` picks the
    surfaces rule over the filled one (module docstring); `screens` are (box, side) pairs, the buildings and
    their side of the road (-1 right, +1 left), that hide the ground behind them under that rule.
    """
    grid = np.zeros(GRID, dtype=np.uint8)
    _ground(grid, road, lidar2global, screens if surfaces else ())
    global2lidar = np.linalg.inv(lidar2global)
    for shape, label in zip(shapes, labels):
        _solid(grid, shape, label, lidar2global, global2lidar, surfaces)
    index = np.argwhere(grid > 0)
    return np.concatenate([index, grid[tuple(index.T)][:, None]], axis=1).astype(np.int64)


def _ground(grid: np.ndarray, road: roads.Road, lidar2global: np.ndarray, screens=()) -> None:
    """Mark, per column, the voxel crossed by the ground plane at the column's centre line, unless a screen
    hides that point from the road."""
    i, j = np.meshgrid(np.arange(GRID[0]), np.arange(GRID[1]), indexing="ij")
    x = LOWER[0] + (i + 0.5) * VOXEL
    y = LOWER[1] + (j + 0.5) * VOXEL
    R, t = lidar2global[:3, :3], lidar2global[:3, 3]
    # Global z of a LiDAR-frame point is R[2] . p + t[2]; solve R[2] . (x, y, z) + t[2] = 0 for z.
    z = -(R[2, 0] * x + R[2, 1] * y + t[2]) / R[2, 2]
    k = np.floor((z - LOWER[2]) / VOXEL).astype(np.int64)
    ok = (k >= 0) & (k < GRID[2])
    points = R @ np.stack([x[ok], y[ok], z[ok]]) + t[:, None]
    seen = ~_hidden(points[:2], screens)
    _, d = road.to_road(points[0, seen], points[1, seen])
    grid[i[ok][seen], j[ok][seen], k[ok][seen]] = road.section.ground_label(d)


def _hidden(xy: np.ndarray, screens) -> np.ndarray:
    """(N,) which global ground points xy (2, N) lie behind a screen: within its length (along the road) and
    beyond its facade, away from the road."""
    hidden = np.zeros(xy.shape[1], dtype=bool)
    if not len(screens):
        return hidden
    middle = 0.5 * (xy.min(axis=1) + xy.max(axis=1))
    reach = float(np.linalg.norm(xy.max(axis=1) - middle))
    for box, side in screens:
        (cx, cy, _), (hx, hy, _), yaw = box.bounds
        c, s = np.cos(yaw), np.sin(yaw)
        if abs(c * (middle[0] - cx) + s * (middle[1] - cy)) > hx + reach:
            continue  # its strip misses the grid
        px, py = xy[0] - cx, xy[1] - cy
        along, across = c * px + s * py, -s * px + c * py  # the box's local x (its length) and y
        hidden |= (np.abs(along) <= hx) & (side * across >= -hy)
    return hidden


def _solid(grid: np.ndarray, shape, label: int, lidar2global: np.ndarray, global2lidar: np.ndarray,
           surfaces: bool = False) -> None:
    """Mark the voxels of the grid that a solid reaches with `label` (see the module's rules)."""
    corners = box_corners(*shape.bounds) @ global2lidar[:3, :3].T + global2lidar[:3, 3]
    lo = np.maximum(np.floor((corners.min(axis=0) - LOWER) / VOXEL).astype(int), 0)
    hi = np.minimum(np.ceil((corners.max(axis=0) - LOWER) / VOXEL).astype(int), GRID)
    if (hi <= lo).any():
        return
    block = grid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    if not surfaces:
        block[_inside(shape, lo, hi, lidar2global)] = label
        return
    # One voxel more on every side, beyond the grid too: the neighbours that decide what is surface.
    filled = _inside(shape, lo - 1, hi + 1, lidar2global)
    centres = [LOWER[a] + VOXEL * (np.arange(lo[a] - 1, hi[a] + 1) + 0.5) for a in range(3)]
    z = (lidar2global[2, 0] * centres[0][:, None, None] + lidar2global[2, 1] * centres[1][None, :, None]
         + lidar2global[2, 2] * centres[2][None, None, :] + lidar2global[2, 3])  # global z of the voxel centres
    closed = filled | (z < 0.0)  # beneath the ground counts as inside: a solid shows no underside
    inner = closed[1:-1, 1:-1, 1:-1].copy()
    for a in range(3):
        for step in (slice(0, -2), slice(2, None)):
            neighbour = [slice(1, -1)] * 3
            neighbour[a] = step
            inner &= closed[tuple(neighbour)]
    inside = filled[1:-1, 1:-1, 1:-1]
    block[inside & inner] = 0  # an interior, including the ground voxel of a column it stands in
    block[inside & ~inner] = label


def _inside(shape, lo: np.ndarray, hi: np.ndarray, lidar2global: np.ndarray) -> np.ndarray:
    """(hi - lo) bool: which voxels of the index block [lo, hi) (it may reach beyond the grid) belong to the
    solid, by the module's rule (centres, or octant centres for thin solids)."""
    per_axis = 2 if 2 * min(shape.bounds[1]) < THIN else 1
    offsets = (np.arange(per_axis) + 0.5) / per_axis  # within a voxel, in voxels
    axes = [LOWER[a] + VOXEL * (np.arange(lo[a], hi[a])[:, None] + offsets).ravel() for a in range(3)]
    sub = np.stack(np.meshgrid(*axes, indexing="ij"))  # (3, ...) LiDAR frame, per_axis samples per voxel and axis
    inside = shape.inside(np.tensordot(lidar2global[:3, :3], sub, axes=1) + lidar2global[:3, 3, None, None, None])
    n = hi - lo
    return inside.reshape(n[0], per_axis, n[1], per_axis, n[2], per_axis).any(axis=(1, 3, 5))
