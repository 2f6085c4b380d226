"""Procedural layout of a scene's world along its road: annotated actors, buildings, trees, poles and hedges.

Objects are laid out in lines parallel to the road (a lateral offset d each), one after another along s with random
gaps. Every object of a line moves at the line's speed, so objects of one line never catch up with each other, and
the lines' lateral extents are disjoint, so no two objects ever overlap (see road.py for the cross-section):

    ego lane      d = -1.75   vehicles at the ego's speed, never within 14 m of it
    lanes         d = -5.25 (with the ego, maybe stopped), +1.75 and +5.25 (oncoming)
    shoulders     d = +-8.75  parked vehicles, barriers, cones, standing cycles
    sidewalks     d = +-11.25, +-12.75  pedestrians and cyclists, walking or standing
    verges        13.5 < |d| < 20: trees, poles and hedges
    buildings     |d| >= 21
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sqs.data.synthetic import road as roads
from sqs.data.synthetic.classes import LABELS, OBJECTS
from sqs.data.synthetic.shading import Material
from sqs.data.synthetic.shapes import Box, Cylinder, Ground, Sphere

ACTOR_RANGE = 100.0  # metres around the ego's path that actors populate (annotations reach 60 m)
STATIC_RANGE = 160.0  # metres around the ego's path that buildings and trees populate
EGO_CLEARANCE = 14.0  # metres of free lane ahead of and behind the ego
SIZE_JITTER = 0.08  # relative, per dimension

LANE_CLASSES = {"vehicle.car": 0.62, "vehicle.truck": 0.13, "vehicle.bus.rigid": 0.09, "vehicle.motorcycle": 0.08,
                "vehicle.construction": 0.03, "vehicle.bicycle": 0.05}
SHOULDER_CLASSES = {"vehicle.car": 0.36, "vehicle.trailer": 0.10, "vehicle.construction": 0.08,
                    "movable_object.barrier": 0.16, "movable_object.trafficcone": 0.16, "vehicle.motorcycle": 0.07,
                    "vehicle.bicycle": 0.07}
SIDEWALK_CLASSES = {"human.pedestrian.adult": 0.85, "vehicle.bicycle": 0.15}

VEHICLE_PAINT = [(0.85, 0.85, 0.86), (0.08, 0.08, 0.09), (0.55, 0.56, 0.58), (0.62, 0.08, 0.07),
                 (0.10, 0.22, 0.55), (0.32, 0.33, 0.35), (0.80, 0.65, 0.15), (0.12, 0.38, 0.20)]
FACADES = [(0.78, 0.72, 0.62), (0.62, 0.62, 0.64), (0.58, 0.30, 0.22), (0.88, 0.87, 0.84), (0.45, 0.40, 0.36)]


@dataclass(frozen=True)
class Actor:
    """An annotated object: a box of a nuScenes category, `s0` metres along the road at time 0, moving along it.

    `size` (w, l, h) metres; `d` lateral offset; `speed` m/s along +s (negative: against the ego); `yaw_offset`
    radians from the road's heading; `parked`: off the traffic lanes.
    """

    category: str
    size: tuple[float, float, float]
    s0: float
    d: float
    speed: float
    yaw_offset: float
    parked: bool
    material: Material

    @property
    def label(self) -> int:
        return OBJECTS[self.category][0]

    def box(self, road: roads.Road, t: float) -> Box:
        """The actor's box in the global frame at `t` seconds, resting on the ground."""
        s = self.s0 + self.speed * t
        x, y = road.to_global(s, self.d)
        w, l, h = self.size
        return Box((float(x), float(y), 0.5 * h), (0.5 * l, 0.5 * w, 0.5 * h),
                   float(road.heading(s) + self.yaw_offset))


@dataclass
class World:
    """Everything in a scene: the road (the ground), static shapes with their materials, and the actors."""

    road: roads.Road
    statics: list[tuple[object, Material]]
    actors: list[Actor]
    ground_salt: int

    def shapes_at(self, t: float) -> tuple[list, list, np.ndarray]:
        """The world frozen at `t` seconds: (shapes, materials, actor index per shape or -1).

        Shape 0 is the ground (its material is None: the road decides its look); statics follow, then the actors.
        """
        shapes = [Ground()] + [s for s, _ in self.statics] + [a.box(self.road, t) for a in self.actors]
        materials = [None] + [m for _, m in self.statics] + [a.material for a in self.actors]
        actor = np.full(len(shapes), -1, dtype=np.int64)
        actor[1 + len(self.statics):] = np.arange(len(self.actors))
        return shapes, materials, actor


def _jitter(rng, size):
    return tuple(float(v) for v in np.asarray(size) * rng.uniform(1 - SIZE_JITTER, 1 + SIZE_JITTER, 3))


