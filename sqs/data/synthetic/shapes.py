"""Analytic solids of the synthetic world, in the global frame (metres, z up), with exact ray intersection.

Every shape answers the same questions:
    intersect(origin, dirs)  ray parameter t of the first hit, inf where the ray misses;
    local(points, origin)    coordinates in the shape's own frame, for solid textures;
    normal(local)            outward unit normals (global frame) at surface points given in the shape's frame;
    inside(points)           which points lie in the solid (for voxelisation);
    bounds                   an oriented box around the shape (centre, half extents, yaw), for culling.

Vectors are stored channel-first, (3, ...): x, y, z are each contiguous, which keeps numpy's loops fast.
`origin` is (3,) float64; `dirs` (3, ...) in any float dtype and of any length: a hit is at origin + t * dir, so
directions with camera-space z = 1 give t = depth and unit directions give t = range. The arithmetic runs in the
dtype of `dirs`, relative to the origin, so float32 rays stay accurate to micrometres far from the global origin.
`local` likewise takes points (3, ...) relative to a global `origin` (default: global points) and keeps their dtype.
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


def _relative(points, anchor, origin):
    """(x, y, z) of points - anchor, for points (3, ...) given relative to `origin` (None: global), in their dtype."""
    offset = np.asarray(anchor, dtype=np.float64) - (0.0 if origin is None else np.asarray(origin, dtype=np.float64))
    return points[0] - float(offset[0]), points[1] - float(offset[1]), points[2] - float(offset[2])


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
        # Slabs: the ray is inside the box between the latest entry and the earliest exit over the three axes.
        o = np.asarray(origin, dtype=np.float64) - self.centre
        ox, oy = _rotate_in(o[0], o[1], self.yaw)
        dx, dy = _rotate_in(dirs[0], dirs[1], self.yaw)
        near = far = None
        with np.errstate(divide="ignore", invalid="ignore"):
            for o_k, d_k, h_k in ((ox, dx, self.half[0]), (oy, dy, self.half[1]), (o[2], dirs[2], self.half[2])):
                inv = np.divide(1.0, d_k, dtype=dirs.dtype)
                t1 = (-h_k - float(o_k)) * inv
                t2 = np.multiply(inv, h_k - float(o_k), out=inv)
                entry, leave = np.minimum(t1, t2), np.maximum(t1, t2, out=t1)
                if near is None:
                    near, far = entry, leave
                else:
                    np.maximum(near, entry, out=near)
                    np.minimum(far, leave, out=far)
        miss = near > far
        miss |= near <= 0
        near[miss] = np.inf
        return near

    def local(self, points, origin=None) -> np.ndarray:
        x, y, z = _relative(points, self.centre, origin)
        x, y = _rotate_in(x, y, self.yaw)
        return np.stack([x, y, z])

    def normal(self, p) -> np.ndarray:
        # The face hit is the axis where the point is furthest out relative to the half extent.
        scaled = np.abs(p) * np.array([1 / h for h in self.half], dtype=p.dtype).reshape((3,) + (1,) * (p.ndim - 1))
        axis = np.argmax(scaled, axis=0)
        side = np.sign(np.take_along_axis(p, axis[None], axis=0)[0])
        c, s = float(np.cos(self.yaw)), float(np.sin(self.yaw))
        faces = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=p.dtype)  # columns: local axes
        return faces[:, axis] * side

    def inside(self, points) -> np.ndarray:
        x, y, z = self.local(points)
        hx, hy, hz = self.half
        return (np.abs(x) <= hx) & (np.abs(y) <= hy) & (np.abs(z) <= hz)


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
        dx, dy, dz = dirs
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
        return t.astype(dirs.dtype, copy=False)

    def local(self, points, origin=None) -> np.ndarray:
        return np.stack(_relative(points, (self.xy[0], self.xy[1], 0.0), origin))

    def normal(self, p) -> np.ndarray:
        radial = np.hypot(p[0], p[1])
        on_side = radial > self.radius * (1 - 1e-5)
        with np.errstate(divide="ignore", invalid="ignore"):
            side = np.stack([p[0] / radial, p[1] / radial, np.zeros_like(radial)])
        up = np.where(p[2] > 0.5 * (self.z0 + self.z1), 1.0, -1.0).astype(p.dtype)
        cap = np.stack([np.zeros_like(up), np.zeros_like(up), up])
        return np.where(on_side, side, cap)

    def inside(self, points) -> np.ndarray:
        x, y, z = self.local(points)
        return (x * x + y * y <= self.radius ** 2) & (z >= self.z0) & (z <= self.z1)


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
        dx, dy, dz = dirs
        with np.errstate(divide="ignore", invalid="ignore"):
            a = dx * dx + dy * dy + dz * dz
            tc = -(ox * dx + oy * dy + oz * dz) / a
            px, py, pz = ox + tc * dx, oy + tc * dy, oz + tc * dz
            t = tc - np.sqrt((self.radius ** 2 - (px * px + py * py + pz * pz)) / a)
        return np.where(t > 0, t, np.inf).astype(dirs.dtype, copy=False)

    def local(self, points, origin=None) -> np.ndarray:
        return np.stack(_relative(points, self.centre, origin))

    def normal(self, p) -> np.ndarray:
        return p * (1.0 / self.radius)

    def inside(self, points) -> np.ndarray:
        x, y, z = self.local(points)
        return x * x + y * y + z * z <= self.radius ** 2


@dataclass(frozen=True)
class Ground:
    """The ground plane z = 0, seen from above."""

    bounds = None  # unbounded: every ray is tested against it

    def intersect(self, origin, dirs) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.divide(-float(origin[2]), dirs[2], dtype=dirs.dtype)
        t[~(t > 0)] = np.inf
        return t

    def local(self, points, origin=None) -> np.ndarray:
        return np.stack(_relative(points, (0.0, 0.0, 0.0), origin))

    def normal(self, p) -> np.ndarray:
        n = np.zeros_like(p)
        n[2] = 1.0
        return n

    def inside(self, points) -> np.ndarray:
        return np.zeros(np.shape(points)[1:], dtype=bool)
