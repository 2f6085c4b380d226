"""nuScenes detection metrics on constructed cases, against values computed by hand from the definitions."""

import json

import numpy as np
import pytest

from sqs.data.geometry import transform
from sqs.data.sample import DETECTION_CLASSES
from sqs.eval.detection import Boxes, GroundTruth, boxes_from_results, evaluate
from sqs.eval.nuscenes_json import (check_results, default_attribute, global_to_lidar, read_results,
                                    sample_results, write_results)

EGO = np.array([100.0, 200.0, 0.0])  # ego position, global frame
ATTRIBUTE = {"car": "vehicle.parked", "truck": "vehicle.moving", "bus": "vehicle.stopped", "trailer": "vehicle.parked",
             "construction_vehicle": "vehicle.parked", "pedestrian": "pedestrian.moving",
             "motorcycle": "cycle.with_rider", "bicycle": "cycle.without_rider", "traffic_cone": "",
             "barrier": ""}  # fmt: skip


def boxes(names, xy, yaw=None, scores=None, velocity=None, size=(2.0, 4.5, 1.6), num_pts=10, attributes=None):
    """Boxes at ego-relative BEV positions `xy` (K, 2) metres."""
    k = len(names)
    xy = np.asarray(xy, float).reshape(k, 2)
    return Boxes(
        translation=np.c_[xy + EGO[:2], np.ones(k)],
        size=np.tile(np.asarray(size, float), (k, 1)),
        yaw=np.zeros(k) if yaw is None else np.asarray(yaw, float),
        velocity=np.zeros((k, 2)) if velocity is None else np.asarray(velocity, float).reshape(k, 2),
        labels=np.array([DETECTION_CLASSES.index(n) for n in names]),
        scores=np.full(k, -1.0) if scores is None else np.asarray(scores, float),
        attributes=[ATTRIBUTE[n] for n in names] if attributes is None else list(attributes),
        num_pts=np.full(k, num_pts) if scores is None else np.full(k, -1),
    )  # fmt: skip


def ground_truth(per_sample: dict, racks=None) -> GroundTruth:
    return GroundTruth(per_sample, {t: EGO.copy() for t in per_sample}, racks or {})


def as_predictions(gt: GroundTruth, score=0.9) -> dict:
    out = {}
    for t, b in gt.boxes.items():
        p = b.select(np.ones(len(b), bool))
        p.scores, p.num_pts = np.full(len(b), score), np.full(len(b), -1)
        out[t] = p
    return out


def test_perfect_predictions_every_class():
    names = list(DETECTION_CLASSES)
    xy = np.array([[3.0 * i, 5.0] for i in range(len(names))])
    gt = ground_truth({"s1": boxes(names, xy, velocity=np.ones((10, 2))), "s2": boxes(names, xy + 1.0)})
    m = evaluate(as_predictions(gt), gt)
    for name in DETECTION_CLASSES:
        assert m["per_class"][name]["AP"] == pytest.approx({0.5: 1.0, 1.0: 1.0, 2.0: 1.0, 4.0: 1.0})
    assert m["mAP"] == pytest.approx(1.0)
    for key in ("mATE", "mASE", "mAOE", "mAVE", "mAAE"):
        assert m[key] == pytest.approx(0.0, abs=1e-12)
    assert m["NDS"] == pytest.approx(1.0)
    # The classes the devkit does not define are nan, not 0.
    assert np.isnan(m["per_class"]["traffic_cone"]["orient_err"])
    assert np.isnan(m["per_class"]["barrier"]["vel_err"]) and not np.isnan(m["per_class"]["barrier"]["orient_err"])


def test_perfect_cars_only_matches_the_devkit_formula():
    gt = ground_truth({"s1": boxes(["car", "car"], [[5, 0], [-10, 3]]), "s2": boxes(["car"], [[0, 8]])})
    m = evaluate(as_predictions(gt), gt)
    assert m["per_class"]["car"]["mAP"] == pytest.approx(1.0) and m["mAP_present"] == pytest.approx(1.0)
    # Absent classes: AP 0 and TP errors 1; car: errors 0. mTP over the classes where each error is defined:
    # ATE/ASE over 10 classes, AOE over 9 (no cone), AVE/AAE over 8 (no cone, no barrier).
    assert m["mAP"] == pytest.approx(0.1)
    assert m["mATE"] == pytest.approx(0.9) and m["mAOE"] == pytest.approx(8 / 9) and m["mAVE"] == pytest.approx(7 / 8)
    expected = (5 * 0.1 + 0.1 + 0.1 + 1 / 9 + 1 / 8 + 1 / 8) / 10
    assert m["NDS"] == pytest.approx(expected)
    assert round(m["NDS"], 3) == 0.106  # what the official devkit printed for this situation (reference/data.md §1.5)