def new_salt(rng) -> int:
    return int(rng.integers(1, 2**30))


def _actor_material(rng, category: str) -> Material:
    label = OBJECTS[category][0]
    if category == "movable_object.trafficcone":
        return Material(label, (0.95, 0.42, 0.05), (0.92, 0.92, 0.90), "stripes", 0.18, 110.0, new_salt(rng))
    if category == "movable_object.barrier":
        return Material(label, (0.85, 0.12, 0.10), (0.93, 0.93, 0.93), "checker", 0.45, 70.0, new_salt(rng))
    if category == "human.pedestrian.adult":
        top, bottom = rng.uniform(0.1, 0.9, 3), rng.uniform(0.05, 0.5, 3)
        return Material(label, tuple(top), tuple(bottom), "stripes", float(rng.uniform(0.2, 0.45)), 35.0,
                        new_salt(rng))
    paint = np.asarray(VEHICLE_PAINT[rng.integers(len(VEHICLE_PAINT))])
    trim = paint * rng.uniform(0.35, 0.7) if rng.random() < 0.7 else rng.uniform(0.1, 0.9, 3)
    pattern = str(rng.choice(["stripes", "checker", "noise"]))
    return Material(label, tuple(paint), tuple(trim), pattern, float(rng.uniform(0.25, 0.9)),
                    float(rng.uniform(20.0, 45.0)), new_salt(rng))


def _line(rng, s_lo: float, s_hi: float, gap: tuple[float, float], make) -> list:
    """Items one after another along s in [s_lo, s_hi]: `make(s_start)` returns (item, its extent along s)."""
    items = []
    s = s_lo + rng.uniform(0, gap[1])
    while s < s_hi:
        item, extent = make(s)
        items.append(item)
        s += extent + rng.uniform(*gap)
    return items


def _choose(rng, weights: dict) -> str:
    names = list(weights)
    p = np.asarray([weights[n] for n in names])
    return names[rng.choice(len(names), p=p / p.sum())]


def _actor_line(rng, d: float, speed: float, classes: dict, parked: bool, span: tuple[float, float],
                gap: tuple[float, float]) -> list[Actor]:
    """Actors along one line; `span` is the s range the ego sees at some time, which the line covers over time."""
    def make(s):
        category = _choose(rng, classes)
        w, l, h = _jitter(rng, OBJECTS[category][1])
        if category in ("movable_object.trafficcone", "human.pedestrian.adult") and speed == 0:
            yaw = float(rng.uniform(-np.pi, np.pi))
        elif category == "movable_object.barrier":
            yaw = float(np.pi / 2 + rng.uniform(-0.05, 0.05))
        elif parked:
            # Either way round, slightly askew; the lateral wobble stays under 0.2 m.
            yaw = float(rng.choice([0.0, np.pi]) + rng.uniform(-0.2, 0.2) / l)
        else:
            yaw = 0.0 if speed >= 0 else float(np.pi)
        extent = abs(l * np.cos(yaw)) + abs(w * np.sin(yaw))
        actor = Actor(category, (w, l, h), s + 0.5 * extent, d, speed, yaw, parked, _actor_material(rng, category))
        return actor, extent

    return _line(rng, span[0], span[1], gap, make)


def _actor_span(ego_speed: float, duration: float, speed: float) -> tuple[float, float]:
    """The s range at time 0 from which a line moving at `speed` passes within ACTOR_RANGE of the ego."""
    ends = (ego_speed - speed) * duration
    return min(0.0, ends) - ACTOR_RANGE, max(0.0, ends) + ACTOR_RANGE


def make_actors(rng: np.random.Generator, ego_speed: float, duration: float) -> list[Actor]:
    """Traffic, parked objects and pedestrians along the road, for an ego moving at `ego_speed` for `duration` s."""
    actors = []

    def line(d, speed, classes, parked, gap):
        actors.extend(_actor_line(rng, d, speed, classes, parked, _actor_span(ego_speed, duration, speed), gap))

    ego_lane = _actor_line(rng, roads.EGO_LANE, ego_speed, LANE_CLASSES, False,
                           _actor_span(ego_speed, duration, ego_speed), (10.0, 40.0))
    actors.extend(a for a in ego_lane if abs(a.s0) > EGO_CLEARANCE + 0.5 * a.size[1])
    line(-5.25, 0.0 if rng.random() < 0.2 else ego_speed * rng.uniform(0.5, 1.3), LANE_CLASSES, False, (6.0, 30.0))
    for d in (1.75, 5.25):
        line(d, -rng.uniform(4.0, 12.0), LANE_CLASSES, False, (6.0, 35.0))
    for side in (-1.0, 1.0):
        line(side * 8.75, 0.0, SHOULDER_CLASSES, True, (2.0, 18.0))
        for d in (11.25, 12.75):
            speed = 0.0 if rng.random() < 0.3 else float(rng.choice([-1, 1]) * rng.uniform(0.8, 1.6))
            line(side * d, speed, SIDEWALK_CLASSES, False, (4.0, 30.0))
    return actors


