"""Detection floors: what a detector that never looks at the cameras scores, the bar a trained model must clear.

    floors(dataset_root, labelled_tokens, gt)   # {"nothing": {...}, "class_mean": {...}}: NDS, mAP, mTP errors

Both are scored by the project's nuScenes metric (sqs.eval.detection.evaluate) on the very samples and ground
truth a model's predictions are scored on:

- nothing: no box in any sample. mAP is 0 and every TP error 1 (the devkit's value where a class never reaches
  the minimum recall), so NDS is 0: a model at this floor has learnt nothing, or its scores are all below the
  devkit's thresholds.
- class-mean boxes: for every detection class with boxes in the labelled samples (those the fine-tuning saw),
  one box per evaluated sample at that class's mean centre, size, yaw (circular mean) and velocity, all in the
  LiDAR frame, scored by the class's share of the labelled boxes. It is the detector that has learnt where and
  how large each class usually is relative to the ego car, and nothing of the scene in front of it.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from sqs.data.sample import DETECTION_CLASSES
from sqs.eval.detection import GroundTruth, evaluate, rows_with_poses
from sqs.eval.nuscenes_json import sample_results

SUMMARY = ("NDS", "mAP", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "mAP_present")


def class_means(rows: Iterable[dict]) -> dict[int, dict]:
    """Per detection class (index into DETECTION_CLASSES) over the boxes of `rows` (samples.parquet rows, LiDAR
    frame): center (3,) m, size (3,) w/l/h m, yaw rad, velocity (2,) m/s (NaN-free mean; 0 where none is known)
    and share (its boxes / all detection-class boxes)."""
    boxes: dict[int, list] = {}
    for row in rows:
        centers = np.asarray(row["box_center"], np.float64).reshape(-1, 3)
        sizes = np.asarray(row["box_size"], np.float64).reshape(-1, 3)
        velocities = np.asarray(row["box_velocity"], np.float64).reshape(-1, 2)
        for i, name in enumerate(row["box_label"]):
            if name in DETECTION_CLASSES:
                boxes.setdefault(DETECTION_CLASSES.index(name), []).append(
                    (centers[i], sizes[i], float(row["box_yaw"][i]), velocities[i]))
    total = sum(len(b) for b in boxes.values())
    means = {}
    for label, items in sorted(boxes.items()):
        centers, sizes, yaws, velocities = (np.array(column) for column in zip(*items))
        known = ~np.isnan(velocities).any(axis=1)
        means[label] = {
            "center": centers.mean(0), "size": sizes.mean(0),
            "yaw": float(np.arctan2(np.sin(yaws).mean(), np.cos(yaws).mean())),
            "velocity": velocities[known].mean(0) if known.any() else np.zeros(2),
            "share": len(items) / total,
        }  # fmt: skip
    return means


def class_mean_results(means: dict[int, dict], dataset_root, tokens: list[str]) -> dict[str, list[dict]]:
    """The class-mean boxes of every sample `tokens` names, as devkit result boxes in the global frame."""
    labels = sorted(means)
    pick = lambda key: np.array([means[label][key] for label in labels])  # noqa: E731
    results = {}
    for row, lidar2ego, ego2global in rows_with_poses(dataset_root, tokens=tokens):
        results[row["token"]] = sample_results(row["token"], pick("center").reshape(-1, 3),
                                               pick("size").reshape(-1, 3), pick("yaw"),
                                               pick("velocity").reshape(-1, 2), pick("share"), np.array(labels),
                                               lidar2ego, ego2global)  # fmt: skip
    return results


def floors(dataset_root: str | Path, labelled_tokens: Iterable[str], gt: GroundTruth) -> dict:
    """The two floors (module docstring) on the samples of `gt`; class means from `labelled_tokens`' boxes.
    Returns {"nothing": {NDS, mAP, mTP errors, mAP_present}, "class_mean": {... and "classes": their names}}."""
    tokens = gt.tokens
    nothing = evaluate({t: [] for t in tokens}, gt)
    means = class_means(row for row, _, _ in rows_with_poses(dataset_root, tokens=list(labelled_tokens)))
    class_mean = evaluate(class_mean_results(means, dataset_root, tokens), gt)
    summary = lambda m: {k: m[k] for k in SUMMARY}  # noqa: E731
    return {"nothing": summary(nothing),
            "class_mean": {**summary(class_mean), "classes": [DETECTION_CLASSES[c] for c in means]}}
