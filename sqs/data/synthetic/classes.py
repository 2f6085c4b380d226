"""Class vocabularies: SurroundOcc's 16 occupancy labels and the nuScenes categories the scenes use.

Sizes are typical nuScenes boxes, [width, length, height] in metres as `sample_annotation.size` orders them (length
runs along the box's heading, its local x).
"""

from __future__ import annotations

# SurroundOcc / nuScenes-lidarseg 16 classes; 0 is noise and 17 (GaussianFormer) or absence (SurroundOcc) is empty.
OCCUPANCY_CLASSES = (
    "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian", "traffic_cone",
    "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade", "vegetation",
)
LABELS = {name: i + 1 for i, name in enumerate(OCCUPANCY_CLASSES)}

# The ten detection categories the scenes place: nuScenes name -> (occupancy label, typical size w, l, h).
OBJECTS = {
    "vehicle.car": (LABELS["car"], (1.95, 4.60, 1.73)),
    "vehicle.truck": (LABELS["truck"], (2.50, 6.90, 2.85)),
    "vehicle.bus.rigid": (LABELS["bus"], (2.90, 11.0, 3.50)),
    "vehicle.trailer": (LABELS["trailer"], (2.85, 11.5, 3.80)),
    "vehicle.construction": (LABELS["construction_vehicle"], (2.80, 6.40, 3.20)),
    "human.pedestrian.adult": (LABELS["pedestrian"], (0.67, 0.73, 1.77)),
    "vehicle.motorcycle": (LABELS["motorcycle"], (0.77, 2.10, 1.47)),
    "vehicle.bicycle": (LABELS["bicycle"], (0.60, 1.70, 1.30)),
    "movable_object.barrier": (LABELS["barrier"], (2.50, 0.50, 0.98)),
    "movable_object.trafficcone": (LABELS["traffic_cone"], (0.41, 0.41, 1.07)),
}

# All 23 categories of nuScenes v1.0 (category.json), so readers find the full vocabulary; descriptions are ours.
CATEGORIES = {
    "human.pedestrian.adult": "Adult pedestrian walking or standing.",
    "human.pedestrian.child": "Child pedestrian.",
    "human.pedestrian.wheelchair": "Person in a wheelchair.",
    "human.pedestrian.stroller": "Stroller or pram pushed by a person.",
    "human.pedestrian.personal_mobility": "Scooter, skateboard, segway or similar.",
    "human.pedestrian.police_officer": "Police officer.",
    "human.pedestrian.construction_worker": "Construction worker.",
    "animal": "Animal.",
    "vehicle.car": "Passenger car, van or SUV.",
    "vehicle.motorcycle": "Motorcycle or scooter with an engine.",
    "vehicle.bicycle": "Bicycle, with or without a rider.",
    "vehicle.bus.bendy": "Articulated bus.",
    "vehicle.bus.rigid": "Rigid bus.",
    "vehicle.truck": "Truck or pick-up for goods.",
    "vehicle.construction": "Construction or heavy work vehicle.",
    "vehicle.emergency.ambulance": "Ambulance.",
    "vehicle.emergency.police": "Police vehicle.",
    "vehicle.trailer": "Trailer pulled by a vehicle, or standing alone.",
    "movable_object.barrier": "Temporary road barrier.",
    "movable_object.trafficcone": "Traffic cone.",
    "movable_object.pushable_pullable": "Cart, bin or dolly pushed or pulled by hand.",
    "movable_object.debris": "Debris or fallen objects on the road.",
    "static_object.bicycle_rack": "Rack of parked bicycles.",
}

# nuScenes v1.0 attribute.json names; descriptions are ours.
ATTRIBUTES = {
    "vehicle.moving": "Vehicle in motion.",
    "vehicle.stopped": "Vehicle standing still in traffic, with a driver.",
    "vehicle.parked": "Vehicle parked, no driver.",
    "cycle.with_rider": "Bicycle or motorcycle with a rider.",
    "cycle.without_rider": "Bicycle or motorcycle without a rider.",
    "pedestrian.sitting_lying_down": "Pedestrian sitting or lying down.",
    "pedestrian.standing": "Pedestrian standing still.",
    "pedestrian.moving": "Pedestrian walking or running.",
}

# nuScenes visibility.json: token -> (level, description); the fraction of the box visible in the six images.
VISIBILITY = {
    "1": ("v0-40", "0-40 % of the object is visible in the camera images."),
    "2": ("v40-60", "40-60 % of the object is visible in the camera images."),
    "3": ("v60-80", "60-80 % of the object is visible in the camera images."),
    "4": ("v80-100", "80-100 % of the object is visible in the camera images."),
}


def visibility_token(fraction: float) -> str:
    """The visibility token ("1".."4") of a visible fraction in [0, 1]."""
    if fraction < 0.4:
        return "1"
    if fraction < 0.6:
        return "2"
    if fraction < 0.8:
        return "3"
    return "4"


def attribute_name(category: str, moving: bool, parked: bool) -> str | None:
    """The nuScenes attribute of an object, or None for classes without one (barriers, cones)."""
    if category.startswith("human.pedestrian"):
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.with_rider" if moving or not parked else "cycle.without_rider"
    if category.startswith("vehicle."):
        return "vehicle.moving" if moving else ("vehicle.parked" if parked else "vehicle.stopped")
    return None
