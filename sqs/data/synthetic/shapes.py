"""Analytic solids of the synthetic world, in the global frame (metres, z up), with exact ray intersection.

Every shape answers the same questions:
    intersect(origin, dirs)  ray parameter t of the first hit, inf where the ray misses;
    normal(points)           outward unit normals at surface points;
    local(points)            coordinates in the shape's own frame, for solid textures;
    inside(points)           which points lie in the solid (for voxelisation);
    bounds                   an oriented box around the shape (centre, half extents, yaw), for culling.
`origin` is (3,) float64; `dirs` (..., 3) in any float dtype and of any length: a hit is at origin + t * dir, so
directions with camera-space z = 1 give t = depth and unit directions give t = range. The arithmetic runs in the
dtype of `dirs`, relative to the origin, so float32 rays stay accurate to micrometres far from the global origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Corner k of a box has sign +1 on axis a where bit a of k is set; edges join corners differing in one bit.
_SIGNS = np.array([[1 if k >> a & 1 else -1 for a in range(3)] for k in range(8)], dtype=np.float64)
BOX_EDGES = [(k, k | 1 << a) for k in range(8) for a in range(3) if not k >> a & 1]


def box_corners(centre, half, yaw: float) -> np.ndarray:
    """(8, 3) corners of a box of half extents `half` (local x, y, z) rotated by `yaw` about z at `centre`."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.asarray(centre, dtype=np.float64) + (_SIGNS * np.asarray(half, dtype=np.float64)) @ R.T


def _rotate_in(x, y, yaw: float):
    """Rotate global-axis components into a frame turned by `yaw` about z."""
    c, s = float(np.cos(yaw)), float(np.sin(yaw))
    return c * x + s * y, -s * x + c * y


@dataclass(frozen=True)
class Box:
    """A box standing upright: centre (3,), half extents (3,) along its local x (length), y (width), z, yaw (rad)."""

    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float

    @property
    def bounds(self):
        return self.centre, self.half, self.yaw

    def intersect(self, origin, dirs) -> np.ndarray:
        o = np.asarray(origin, dtype=np.float64) - self.centre
        ox, oy = _rotate_in(o[0], o[1], self.yaw)
        dx, dy = _rotate_in(dirs[..., 0], dirs[..., 1], self.yaw)
        near = np.full(dirs.shape[:-1], -np.inf, dtype=dirs.dtype)
        far = np.full(dirs.shape[:-1], np.inf, dtype=dirs.dtype)
        with np.errstate(divide="ignore", invalid="ignore"):
            for o_k, d_k, h_k in ((ox, dx, self.half[0]), (oy, dy, self.half[1]), (o[2], dirs[..., 2], self.half[2])):
                inv = 1.0 / d_k
                t1 = (-h_k - float(o_k)) * inv
                t2 = (h_k - float(o_k)) * inv
                near = np.maximum(near, np.minimum(t1, t2))
                far = np.minimum(far, np.maximum(t1, t2))
        return np.where((near <= far) & (near > 0), near, np.inf)

    def local(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64) - self.centre
        x, y = _rotate_in(p[..., 0], p[..., 1], self.yaw)
        return np.stack([x, y, p[..., 2]], axis=-1)

    def normal(self, points) -> np.ndarray:
        p = self.local(points)
        axis = np.argmax(np.abs(p) / np.asarray(self.half), axis=-1)
        n = np.zeros_like(p)
        np.put_along_axis(n, axis[..., None], np.sign(np.take_along_axis(p, axis[..., None], axis=-1)), axis=-1)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.stack([c * n[..., 0] - s * n[..., 1], s * n[..., 0] + c * n[..., 1], n[..., 2]], axis=-1)

    def inside(self, points) -> np.ndarray:
        return (np.abs(self.local(points)) <= np.asarray(self.half)).all(axis=-1)


