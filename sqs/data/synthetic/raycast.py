"""Exact ray casting of a list of shapes: a z-buffer over a grid of rays, each shape tested only on its footprint.

A camera's grid is its pixels, a LiDAR's is rings x azimuth steps. `select` maps a shape to the part of the grid its
bounding box can reach (a rectangle of pixels, or a range of azimuth columns), so the cost grows with the rays a shape
covers rather than with rays x shapes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sqs.data.synthetic.shapes import BOX_EDGES, box_corners

NEAR = 1e-3  # metres: hits closer to a camera than this cannot be seen


@dataclass
class Hits:
    """First hits of a grid of rays (R, C): `t` ray parameter (inf: no hit), `shape` index (int16, -1: no hit).

    `covered` (S,) counts, per shape, the rays that would hit it were nothing in front: what the visible fraction of
    an object is measured against.
    """

    t: np.ndarray
    shape: np.ndarray
    covered: np.ndarray


def cast(shapes: list, origin: np.ndarray, dirs: np.ndarray, select) -> Hits:
    """First hit of every ray origin + t * dirs (3, R, C) against `shapes`.

    `select(shape)` returns an index into the (R, C) grid (slices or index arrays) covering every ray that can hit
    the shape, or None when none can; unbounded shapes (bounds None) are tested on the whole grid.
    """
    if len(shapes) >= np.iinfo(np.int16).max:
        raise ValueError(f"{len(shapes)} shapes: at most {np.iinfo(np.int16).max - 1} fit the int16 hit buffer")
    grid = dirs.shape[1:]
    t = np.full(grid, np.inf, dtype=dirs.dtype)
    which = np.full(grid, -1, dtype=np.int16)
    covered = np.zeros(len(shapes), dtype=np.int64)
    for i, shape in enumerate(shapes):
        where = (slice(None), slice(None)) if shape.bounds is None else select(shape)
        if where is None:
            continue
        t_shape = shape.intersect(origin, dirs[(slice(None),) + where])
        covered[i] = np.count_nonzero(t_shape < np.inf)
        if covered[i] == 0:
            continue
        t_now, which_now = t[where], which[where]  # views for slices, copies for index arrays
        closer = t_shape < t_now
        np.copyto(t_now, t_shape, where=closer)
        which_now[closer] = i
        if not isinstance(where[0], slice) or not isinstance(where[1], slice):
            t[where], which[where] = t_now, which_now
    return Hits(t, which, covered)


def groups(shape_index: np.ndarray):
    """Yield (shape, flat indices) for every shape hit in a (R, C) int16 buffer, each pixel exactly once."""
    flat = shape_index.ravel()
    order = np.argsort(flat, kind="stable")
    ids = flat[order]
    cuts = np.flatnonzero(np.diff(ids)) + 1
    for run in np.split(order, cuts):
        if len(run) and flat[run[0]] >= 0:
            yield int(flat[run[0]]), run


def _footprint(shape, world2cam: np.ndarray, K: np.ndarray):
    """(u0, u1, v0, v1) pixel bounds of the projection of a shape's bounding box, or None when it is behind.

    Parts of the box behind the camera are clipped away first (their points cannot be seen), so a box the camera
    stands beside still projects to a bounded rectangle.
    """
    corners = box_corners(*shape.bounds) @ world2cam[:3, :3].T + world2cam[:3, 3]
    z = corners[:, 2]
    front = z >= NEAR
    if not front.any():
        return None
    points = [corners[front]]
    for a, b in BOX_EDGES:
        if front[a] != front[b]:
            w = (NEAR - z[a]) / (z[b] - z[a])
            points.append((corners[a] + w * (corners[b] - corners[a]))[None])
    p = np.concatenate(points)
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 1] * p[:, 1] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    return u.min(), u.max(), v.min(), v.max()


def camera_select(world2cam: np.ndarray, K: np.ndarray, height: int, width: int):
    """A `select` for a pinhole camera's pixel grid: the pixel rectangle around a shape's projected bounding box."""

    def select(shape):
        box = _footprint(shape, world2cam, K)
        if box is None:
            return None
        u0, u1 = max(int(np.floor(box[0])) - 1, 0), min(int(np.ceil(box[1])) + 1, width)
        v0, v1 = max(int(np.floor(box[2])) - 1, 0), min(int(np.ceil(box[3])) + 1, height)
        if u0 >= u1 or v0 >= v1:
            return None
        return slice(v0, v1), slice(u0, u1)

    return select


def points_select(world2cam: np.ndarray, K: np.ndarray, uv: np.ndarray):
    """A `select` for rays through arbitrary image points uv (N, 2), cast as an (N, 1) grid."""

    def select(shape):
        box = _footprint(shape, world2cam, K)
        if box is None:
            return None
        u, v = uv[:, 0], uv[:, 1]
        rows = np.flatnonzero((u >= box[0] - 1) & (u <= box[1] + 1) & (v >= box[2] - 1) & (v <= box[3] + 1))
        return (rows, slice(None)) if len(rows) else None

    return select


def lidar_select(world2lidar: np.ndarray, azimuth_steps: int):
    """A `select` for a spinning LiDAR: every ring, the azimuth columns the shape's bounding circle spans.

    Column j is the azimuth 2 pi j / azimuth_steps in the LiDAR frame.
    """
    R, t = world2lidar[:3, :3], world2lidar[:3, 3]
    step = 2 * np.pi / azimuth_steps

    def select(shape):
        xy = (box_corners(*shape.bounds) @ R.T + t)[:, :2]
        centre = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
        radius = np.linalg.norm(xy - centre, axis=1).max()
        distance = np.linalg.norm(centre)
        if distance <= radius * 1.001:
            return slice(None), slice(None)
        half = np.arcsin(radius / distance)
        mid = np.arctan2(centre[1], centre[0])
        j0, j1 = int(np.floor((mid - half) / step)) - 1, int(np.ceil((mid + half) / step)) + 1
        if j1 - j0 + 1 >= azimuth_steps:
            return slice(None), slice(None)
        return slice(None), np.arange(j0, j1 + 1) % azimuth_steps

    return select
