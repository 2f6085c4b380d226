"""World presets: what a scene's street looks like, as `sqs synth --world` names it.

    plan = street_plan("varied", seed, index)     # a StreetPlan; layout.py and scene.py build the scene from it

"classic" is one street for every scene: four 3.5 m lanes, a 3.5 m shoulder and a 3 m sidewalk on each side,
a verge of trees, poles and hedges, then buildings 6-30 m tall with facades 21-29 m from the centreline on both
sides, one density of traffic, parked objects and pedestrians; its occupancy labels fill solids. It is the
world the project's recorded results were measured on, and the same seed gives the same bytes as before.

In it a per-voxel frequency prior fitted on a few training scenes scores about half of the val scene's
geometric IoU without looking at any image: the street is always in the same place (docs/synthetic.md has
the floors of both worlds). "varied" draws every scene's street, so that what is where has to be read from
the cameras:

- the road: 1-3 lanes per direction of 3.2-3.8 m, a shoulder of 2.4-3.8 m or none, a sidewalk of 1.5-5 m or
  none, a straight, gentle or tight curve, and the ego in any lane of its direction (so the street sits
  at a different lateral offset from the ego);
- each side on its own: a verge or none (and its density), buildings or none, their facades 0.3-15 m beyond
  the verge with a per-side spread of up to 10 m, gaps between them, lengths 6-40 m, depths 6-25 m,
  heights 3-40 m;
- traffic, parking and pedestrian densities (each line's gaps scaled by 0.4-4x; no parking on some
  streets) and per-scene class mixes (every class weight scaled by a log-normal factor);
- occupancy labels as SurroundOcc's are: surfaces, not filled interiors (occupancy_labels.py).

A plan comes from `numpy.random.default_rng([seed, index, PLAN_STREAM])`, a stream of its own, so it is
deterministic in (seed, scene index) and the classic world draws nothing from it. Everything a plan allows
keeps layout.py's guarantee that no two objects overlap: every line of actors is given a band of the
cross-section of its own, and only classes that fit across it (layout.py `fits`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sqs.data.synthetic.road import CLASSIC, CrossSection

WORLDS = ("classic", "varied")
PLAN_STREAM = 0x57EE7  # the third key of the plan's random stream, beside (seed, index)

# The classic street's class mixes (weights, normalised when drawn), per line of actors.
LANE_CLASSES = {"vehicle.car": 0.62, "vehicle.truck": 0.13, "vehicle.bus.rigid": 0.09, "vehicle.motorcycle": 0.08,
                "vehicle.construction": 0.03, "vehicle.bicycle": 0.05}
SHOULDER_CLASSES = {"vehicle.car": 0.36, "vehicle.trailer": 0.10, "vehicle.construction": 0.08,
                    "movable_object.barrier": 0.16, "movable_object.trafficcone": 0.16, "vehicle.motorcycle": 0.07,
                    "vehicle.bicycle": 0.07}
SIDEWALK_CLASSES = {"human.pedestrian.adult": 0.85, "vehicle.bicycle": 0.15}
VERGE_KINDS = {"tree": 0.55, "pole": 0.2, "hedge": 0.25}

# Metres between consecutive objects of a line, drawn uniformly in (lo, hi): the classic street's densities.
CLASSIC_GAPS = {"ego_lane": (10.0, 40.0), "lane": (6.0, 30.0), "oncoming": (6.0, 35.0), "shoulder": (2.0, 18.0),
                "sidewalk": (4.0, 30.0)}
VERGE_WIDTH = 6.5  # metres beyond the sidewalk that a verge takes (a tree reaches 5.9 m out)


@dataclass(frozen=True)
class Side:
    """What stands beyond the sidewalk on one side of the road. Distances are |d| metres from the centreline;
    a gap or range (lo, hi) is drawn uniformly; None: none of that kind on this side."""

    verge_gap: tuple[float, float] | None
    verge_kinds: dict
    building_gap: tuple[float, float] | None
    facade: tuple[float, float]  # the nearest facade's |d|, and how much further a facade may stand
    length: tuple[float, float]  # building sizes (metres): along the road, away from it, up
    depth: tuple[float, float]
    height: tuple[float, float]


@dataclass(frozen=True)
class StreetPlan:
    """One scene's street. `ego_lane` is the d of the ego's lane centre (< 0: it drives towards +s on the right);
    `radius` the range of curve radii (metres) drawn from before the scene's own floor (scene.py); `sides` the
    right (d < 0) and left (d > 0) sides; `gaps` the actor lines' gaps (CLASSIC_GAPS' keys), None: no such line;
    `surfaces`: occupancy labels hold surfaces (True) or filled solids (False, the classic labels)."""

    world: str
    section: CrossSection
    ego_lane: float
    radius: tuple[float, float]
    sides: tuple[Side, Side]
    lane_classes: dict
    shoulder_classes: dict
    sidewalk_classes: dict
    gaps: dict
    surfaces: bool


CLASSIC_SIDE = Side(verge_gap=(1.0, 8.0), verge_kinds=VERGE_KINDS, building_gap=(2.0, 12.0), facade=(21.0, 8.0),
                    length=(8.0, 30.0), depth=(8.0, 20.0), height=(6.0, 30.0))
CLASSIC_PLAN = StreetPlan(world="classic", section=CLASSIC, ego_lane=-CLASSIC.lane_centres()[0], radius=(0.0, 600.0),
                          sides=(CLASSIC_SIDE, CLASSIC_SIDE), lane_classes=LANE_CLASSES,
                          shoulder_classes=SHOULDER_CLASSES, sidewalk_classes=SIDEWALK_CLASSES, gaps=CLASSIC_GAPS,
                          surfaces=False)

CURVES = {"straight": (3000.0, 20000.0), "gentle": (600.0, 2000.0), "tight": (0.0, 400.0)}


def street_plan(world: str, seed: int, index: int) -> StreetPlan:
    """The street of scene `index` of the dataset of `seed` in `world` (one of WORLDS)."""
    if world == "classic":
        return CLASSIC_PLAN
    if world == "varied":
        return _varied(np.random.default_rng([seed, index, PLAN_STREAM]))
    raise ValueError(f"world {world!r} is not one of {WORLDS}")


def _range(rng, lo: tuple[float, float], spread: tuple[float, float]) -> tuple[float, float]:
    """A (lo, hi) range: lo drawn in `lo`, hi = lo + a draw in `spread`."""
    start = float(rng.uniform(*lo))
    return start, start + float(rng.uniform(*spread))


def _mix(rng, weights: dict, sigma: float = 0.8) -> dict:
    """The same classes, each weight scaled by a log-normal factor: a per-scene class mix."""
    return {name: float(w * np.exp(rng.normal(0.0, sigma))) for name, w in weights.items()}


def _factor(rng, lo: float, hi: float) -> float:
    """A log-uniform draw in [lo, hi]: how much sparser (> 1) or denser (< 1) than classic a line is."""
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _scaled(gap: tuple[float, float], factor: float) -> tuple[float, float]:
    return gap[0] * factor, gap[1] * factor


def _varied(rng: np.random.Generator) -> StreetPlan:
    lanes = int(rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2]))
    section = CrossSection(lanes=lanes, lane_width=float(rng.uniform(3.2, 3.8)),
                           shoulder=0.0 if rng.random() < 0.3 else float(rng.uniform(2.4, 3.8)),
                           sidewalk=0.0 if rng.random() < 0.15 else float(rng.uniform(1.5, 5.0)))
    ego_lane = -section.lane_centres()[int(rng.integers(lanes))]
    radius = CURVES[str(rng.choice(list(CURVES)))]
    sides = (_varied_side(rng, section), _varied_side(rng, section))
    traffic = _factor(rng, 0.4, 4.0)  # one factor for every moving lane
    gaps = {name: _scaled(CLASSIC_GAPS[name], traffic) for name in ("ego_lane", "lane", "oncoming")}
    gaps["shoulder"] = None if rng.random() < 0.2 else _scaled(CLASSIC_GAPS["shoulder"], _factor(rng, 0.3, 5.0))
    gaps["sidewalk"] = _scaled(CLASSIC_GAPS["sidewalk"], _factor(rng, 0.3, 5.0))
    return StreetPlan(world="varied", section=section, ego_lane=float(ego_lane), radius=radius, sides=sides,
                      lane_classes=_mix(rng, LANE_CLASSES), shoulder_classes=_mix(rng, SHOULDER_CLASSES),
                      sidewalk_classes=_mix(rng, SIDEWALK_CLASSES), gaps=gaps, surfaces=True)


def _varied_side(rng: np.random.Generator, section: CrossSection) -> Side:
    verge = rng.random() < 0.7
    buildings = rng.random() < 0.8
    nearest = section.sidewalk_out + (VERGE_WIDTH if verge else 0.0) + float(rng.uniform(0.3, 15.0))
    return Side(verge_gap=_range(rng, (0.5, 6.0), (2.0, 20.0)) if verge else None,
                verge_kinds=_mix(rng, VERGE_KINDS),
                building_gap=_range(rng, (0.3, 6.0), (2.0, 25.0)) if buildings else None,
                facade=(nearest, float(rng.uniform(0.0, 10.0))),
                length=(6.0, 40.0), depth=(6.0, 25.0), height=(3.0, 40.0))
