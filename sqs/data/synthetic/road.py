"""The road of a synthetic scene: a circular arc on the ground plane, its cross-section and its markings.

The global frame is nuScenes' map frame: x, y on the ground, z up, the ground is the plane z = 0. A point of the
ground is addressed in road coordinates: `s`, metres of arc length along the centreline from the road's start, and
`d`, metres of lateral offset, positive to the left of the travel direction (the ego drives towards +s on the right,
d < 0). The cross-section is symmetric in d:

    |d| <  7.0   driveable_surface  four 3.5 m lanes, lane centres at +-1.75 and +-5.25
    |d| < 10.5   other_flat         a shoulder where vehicles park and barriers stand
    |d| < 13.5   sidewalk           pedestrians walk here
    beyond       terrain            trees, poles and hedges, then buildings from |d| = 21 m on
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sqs.data.synthetic.classes import LABELS

LANE_WIDTH = 3.5
ROAD_HALF = 7.0
SHOULDER_OUT = 10.5
SIDEWALK_OUT = 13.5

# Lane centres: d < 0 runs with the ego (+s), d > 0 against it.
LANES = (-5.25, -1.75, 1.75, 5.25)
EGO_LANE = -1.75

# Paint, as intervals of |d| (metres): the yellow double centre line, the dashed white lane dividers, the solid edges.
YELLOW_LINES = ((0.10, 0.25),)
DASHED_LINES = ((3.42, 3.58),)
EDGE_LINES = ((6.75, 6.90),)
DASH_ON, DASH_PERIOD = 3.0, 9.0


@dataclass(frozen=True)
class Road:
    """A circular arc: its start point and heading in the global frame and a signed curvature (1/m, + turns left).

    The curvature is never 0 (a gentle curve of radius >= 150 m stands in for a straight road).
    """

    start_xy: tuple[float, float]
    start_heading: float
    curvature: float

    @property
    def radius(self) -> float:
        """Signed radius 1/curvature (metres); the centre of the arc lies at `radius` along the start's left normal."""
        return 1.0 / self.curvature

    @property
    def centre(self) -> np.ndarray:
        """(2,) the arc's centre in the global frame."""
        h = self.start_heading
        return np.asarray(self.start_xy) + self.radius * np.array([-np.sin(h), np.cos(h)])

    def heading(self, s) -> np.ndarray:
        """Travel direction (radians, global yaw) at arc length `s` (any shape)."""
        return self.start_heading + self.curvature * np.asarray(s, dtype=np.float64)

    def to_global(self, s, d) -> np.ndarray:
        """Road coordinates (any broadcastable shapes, metres) -> global xy (..., 2)."""
        h = self.heading(s)
        left = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        return self.centre - (self.radius - np.asarray(d, dtype=np.float64))[..., None] * left

    def to_road(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Global x, y (same shapes) -> (s, d), metres, in their dtype (float32 or float64).

        Valid within half a circle of the start.
        """
        x, y = np.asarray(x), np.asarray(y)
        dtype = x.dtype if x.dtype in (np.float32, np.float64) else np.float64
        cx, cy = (float(v) for v in self.centre)
        vx, vy = x.astype(dtype, copy=False) - cx, y.astype(dtype, copy=False) - cy
        r = np.hypot(vx, vy)
        sign = float(np.sign(self.curvature))
        d = self.radius - sign * r
        # The unit vector from the centre to the point is -left(h) * sign; solve it for the heading h.
        h = np.arctan2(sign * vx, -sign * vy)
        dh = np.mod(h - self.start_heading + np.pi, 2 * np.pi) - np.pi
        return dh / self.curvature, d


def ground_label(d) -> np.ndarray:
    """SurroundOcc label of the ground at lateral offset `d` (any shape): 11, 12, 13 or 14 (int64)."""
    a = np.abs(np.asarray(d))
    label = np.full(a.shape, LABELS["terrain"], dtype=np.int64)
    label[a < SIDEWALK_OUT] = LABELS["sidewalk"]
    label[a < SHOULDER_OUT] = LABELS["other_flat"]
    label[a < ROAD_HALF] = LABELS["driveable_surface"]
    return label


def paint(s, d) -> tuple[np.ndarray, np.ndarray]:
    """Lane markings at road coordinates (m,): (white, yellow) boolean masks."""
    a = np.abs(d)

    def within(intervals):
        mask = np.zeros(a.shape, dtype=bool)
        for lo, hi in intervals:
            mask |= (a >= lo) & (a < hi)
        return mask

    dashed = within(DASHED_LINES) & (np.mod(s, DASH_PERIOD) < DASH_ON)
    return dashed | within(EDGE_LINES), within(YELLOW_LINES)


def drivable_mask(road: Road, s_range: tuple[float, float], resolution: float = 0.1) -> np.ndarray:
    """The devkit's map mask of the road: (rows, cols) uint8, 255 on the road (|d| < ROAD_HALF), 0 elsewhere.

    Pixel (row, col) holds global x = col * resolution, y = (rows - row) * resolution, as the devkit's
    `MapMask.to_pixel_coords` reads it (origin at global (0, 0), y up). The road band between `s_range` is drawn as
    a polygon of 1 m chords (their sagitta is under a millimetre). The road must lie at positive global coordinates.
    """
    s = np.linspace(*s_range, max(2, int(np.ceil(s_range[1] - s_range[0])) + 1))
    outline = np.concatenate([road.to_global(s, -ROAD_HALF), road.to_global(s[::-1], ROAD_HALF)])
    if (outline < 0).any():
        raise ValueError(f"road band reaches negative global coordinates {outline.min(axis=0)}; "
                         "the map mask needs >= 0")
    cols, rows = (np.ceil(outline.max(axis=0) / resolution) + 2).astype(int)
    pixels = np.stack([outline[:, 0] / resolution, rows - outline[:, 1] / resolution], axis=1)
    mask = np.zeros((rows, cols), dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(pixels * 16).astype(np.int32)], 255, lineType=cv2.LINE_8, shift=4)
    return mask
