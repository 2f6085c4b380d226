"""The road of a synthetic scene: a circular arc on the ground plane, its cross-section and its markings.

The global frame is nuScenes' map frame: x, y on the ground, z up, the ground is the plane z = 0. A point of the
ground is addressed in road coordinates: `s`, metres of arc length along the centreline from the road's start, and
`d`, metres of lateral offset, positive to the left of the travel direction (the ego drives towards +s on the right,
d < 0). The cross-section is symmetric in d; the classic world's (CLASSIC) is

    |d| <  7.0   driveable_surface  four 3.5 m lanes, lane centres at +-1.75 and +-5.25
    |d| < 10.5   other_flat         a shoulder where vehicles park and barriers stand
    |d| < 13.5   sidewalk           pedestrians walk here
    beyond       terrain            trees, poles and hedges, then buildings from |d| = 21 m on

and the varied world draws the lane count and width and the widths of shoulder and sidewalk per scene
(sqs/data/synthetic/worlds.py); a width of 0 leaves that band out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from sqs.data.synthetic.classes import LABELS

# Paint, as intervals of |d| (metres) relative to the bands: the yellow double centre line, the dashed white lane
# dividers (around each lane boundary), the solid edges (inside the road's edge).
YELLOW_LINES = ((0.10, 0.25),)
DIVIDER_HALF = 0.08
EDGE_INSIDE = (0.25, 0.10)
DASH_ON, DASH_PERIOD = 3.0, 9.0


@dataclass(frozen=True)
class CrossSection:
    """The bands of the road across it, the same on both sides: `lanes` lanes per direction of `lane_width`,
    then a shoulder, then a sidewalk (widths in metres, 0 = none), terrain beyond."""

    lanes: int = 2
    lane_width: float = 3.5
    shoulder: float = 3.5
    sidewalk: float = 3.0

    @property
    def road_half(self) -> float:
        """|d| where the driveable surface ends."""
        return self.lanes * self.lane_width

    @property
    def shoulder_out(self) -> float:
        return self.road_half + self.shoulder

    @property
    def sidewalk_out(self) -> float:
        """|d| where the sidewalk ends and terrain begins."""
        return self.shoulder_out + self.sidewalk

    def lane_centres(self) -> tuple[float, ...]:
        """|d| of the lane centres of one direction, the innermost first."""
        return tuple((n + 0.5) * self.lane_width for n in range(self.lanes))

    def ground_label(self, d) -> np.ndarray:
        """SurroundOcc label of the ground at lateral offset `d` (any shape): 11, 12, 13 or 14 (int64)."""
        a = np.abs(np.asarray(d))
        label = np.full(a.shape, LABELS["terrain"], dtype=np.int64)
        label[a < self.sidewalk_out] = LABELS["sidewalk"]
        label[a < self.shoulder_out] = LABELS["other_flat"]
        label[a < self.road_half] = LABELS["driveable_surface"]
        return label

    def paint(self, s, d) -> tuple[np.ndarray, np.ndarray]:
        """Lane markings at road coordinates (m,): (white, yellow) boolean masks."""
        a = np.abs(d)

        def within(intervals):
            mask = np.zeros(a.shape, dtype=bool)
            for lo, hi in intervals:
                mask |= (a >= lo) & (a < hi)
            return mask

        dividers = [(n * self.lane_width - DIVIDER_HALF, n * self.lane_width + DIVIDER_HALF)
                    for n in range(1, self.lanes)]
        edges = ((self.road_half - EDGE_INSIDE[0], self.road_half - EDGE_INSIDE[1]),)
        dashed = within(dividers) & (np.mod(s, DASH_PERIOD) < DASH_ON)
        return dashed | within(edges), within(YELLOW_LINES)


CLASSIC = CrossSection()


@dataclass(frozen=True)
class Road:
    """A circular arc: its start point and heading in the global frame and a signed curvature (1/m, + turns left),
    with its cross-section.

    The curvature is never 0 (a curve of a radius of kilometres stands in for a straight road).
    """

    start_xy: tuple[float, float]
    start_heading: float
    curvature: float
    section: CrossSection = field(default=CLASSIC)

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


def drivable_mask(road: Road, s_range: tuple[float, float], resolution: float = 0.1) -> np.ndarray:
    """The devkit's map mask of the road: (rows, cols) uint8, 255 on the road (|d| < road_half), 0 elsewhere.

    Pixel (row, col) holds global x = col * resolution, y = (rows - row) * resolution, as the devkit's
    `MapMask.to_pixel_coords` reads it (origin at global (0, 0), y up). The road band between `s_range` is drawn as
    a polygon of 1 m chords (their sagitta is under a millimetre). The road must lie at positive global coordinates.
    """
    s = np.linspace(*s_range, max(2, int(np.ceil(s_range[1] - s_range[0])) + 1))
    half = road.section.road_half
    outline = np.concatenate([road.to_global(s, -half), road.to_global(s[::-1], half)])
    if (outline < 0).any():
        raise ValueError(f"road band reaches negative global coordinates {outline.min(axis=0)}; "
                         "the map mask needs >= 0")
    cols, rows = (np.ceil(outline.max(axis=0) / resolution) + 2).astype(int)
    pixels = np.stack([outline[:, 0] / resolution, rows - outline[:, 1] / resolution], axis=1)
    mask = np.zeros((rows, cols), dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(pixels * 16).astype(np.int32)], 255, lineType=cv2.LINE_8, shift=4)
    return mask
