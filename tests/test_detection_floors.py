"""Detection floors (sqs/eval/detection_floors.py) on a hand-built ingest output whose boxes are known."""

import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr

from sqs.data.sample import DETECTION_CLASSES
from sqs.eval.detection import load_ground_truth
from sqs.eval.detection_floors import class_means, floors

CAR = dict(label="car", center=[10.0, 0.0, 0.0], size=[2.0, 4.5, 1.6], yaw=0.3, velocity=[1.0, 0.0])


def write_dataset(root, samples: list[list[dict]]):
    """samples.parquet + one shard with identity poses: one row per sample, its boxes in the LiDAR frame."""
    n = len(samples)
    rows = []
    for i, boxes in enumerate(samples):
        rows.append({
            "token": f"s{i}", "split": "train", "shard": "shard-0", "row": i,
            "box_label": [b["label"] for b in boxes], "box_category": [f"vehicle.{b['label']}" for b in boxes],
            "box_token": [f"s{i}-b{j}" for j in range(len(boxes))],
            "box_center": [v for b in boxes for v in b["center"]], "box_size": [v for b in boxes for v in b["size"]],
            "box_yaw": [b["yaw"] for b in boxes], "box_velocity": [v for b in boxes for v in b["velocity"]],
            "box_num_lidar_pts": [20 for _ in boxes],
        })  # fmt: skip
    pq.write_table(pa.Table.from_pylist(rows), root / "samples.parquet")
    g = zarr.open_group(str(root / "shards" / "shard-0"), mode="w")
    for name in ("lidar2ego", "ego2global"):
        g.create_array(name, data=np.broadcast_to(np.eye(4), (n, 4, 4)).copy())
    return root


def test_class_means_average_each_class_with_a_circular_yaw():
    rows = [{"box_label": ["car", "pedestrian", "car", "movable_object.debris"],
             "box_center": [0, 0, 0, 5, 5, 0, 2, 0, 0, 9, 9, 9], "box_size": [2, 4, 1.5, 1, 1, 2, 2, 5, 1.5, 1, 1, 1],
             "box_yaw": [3.1, 0.0, -3.1, 0.0], "box_velocity": [1, 0, 0, 0, float("nan"), float("nan"), 0, 0]}]
    means = class_means(rows)
    car, pedestrian = DETECTION_CLASSES.index("car"), DETECTION_CLASSES.index("pedestrian")
    assert sorted(means) == sorted([car, pedestrian])
    car = means[car]
    np.testing.assert_allclose(car["center"], [1, 0, 0])
    np.testing.assert_allclose(car["size"], [2, 4.5, 1.5])
    assert abs(abs(car["yaw"]) - math.pi) < 1e-9  # 3.1 and -3.1 average to pi, not to 0
    np.testing.assert_allclose(car["velocity"], [1, 0])  # the unknown velocity is left out
    assert car["share"] == pytest.approx(2 / 3)  # debris is no detection class


def test_predicting_nothing_scores_zero_and_the_class_mean_box_finds_a_car_that_never_moves(tmp_path):
    root = write_dataset(tmp_path, [[CAR], [CAR], [CAR]])
    gt = load_ground_truth(root)
    out = floors(root, ["s0", "s1"], gt)
    assert out["nothing"]["NDS"] == 0.0 and out["nothing"]["mAP"] == 0.0
    mean = out["class_mean"]
    assert mean["classes"] == ["car"]
    # The class-mean box of the labelled samples is the one car exactly: AP 1 at every threshold for the car,
    # 0 for the nine classes without boxes, so mAP = 1/10. The car's translation and scale errors are 0 and each
    # class without boxes counts 1 (the devkit's rule), so both means are 9/10.
    assert mean["mAP"] == pytest.approx(0.1)
    assert mean["mAP_present"] == pytest.approx(1.0)
    assert mean["mATE"] == pytest.approx(0.9) and mean["mASE"] == pytest.approx(0.9)
    tp = [mean[k] for k in ("mATE", "mASE", "mAOE", "mAVE", "mAAE")]
    assert mean["NDS"] == pytest.approx((5 * 0.1 + sum(1 - min(1.0, e) for e in tp)) / 10)
    assert mean["NDS"] > out["nothing"]["NDS"]


def test_a_car_elsewhere_in_every_sample_defeats_the_class_mean_box(tmp_path):
    moved = [dict(CAR, center=[x, 0.0, 0.0]) for x in (-20.0, 0.0, 20.0)]
    root = write_dataset(tmp_path, [[b] for b in moved])
    out = floors(root, ["s0", "s1", "s2"], load_ground_truth(root))
    # The mean car sits at x = 0, 20 m from two of the three cars: it finds the middle one only, so the car's AP
    # falls below the 1 of the car that never moves (mAP below its 0.1).
    assert out["class_mean"]["mAP"] < 0.1