def _along(road: roads.Road, length: float, d_far: float) -> float:
    """Arc length of the centreline that an object `length` metres long reaches over at offset `d_far`.

    On the inside of the curve a metre of centreline is shorter than a metre (1 - curvature * d of it), so an
    object there spans more of the centreline than its own length.
    """
    return length / min(1.0, 1.0 - road.curvature * d_far)


def _verge_item(rng, s: float, side: float, road: roads.Road):
    """A tree (trunk + crown), a pole or a hedge starting at arc length `s` on one side."""
    kind = _choose(rng, {"tree": 0.55, "pole": 0.2, "hedge": 0.25})
    green = Material(LABELS["vegetation"], (0.16, 0.34, 0.10), (0.30, 0.42, 0.14), "noise", 0.25, 18.0, new_salt(rng))
    if kind == "tree":
        crown = float(rng.uniform(1.2, 2.2))
        trunk_r, trunk_h = float(rng.uniform(0.2, 0.3)), float(rng.uniform(2.5, 3.5))
        d = side * (roads.SIDEWALK_OUT + crown + rng.uniform(0.3, 1.5))
        extent = _along(road, 2 * crown, d + side * crown)
        x, y = (float(v) for v in road.to_global(s + 0.5 * extent, d))
        bark = Material(LABELS["vegetation"], (0.30, 0.22, 0.14), (0.22, 0.16, 0.10), "noise", 0.1, 25.0, new_salt(rng))
        shapes = [(Cylinder((x, y), trunk_r, 0.0, trunk_h), bark),
                  (Sphere((x, y, trunk_h + 0.6 * crown), crown), green)]
        return shapes, extent
    if kind == "pole":
        x, y = (float(v) for v in road.to_global(s + 0.2, side * 13.9))
        metal = Material(LABELS["manmade"], (0.55, 0.56, 0.58), (0.40, 0.41, 0.43), "stripes", 0.5, 50.0, new_salt(rng))
        return [(Cylinder((x, y), 0.2, 0.0, float(rng.uniform(5.0, 8.0))), metal)], 0.4
    length, width, height = rng.uniform(3.0, 8.0), rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.4)
    d = side * (roads.SIDEWALK_OUT + 0.5 * width + rng.uniform(0.3, 1.0))
    extent = _along(road, length, d + side * 0.5 * width)
    return [(_upright_box(road, s + 0.5 * extent, d, length, width, height), green)], extent


def _building(rng, s: float, side: float, road: roads.Road):
    """A building of 6 to 30 m with windows, its facade 21 to 29 m from the centreline, starting at arc length `s`."""
    length, depth, height = rng.uniform(8.0, 30.0), rng.uniform(8.0, 20.0), rng.uniform(6.0, 30.0)
    setback = 21.0 + rng.uniform(0.0, 8.0)
    extent = _along(road, length, side * (setback + depth))
    wall = np.asarray(FACADES[rng.integers(len(FACADES))]) * rng.uniform(0.85, 1.1)
    glass = (0.16, 0.20, 0.26)
    material = Material(LABELS["manmade"], tuple(np.clip(wall, 0, 1)), glass, "windows", float(rng.uniform(2.5, 4.0)),
                        40.0, new_salt(rng))
    box = _upright_box(road, s + 0.5 * extent, side * (setback + 0.5 * depth), length, depth, height)
    return [(box, material)], extent


def _upright_box(road: roads.Road, s: float, d: float, length: float, width: float, height: float) -> Box:
    """A box on the ground centred at road coordinates (s, d), its length along the road."""
    x, y = road.to_global(s, d)
    return Box((float(x), float(y), 0.5 * height), (0.5 * length, 0.5 * width, 0.5 * height), float(road.heading(s)))


def make_statics(rng: np.random.Generator, road: roads.Road, path_length: float) -> list[tuple[object, Material]]:
    """Verges (trees, poles, hedges) and buildings on both sides over the ego's path +- STATIC_RANGE."""
    lo, hi = -STATIC_RANGE, path_length + STATIC_RANGE
    statics = []
    for side in (-1.0, 1.0):
        for items in _line(rng, lo, hi, (1.0, 8.0), lambda s: _verge_item(rng, s, side, road)):
            statics.extend(items)
        for items in _line(rng, lo, hi, (2.0, 12.0), lambda s: _building(rng, s, side, road)):
            statics.extend(items)
    return statics