@pytest.mark.parametrize("shift", [0.3, 0.7, 1.5])
def test_shifted_box_gives_its_translation_error(shift):
    direction = np.array([0.6, 0.8])
    gt = ground_truth({"s": boxes(["car"], [[10.0, 4.0]])})
    pred = {"s": boxes(["car"], [[10.0, 4.0] + shift * direction], scores=[0.8])}
    m = evaluate(pred, gt)
    car = m["per_class"]["car"]
    assert car["trans_err"] == pytest.approx(shift)
    # Matched (precision 1 at every recall) at every threshold above the shift, unmatched below.
    assert car["AP"] == pytest.approx({th: (1.0 if shift < th else 0.0) for th in (0.5, 1.0, 2.0, 4.0)})
    assert car["scale_err"] == pytest.approx(0.0, abs=1e-12)


def test_false_positive_lowers_ap_as_computed_by_hand():
    gt = ground_truth({"a": boxes(["car", "car"], [[5, 5], [20, 0]]), "b": boxes(["car"], [[-8, 2]])})
    # Scores 0.9 (hit), 0.8 (a false positive 10 m from anything), 0.7 (hit), 0.6 (hit).
    pred = {"a": boxes(["car", "car", "car"], [[5, 5], [5, 15], [20.2, 0]], scores=[0.9, 0.8, 0.6]),
            "b": boxes(["car"], [[-8, 2.1]], scores=[0.7])}  # fmt: skip
    car = evaluate(pred, gt)["per_class"]["car"]

    # By hand: after each prediction precision = 1, 1/2, 2/3, 3/4 at recall 1/3, 1/3, 2/3, 1. Linear between the
    # points (the last of equal recalls counts), precision 1 below recall 1/3.
    def precision(r):
        if r <= 1 / 3:
            return 1.0
        if r <= 2 / 3:
            return 0.5 + (r - 1 / 3) * (2 / 3 - 0.5) / (1 / 3)
        return 2 / 3 + (r - 2 / 3) * (3 / 4 - 2 / 3) / (1 / 3)

    ap = sum(max(0.0, precision(k / 100) - 0.1) for k in range(11, 101)) / 90 / 0.9
    assert ap < 0.85
    for th in (1.0, 2.0, 4.0):
        assert car["AP"][th] == pytest.approx(ap, abs=1e-12)
    # Without the false positive every threshold gives AP 1.
    pred["a"] = pred["a"].select(np.array([True, False, True]))
    assert evaluate(pred, gt)["per_class"]["car"]["AP"][1.0] == pytest.approx(1.0)


def test_yaw_error_gives_its_orientation_error():
    gt = ground_truth({"s": boxes(["car", "barrier"], [[5, 0], [0, 7]], yaw=[0.2, 1.0])})
    pred = {"s": boxes(["car", "barrier"], [[5, 0], [0, 7]], yaw=[0.2 - 2.5, 1.0 + np.pi - 0.1], scores=[0.9, 0.9])}
    m = evaluate(pred, gt)
    assert m["per_class"]["car"]["orient_err"] == pytest.approx(2.5)
    # A barrier's orientation is only defined up to 180 degrees: pi - 0.1 off counts as 0.1.
    assert m["per_class"]["barrier"]["orient_err"] == pytest.approx(0.1)


def test_velocity_attribute_and_scale_errors():
    gt = ground_truth({"s": boxes(["car", "car"], [[5, 0], [-5, 0]], velocity=[[3, 0], [np.nan, np.nan]],
                                  attributes=["vehicle.moving", ""])})  # fmt: skip
    pred = {"s": boxes(["car", "car"], [[5, 0], [-5, 0]], velocity=[[0, 4], [1, 1]], scores=[0.9, 0.8],
                       size=(2.0, 4.5, 0.8), attributes=["vehicle.parked", "vehicle.parked"])}  # fmt: skip
    car = evaluate(pred, gt)["per_class"]["car"]
    assert car["vel_err"] == pytest.approx(5.0)  # |(0, 4) - (3, 0)|; the nan velocity is left out
    assert car["attr_err"] == pytest.approx(1.0)  # one wrong attribute, one undefined
    assert car["scale_err"] == pytest.approx(0.5)  # half the height: IoU 1/2


