"""Procedural layout of a scene's world along its road: annotated actors, buildings, trees, poles and hedges.

Objects are laid out in lines parallel to the road (a lateral offset d each), one after another along s with random
gaps. Every object of a line moves at the line's speed, so objects of one line never catch up with each other, and
each line has a band of the cross-section of its own that its objects fit across (`fits`), so no two objects ever
overlap (see road.py for the cross-section, worlds.py for what a street plan varies). In the classic street:

    ego lane      d = -1.75   vehicles at the ego's speed, never within 14 m of it
    lanes         d = -5.25 (with the ego, maybe stopped), +1.75 and +5.25 (oncoming)
    shoulders     d = +-8.75  parked vehicles, barriers, cones, standing cycles
    sidewalks     d = +-11.25, +-12.75  pedestrians and cyclists, walking or standing
    verges        13.5 < |d| < 20: trees, poles and hedges
    buildings     |d| >= 21

In general: one line per lane centre (the ego's lane, the others of its direction, the oncoming ones), one per
shoulder at its middle, one per 1.5 m of sidewalk, the verge within VERGE_WIDTH beyond the sidewalk, buildings
beyond the side's nearest facade.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sqs.data.synthetic import road as roads
from sqs.data.synthetic.classes import LABELS, OBJECTS
from sqs.data.synthetic.shading import Material
from sqs.data.synthetic.shapes import Box, Cylinder, Ground, Sphere
from sqs.data.synthetic.worlds import CLASSIC_PLAN, Side, StreetPlan

ACTOR_RANGE = 100.0  # metres around the ego's path that actors populate (annotations reach 60 m)
STATIC_RANGE = 160.0  # metres around the ego's path that buildings and trees populate
EGO_CLEARANCE = 14.0  # metres of free lane ahead of and behind the ego
SIZE_JITTER = 0.08  # relative, per dimension
WALK_LINE = 1.5  # metres of sidewalk per line of pedestrians and cyclists
POLE_OFFSET = 0.4  # metres beyond the sidewalk that poles stand
PARKED_WOBBLE = 0.2  # metres: how far a parked vehicle's askew yaw reaches across, both sides together
BARRIER_ASKEW = 0.05  # radians: a barrier's yaw off square to the road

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
    """Everything in a scene: the road (the ground), static shapes with their materials, and the actors.

    `screens` are the buildings, each with its side of the road (-1 right, +1 left): what hides the ground
    behind it from the road (occupancy_labels.py).
    """

    road: roads.Road
    statics: list[tuple[object, Material]]
    actors: list[Actor]
    ground_salt: int
    screens: list[tuple[Box, float]] = field(default_factory=list)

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


def fits(category: str, band: float, parked: bool, standing: bool) -> bool:
    """Whether every actor of `category` a line makes stays within a band `band` metres wide across the road.

    The widest it can be across: its width, grown by SIZE_JITTER; a parked vehicle's askew yaw adds
    PARKED_WOBBLE; a standing cone or pedestrian may face any way (its diagonal); a barrier stands across, its
    length across and BARRIER_ASKEW of its width.
    """
    w, l, _ = OBJECTS[category][1]
    if standing and category in ("movable_object.trafficcone", "human.pedestrian.adult"):
        across = float(np.hypot(w, l))
    elif category == "movable_object.barrier":
        across = l + w * np.sin(BARRIER_ASKEW)
    else:
        across = w + (PARKED_WOBBLE if parked else 0.0)
    return across * (1 + SIZE_JITTER) <= band


def _actor_line(rng, d: float, speed: float, classes: dict, parked: bool, span: tuple[float, float],
                gap: tuple[float, float]) -> list[Actor]:
    """Actors along one line; `span` is the s range the ego sees at some time, which the line covers over time."""
    def make(s):
        category = _choose(rng, classes)
        w, l, h = _jitter(rng, OBJECTS[category][1])
        if category in ("movable_object.trafficcone", "human.pedestrian.adult") and speed == 0:
            yaw = float(rng.uniform(-np.pi, np.pi))
        elif category == "movable_object.barrier":
            yaw = float(np.pi / 2 + rng.uniform(-BARRIER_ASKEW, BARRIER_ASKEW))
        elif parked:
            # Either way round, slightly askew; the lateral wobble stays under PARKED_WOBBLE.
            yaw = float(rng.choice([0.0, np.pi]) + rng.uniform(-PARKED_WOBBLE, PARKED_WOBBLE) / l)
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


def make_actors(rng: np.random.Generator, ego_speed: float, duration: float,
                plan: StreetPlan = CLASSIC_PLAN) -> list[Actor]:
    """Traffic, parked objects and pedestrians along the road, for an ego moving at `ego_speed` for `duration` s."""
    actors = []
    section, gaps = plan.section, plan.gaps

    def line(d, speed, classes, parked, gap, band):
        classes = {c: w for c, w in classes.items() if fits(c, band, parked, speed == 0)}
        if classes:
            actors.extend(_actor_line(rng, d, speed, classes, parked, _actor_span(ego_speed, duration, speed), gap))

    lanes = section.lane_centres()
    ego_classes = {c: w for c, w in plan.lane_classes.items() if fits(c, section.lane_width, False, False)}
    ego_lane = _actor_line(rng, plan.ego_lane, ego_speed, ego_classes, False,
                           _actor_span(ego_speed, duration, ego_speed), gaps["ego_lane"])
    actors.extend(a for a in ego_lane if abs(a.s0) > EGO_CLEARANCE + 0.5 * a.size[1])
    for d in (-c for c in lanes if -c != plan.ego_lane):
        line(d, 0.0 if rng.random() < 0.2 else ego_speed * rng.uniform(0.5, 1.3), plan.lane_classes, False,
             gaps["lane"], section.lane_width)
    for d in lanes:
        line(d, -rng.uniform(4.0, 12.0), plan.lane_classes, False, gaps["oncoming"], section.lane_width)
    walks = [section.shoulder_out + (n + 0.5) * WALK_LINE for n in range(int(section.sidewalk // WALK_LINE))]
    for side in (-1.0, 1.0):
        if gaps["shoulder"] is not None and section.shoulder > 0:
            line(side * (section.road_half + 0.5 * section.shoulder), 0.0, plan.shoulder_classes, True,
                 gaps["shoulder"], section.shoulder)
        for d in walks:
            speed = 0.0 if rng.random() < 0.3 else float(rng.choice([-1, 1]) * rng.uniform(0.8, 1.6))
            line(side * d, speed, plan.sidewalk_classes, False, gaps["sidewalk"], WALK_LINE)
    return actors


def _along(road: roads.Road, length: float, d_far: float) -> float:
    """Arc length of the centreline that an object `length` metres long reaches over at offset `d_far`.

    On the inside of the curve a metre of centreline is shorter than a metre (1 - curvature * d of it), so an
    object there spans more of the centreline than its own length.
    """
    return length / min(1.0, 1.0 - road.curvature * d_far)


def _verge_item(rng, s: float, side: float, road: roads.Road, kinds: dict):
    """A tree (trunk + crown), a pole or a hedge starting at arc length `s` on one side."""
    kind = _choose(rng, kinds)
    out = road.section.sidewalk_out
    green = Material(LABELS["vegetation"], (0.16, 0.34, 0.10), (0.30, 0.42, 0.14), "noise", 0.25, 18.0, new_salt(rng))
    if kind == "tree":
        crown = float(rng.uniform(1.2, 2.2))
        trunk_r, trunk_h = float(rng.uniform(0.2, 0.3)), float(rng.uniform(2.5, 3.5))
        d = side * (out + crown + rng.uniform(0.3, 1.5))
        extent = _along(road, 2 * crown, d + side * crown)
        x, y = (float(v) for v in road.to_global(s + 0.5 * extent, d))
        bark = Material(LABELS["vegetation"], (0.30, 0.22, 0.14), (0.22, 0.16, 0.10), "noise", 0.1, 25.0, new_salt(rng))
        shapes = [(Cylinder((x, y), trunk_r, 0.0, trunk_h), bark),
                  (Sphere((x, y, trunk_h + 0.6 * crown), crown), green)]
        return shapes, extent
    if kind == "pole":
        x, y = (float(v) for v in road.to_global(s + 0.2, side * (out + POLE_OFFSET)))
        metal = Material(LABELS["manmade"], (0.55, 0.56, 0.58), (0.40, 0.41, 0.43), "stripes", 0.5, 50.0, new_salt(rng))
        return [(Cylinder((x, y), 0.2, 0.0, float(rng.uniform(5.0, 8.0))), metal)], 0.4
    length, width, height = rng.uniform(3.0, 8.0), rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.4)
    d = side * (out + 0.5 * width + rng.uniform(0.3, 1.0))
    extent = _along(road, length, d + side * 0.5 * width)
    return [(_upright_box(road, s + 0.5 * extent, d, length, width, height), green)], extent


def _building(rng, s: float, side: float, road: roads.Road, plan: Side):
    """A building with windows starting at arc length `s`, of the side's sizes, its facade at the side's
    distance from the centreline (classic: 6 to 30 m tall, the facade 21 to 29 m out)."""
    length, depth, height = rng.uniform(*plan.length), rng.uniform(*plan.depth), rng.uniform(*plan.height)
    setback = plan.facade[0] + rng.uniform(0.0, plan.facade[1])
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


def make_statics(rng: np.random.Generator, road: roads.Road, path_length: float, plan: StreetPlan = CLASSIC_PLAN):
    """Verges (trees, poles, hedges) and buildings on both sides over the ego's path +- STATIC_RANGE: (statics
    as (shape, material) pairs, screens: the buildings with their side, as World keeps them)."""
    lo, hi = -STATIC_RANGE, path_length + STATIC_RANGE
    statics, screens = [], []
    for side, plan_side in zip((-1.0, 1.0), plan.sides):
        if plan_side.verge_gap is not None:
            verge = _line(rng, lo, hi, plan_side.verge_gap,
                          lambda s: _verge_item(rng, s, side, road, plan_side.verge_kinds))
            for items in verge:
                statics.extend(items)
        if plan_side.building_gap is not None:
            for items in _line(rng, lo, hi, plan_side.building_gap, lambda s: _building(rng, s, side, road, plan_side)):
                statics.extend(items)
                screens.extend((shape, side) for shape, _ in items)
    return statics, screens