@dataclass(frozen=True)
class Cylinder:
    """An upright solid cylinder: axis through (x, y), radius, from height z0 to z1 (caps included)."""

    xy: tuple[float, float]
    radius: float
    z0: float
    z1: float

    @property
    def bounds(self):
        r = self.radius
        return (self.xy[0], self.xy[1], 0.5 * (self.z0 + self.z1)), (r, r, 0.5 * (self.z1 - self.z0)), 0.0

    def intersect(self, origin, dirs) -> np.ndarray:
        ox, oy, oz = (float(v) for v in np.asarray(origin, dtype=np.float64) - (self.xy[0], self.xy[1], 0.0))
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        r2 = self.radius ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            # Side: closest approach of the ray to the axis in xy, then back off along the ray to the wall.
            a = dx * dx + dy * dy
            tc = -(ox * dx + oy * dy) / a
            px, py = ox + tc * dx, oy + tc * dy
            t_side = tc - np.sqrt((r2 - (px * px + py * py)) / a)
            z = oz + t_side * dz
            t = np.where((t_side > 0) & (z >= self.z0) & (z <= self.z1), t_side, np.inf)
            for z_cap in (self.z0, self.z1):
                t_cap = (z_cap - oz) / dz
                cx, cy = ox + t_cap * dx, oy + t_cap * dy
                on_cap = (t_cap > 0) & (cx * cx + cy * cy <= r2)
                t = np.where(on_cap & (t_cap < t), t_cap, t)
        return t

    def local(self, points) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) - (self.xy[0], self.xy[1], 0.0)

    def normal(self, points) -> np.ndarray:
        p = self.local(points)
        radial = np.hypot(p[..., 0], p[..., 1])
        on_side = radial > self.radius * (1 - 1e-5)
        up = np.where(p[..., 2] > 0.5 * (self.z0 + self.z1), 1.0, -1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            n = np.stack([p[..., 0] / radial, p[..., 1] / radial, np.zeros_like(radial)], axis=-1)
        cap = np.stack([np.zeros_like(up), np.zeros_like(up), up], axis=-1)
        return np.where(on_side[..., None], n, cap)

    def inside(self, points) -> np.ndarray:
        p = self.local(points)
        return (p[..., 0] ** 2 + p[..., 1] ** 2 <= self.radius ** 2) & (p[..., 2] >= self.z0) & (p[..., 2] <= self.z1)


@dataclass(frozen=True)
class Sphere:
    """A solid ball: centre (3,), radius."""

    centre: tuple[float, float, float]
    radius: float

    @property
    def bounds(self):
        r = self.radius
        return self.centre, (r, r, r), 0.0

    def intersect(self, origin, dirs) -> np.ndarray:
        ox, oy, oz = (float(v) for v in np.asarray(origin, dtype=np.float64) - self.centre)
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            a = dx * dx + dy * dy + dz * dz
            tc = -(ox * dx + oy * dy + oz * dz) / a
            px, py, pz = ox + tc * dx, oy + tc * dy, oz + tc * dz
            t = tc - np.sqrt((self.radius ** 2 - (px * px + py * py + pz * pz)) / a)
        return np.where(t > 0, t, np.inf)

    def local(self, points) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) - self.centre

    def normal(self, points) -> np.ndarray:
        return self.local(points) / self.radius

    def inside(self, points) -> np.ndarray:
        return (self.local(points) ** 2).sum(axis=-1) <= self.radius ** 2


@dataclass(frozen=True)
class Ground:
    """The ground plane z = 0, seen from above."""

    bounds = None  # unbounded: every ray is tested against it

    def intersect(self, origin, dirs) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -float(origin[2]) / dirs[..., 2]
        return np.where(t > 0, t, np.inf)

    def local(self, points) -> np.ndarray:
        return np.asarray(points, dtype=np.float64)

    def normal(self, points) -> np.ndarray:
        n = np.zeros(np.shape(points), dtype=np.float64)
        n[..., 2] = 1.0
        return n

    def inside(self, points) -> np.ndarray:
        return np.zeros(np.shape(points)[:-1], dtype=bool)