def test_filters_range_points_and_bike_racks():
    gt_boxes = boxes(["car", "car", "bicycle", "pedestrian"], [[49.0, 0], [0, 52.0], [10, 10], [0, 3]],
                     size=(0.6, 1.7, 1.3))  # fmt: skip
    gt_boxes.num_pts[3] = 0  # no LiDAR point: dropped
    rack = (np.r_[EGO[:2] + [10, 10], 1.0], np.array([3.0, 6.0, 2.0]), np.eye(3))
    gt = ground_truth({"s": gt_boxes}, racks={"s": [rack]})
    # A prediction on every box; the bicycle and the far car are filtered on both sides, so neither counts.
    pred = {"s": boxes(["car", "car", "bicycle", "pedestrian"], [[49.0, 0], [0, 52.0], [10, 10], [0, 3]],
                       size=(0.6, 1.7, 1.3), scores=[0.9, 0.9, 0.9, 0.9])}  # fmt: skip
    m = evaluate(pred, gt)
    assert m["per_class"]["car"]["num_gt"] == 1 and m["per_class"]["car"]["num_pred"] == 1
    assert m["per_class"]["bicycle"]["num_gt"] == 0 and m["per_class"]["bicycle"]["num_pred"] == 0
    assert m["per_class"]["pedestrian"]["num_gt"] == 0 and m["per_class"]["pedestrian"]["num_pred"] == 1
    assert m["per_class"]["car"]["mAP"] == pytest.approx(1.0)


def test_sample_tokens_must_match():
    gt = ground_truth({"a": boxes(["car"], [[1, 1]]), "b": Boxes.empty()})
    with pytest.raises(ValueError, match="1 missing"):
        evaluate({"a": as_predictions(gt)["a"]}, gt)


def random_pose(rng, tilt=0.05):
    """A rigid transform with a random heading and a small roll/pitch."""
    from scipy.spatial.transform import Rotation

    angles = [rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-np.pi, np.pi)]
    quat_xyzw = Rotation.from_euler("xyz", angles).as_quat()
    return transform(np.r_[quat_xyzw[3], quat_xyzw[:3]], rng.uniform(-300, 300, 3))


def test_json_round_trip_global_and_lidar(tmp_path):
    rng = np.random.default_rng(0)
    lidar2ego, ego2global = random_pose(rng), random_pose(rng)
    k = 7
    centers, sizes = rng.uniform(-40, 40, (k, 3)), rng.uniform(0.4, 5, (k, 3))
    yaws, velocities = rng.uniform(-np.pi, np.pi, k), rng.normal(0, 3, (k, 2))
    labels, scores = rng.integers(0, 10, k), rng.uniform(0, 1, k)
    rows = sample_results("tok", centers, sizes, yaws, velocities, scores, labels, lidar2ego, ego2global)
    path = write_results(tmp_path / "results.json", {"tok": rows, "empty": []})
    doc = read_results(path)
    assert doc["meta"]["use_camera"] is True and doc["results"]["empty"] == []
    back = doc["results"]["tok"]
    assert {tuple(sorted(b)) for b in back} == {tuple(sorted(rows[0]))}
    assert all(b["attribute_name"] == default_attribute(b["detection_name"], b["velocity"]) for b in back)
    c2, y2, v2 = global_to_lidar([b["translation"] for b in back], [b["rotation"] for b in back],
                                 [b["velocity"] for b in back], lidar2ego, ego2global)  # fmt: skip
    np.testing.assert_allclose(c2, centers, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (y2 - yaws))), 0, atol=1e-9)
    np.testing.assert_allclose(v2, velocities, atol=1e-9)
    np.testing.assert_allclose([b["size"] for b in back], sizes)
    assert [b["detection_name"] for b in back] == [DETECTION_CLASSES[i] for i in labels]
    # Quaternions are unit, w >= 0, and the translation is the devkit's chain ego2global @ lidar2ego @ centre.
    q = np.array([b["rotation"] for b in back])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-12)
    T = ego2global @ lidar2ego
    np.testing.assert_allclose([b["translation"] for b in back], centers @ T[:3, :3].T + T[:3, 3], atol=1e-9)
    # The global boxes evaluate as themselves: perfect at every threshold.
    parsed = boxes_from_results(doc["results"])
    gt = GroundTruth({t: b for t, b in parsed.items()}, {"tok": T[:3, 3], "empty": T[:3, 3]}, {})
    for b in gt.boxes.values():
        b.num_pts[:] = 5
        b.attributes = [""] * len(b)
    m = evaluate(doc["results"], gt)
    present = [n for n in DETECTION_CLASSES if m["per_class"][n]["num_gt"]]
    assert present and all(m["per_class"][n]["mAP"] == pytest.approx(1.0) for n in present)


def test_results_checks_name_the_problem(tmp_path):
    row = sample_results("t", [[1, 2, 0]], [[2, 4, 1.5]], [0.0], [[0, 0]], [0.5], [0], np.eye(4), np.eye(4))[0]
    check_results({"meta": {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                            "use_external": False}, "results": {"t": [row]}})  # fmt: skip
    bad = dict(row, detection_name="tram")
    with pytest.raises(ValueError, match="sample t box 0: detection_name 'tram'"):
        write_results(tmp_path / "r.json", {"t": [bad]})
    with pytest.raises(ValueError, match="500"):
        write_results(tmp_path / "r.json", {"t": [row] * 501})
    assert json.loads(write_results(tmp_path / "r.json", {"t": [row]}).read_text())["results"]["t"][0] == row
