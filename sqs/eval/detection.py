"""The nuScenes detection metrics (mAP, ATE, ASE, AOE, AVE, AAE, NDS), implemented from their definition.

Definitions as the official devkit states and computes them (nuscenes-devkit `eval/detection/`: `evaluate.py`,
`algo.py`, `utils.py`, `loaders.py`, config `cvpr_2019`); everything in the GLOBAL frame, boxes as in a results
JSON (sqs/eval/nuscenes_json.py):

Filtering (`filter_boxes`, applied to ground truth and predictions alike)
    - a box is kept if its BEV distance to the ego position (the ego pose at the LiDAR timestamp) is below its
      class's range: 50 m for car, truck, bus, trailer, construction_vehicle; 40 m for pedestrian, motorcycle,
      bicycle; 30 m for traffic_cone and barrier;
    - ground-truth boxes with no LiDAR and no radar point (num_lidar_pts + num_radar_pts == 0) are dropped;
    - bicycles and motorcycles whose centre lies inside a `static_object.bicycle_rack` box are dropped.
Matching (`accumulate`, per class and centre-distance threshold d in {0.5, 1, 2, 4} m)
    predictions of the class over all samples, by descending score, each matched greedily to the nearest
    (BEV centre distance) unmatched ground truth of its sample and class; a match needs distance < d.
    Precision and recall after each prediction are resampled at the 101 recalls 0, 0.01, ..., 1 with linear
    interpolation (precision 0 beyond the largest recall reached); no precision envelope is taken.
AP (`calc_ap`)
    mean over the recall bins above min_recall = 0.1 (bins 11..100) of max(0, precision - 0.1), divided by 0.9.
    mAP = the mean over the 10 classes of the mean over the 4 thresholds; a class without ground truth has AP 0.
TP errors (`calc_tp`, at d = 2 m), each a running mean over the matches in score order, resampled at the recall
    bins through the score, and averaged over the bins from recall 0.11 up to the largest recall reached (1 if that
    is below 0.11, or if the class had no match):
    ATE  BEV centre distance, m;
    ASE  1 - IoU of the two boxes aligned (same centre and yaw): 1 - Π min(s) / (Π s_gt + Π s_pred - Π min(s));
    AOE  smallest yaw difference, rad; over a period of π for barriers (symmetric), 2π otherwise;
    AVE  L2 norm of the BEV velocity difference, m/s;
    AAE  1 - attribute accuracy.
    A ground truth without a velocity or an attribute gives nan, left out of the running mean; a class whose
    matches are all nan gets 1. Not defined, hence nan and left out of the class mean: AVE, AOE and AAE for
    traffic_cone, AVE and AAE for barrier (AOE for barriers is computed, over the π period).
    mTP = nanmean over the classes.
NDS = (5 mAP + Σ_TP (1 - min(1, mTP))) / 10.

What this project's data does not carry: the shards and `samples.parquet` have no attributes and no radar point
counts. `load_ground_truth(..., annotations=read_annotation_extras(nuscenes_root, version))` reads both from the
nuScenes tables by annotation token; without the tables every GT attribute is unknown (AAE is then 1 for every
class with matches, as the devkit would compute for such data) and the point filter uses the LiDAR count alone.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sqs.data.geometry import quat_to_matrix, yaw_of
from sqs.data.sample import DETECTION_CLASSES
from sqs.eval.nuscenes_json import lidar_to_global

TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
TP_NAMES = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE"}
NUM_BINS = 101  # recall 0, 0.01, ..., 1
BIKE_RACK = "static_object.bicycle_rack"
# (class, metric) pairs the devkit does not define.
UNDEFINED = {("traffic_cone", "attr_err"), ("traffic_cone", "vel_err"), ("traffic_cone", "orient_err"),
             ("barrier", "attr_err"), ("barrier", "vel_err")}  # fmt: skip


@dataclass(frozen=True)
class DetectionConfig:
    """The devkit's `cvpr_2019` detection configuration."""

    class_range: Mapping[str, float] = field(default_factory=lambda: {
        "car": 50.0, "truck": 50.0, "bus": 50.0, "trailer": 50.0, "construction_vehicle": 50.0,
        "pedestrian": 40.0, "motorcycle": 40.0, "bicycle": 40.0, "traffic_cone": 30.0, "barrier": 30.0,
    })  # fmt: skip
    dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)  # metres, BEV centre distance
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: float = 5.0


@dataclass
class Boxes:
    """One sample's boxes, global frame. K boxes:

    translation (K, 3) m; size (K, 3) w, l, h m; yaw (K,) rad (of the box's length axis, about the global z);
    velocity (K, 2) m/s (nan where undefined); labels (K,) int indices into DETECTION_CLASSES; scores (K,)
    (ground truth: -1); attributes: K names ('' = none); num_pts (K,) LiDAR + radar points (predictions: -1).
    """

    translation: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    attributes: list[str]
    num_pts: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)

    def select(self, keep: np.ndarray) -> Boxes:
        keep = np.asarray(keep, dtype=bool)
        return Boxes(self.translation[keep], self.size[keep], self.yaw[keep], self.velocity[keep],
                     self.labels[keep], self.scores[keep], [a for a, k in zip(self.attributes, keep) if k],
                     self.num_pts[keep])  # fmt: skip

    @staticmethod
    def empty() -> Boxes:
        return Boxes(np.zeros((0, 3)), np.ones((0, 3)), np.zeros(0), np.zeros((0, 2)), np.zeros(0, np.int64),
                     np.zeros(0), [], np.zeros(0, np.int64))  # fmt: skip


@dataclass
class GroundTruth:
    """What the evaluation needs of a dataset split: per sample token, its filtered-on-demand GT boxes, the ego
    position (3,) global metres at the LiDAR timestamp, and its bicycle-rack boxes as (translation (3,),
    size (3,) w/l/h, rotation (3, 3)) triples. `tokens` keeps the split's order."""

    boxes: dict[str, Boxes]
    ego_translation: dict[str, np.ndarray]
    bike_racks: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]

    @property
    def tokens(self) -> list[str]:
        return list(self.boxes)


# ----------------------------------------------------------------------------------------------------- inputs


def boxes_from_results(results: Mapping[str, list[dict]]) -> dict[str, Boxes]:
    """The `results` part of a results JSON -> Boxes per sample token (yaw from the rotation's x axis, as the
    devkit's `quaternion_yaw`)."""
    out = {}
    for token, rows in results.items():
        if not rows:
            out[token] = Boxes.empty()
            continue
        out[token] = Boxes(
            translation=np.array([r["translation"] for r in rows], np.float64).reshape(-1, 3),
            size=np.array([r["size"] for r in rows], np.float64).reshape(-1, 3),
            yaw=np.array([yaw_of(quat_to_matrix(r["rotation"])) for r in rows], np.float64),
            velocity=np.array([r["velocity"] for r in rows], np.float64).reshape(-1, 2),
            labels=np.array([DETECTION_CLASSES.index(r["detection_name"]) for r in rows], np.int64),
            scores=np.array([r["detection_score"] for r in rows], np.float64),
            attributes=[r["attribute_name"] for r in rows],
            num_pts=np.full(len(rows), -1, np.int64),
        )  # fmt: skip
    return out


def read_annotation_extras(nuscenes_root: str | Path, version: str) -> dict[str, tuple[str, int]]:
    """sample_annotation token -> (attribute name or '', num_radar_pts), from nuScenes tables (as the devkit's
    `load_gt`: no attribute token gives '', more than one is an error)."""
    folder = Path(nuscenes_root) / version
    with open(folder / "attribute.json") as f:
        names = {a["token"]: a["name"] for a in json.load(f)}
    with open(folder / "sample_annotation.json") as f:
        rows = json.load(f)
    extras = {}
    for ann in rows:
        tokens = ann.get("attribute_tokens", [])
        if len(tokens) > 1:
            raise ValueError(f"{folder}/sample_annotation.json: annotation {ann['token']} has {len(tokens)} "
                             f"attributes; the devkit allows at most one")  # fmt: skip
        extras[ann["token"]] = (names[tokens[0]] if tokens else "", int(ann.get("num_radar_pts", 0)))
    return extras


def load_ground_truth(dataset_root: str | Path, split: str | None = None, tokens: Iterable[str] | None = None,
                      annotations: Mapping[str, tuple[str, int]] | None = None) -> GroundTruth:  # fmt: skip
    """Ground truth of an ingest output (samples.parquet + shards), converted to the global frame.

    split: keep that split's samples; tokens: keep these samples (in this order); annotations: box token ->
    (attribute, num_radar_pts) (`read_annotation_extras`), else attributes are '' and radar counts 0.
    """
    gt = GroundTruth({}, {}, {})
    for row, lidar2ego, ego2global in rows_with_poses(dataset_root, split, tokens):
        gt.ego_translation[row["token"]] = ego2global[:3, 3].astype(np.float64)
        gt.boxes[row["token"]], gt.bike_racks[row["token"]] = _row_boxes(row, lidar2ego, ego2global, annotations)
    return gt


def rows_with_poses(dataset_root: str | Path, split: str | None = None, tokens: Iterable[str] | None = None):
    """Yield (samples.parquet row, lidar2ego (4, 4), ego2global (4, 4)) of an ingest output's samples: `split`'s
    (None: all), or the samples `tokens` names, in that order. The rows' boxes are in the LiDAR frame."""
    import pyarrow.parquet as pq
    import zarr

    root = Path(dataset_root)
    rows = pq.read_table(root / "samples.parquet").to_pylist()
    if split is not None:
        rows = [r for r in rows if r["split"] == split]
    if tokens is not None:
        by_token = {r["token"]: r for r in rows}
        wanted = list(tokens)
        lost = [t for t in wanted if t not in by_token]
        if lost:
            raise ValueError(f"{root}/samples.parquet: no samples {lost[:3]} ({len(lost)} missing)")
        rows = [by_token[t] for t in wanted]
    groups: dict[str, zarr.Group] = {}
    for row in rows:
        if row["shard"] not in groups:
            groups[row["shard"]] = zarr.open_group(str(root / "shards" / row["shard"]), mode="r")
        g = groups[row["shard"]]
        yield row, np.asarray(g["lidar2ego"][row["row"]]), np.asarray(g["ego2global"][row["row"]])


def _row_boxes(row: dict, lidar2ego, ego2global, annotations) -> tuple[Boxes, list]:
    n = len(row["box_label"])
    if n == 0:
        return Boxes.empty(), []
    centers = np.asarray(row["box_center"], np.float64).reshape(-1, 3)
    sizes = np.asarray(row["box_size"], np.float64).reshape(-1, 3)
    yaws = np.asarray(row["box_yaw"], np.float64)
    velocities = np.asarray(row["box_velocity"], np.float64).reshape(-1, 2)
    translation, rotation, velocity = lidar_to_global(centers, yaws, velocities, lidar2ego, ego2global)
    racks = [(translation[i], sizes[i], quat_to_matrix(rotation[i])) for i in range(n)
             if row["box_category"][i] == BIKE_RACK]  # fmt: skip
    extras = [annotations.get(t, ("", 0)) if annotations else ("", 0) for t in row["box_token"]]
    keep = np.array([label in DETECTION_CLASSES for label in row["box_label"]], dtype=bool)
    boxes = Boxes(
        translation=translation, size=sizes,
        yaw=np.array([yaw_of(quat_to_matrix(q)) for q in rotation]), velocity=velocity,
        labels=np.array([DETECTION_CLASSES.index(x) if x in DETECTION_CLASSES else -1 for x in row["box_label"]]),
        scores=np.full(n, -1.0), attributes=[e[0] for e in extras],
        num_pts=np.asarray(row["box_num_lidar_pts"], np.int64) + np.array([e[1] for e in extras], np.int64),
    )  # fmt: skip
    return boxes.select(keep), racks


# -------------------------------------------------------------------------------------------------- filtering


def filter_boxes(boxes: Mapping[str, Boxes], gt: GroundTruth, cfg: DetectionConfig = DetectionConfig()) -> dict:
    """The devkit's `filter_eval_boxes` (class range, then zero-point boxes, then bike racks), per sample."""
    ranges = np.array([cfg.class_range[name] for name in DETECTION_CLASSES])
    out = {}
    for token, b in boxes.items():
        ego_dist = np.linalg.norm((b.translation - gt.ego_translation[token])[:, :2], axis=1)
        keep = (ego_dist < ranges[b.labels]) & (b.num_pts != 0)
        cycles = np.isin(b.labels, [DETECTION_CLASSES.index("bicycle"), DETECTION_CLASSES.index("motorcycle")])
        for centre, size, rotation in gt.bike_racks.get(token, []):
            local = (b.translation - centre) @ rotation  # box frame: x along the length, y the width
            half = np.array([size[1], size[0], size[2]]) / 2
            keep &= ~(cycles & (np.abs(local) <= half).all(axis=1))
        out[token] = b.select(keep)
    return out


# ----------------------------------------------------------------------------------------- matching and metrics


@dataclass
class MetricData:
    """One class at one distance threshold, on the 101 recall bins: precision, confidence (score), and each TP
    error's running mean. `matched` is False when nothing matched (the devkit's `no_predictions`)."""

    recall: np.ndarray
    precision: np.ndarray
    confidence: np.ndarray
    errors: dict[str, np.ndarray]
    matched: bool = True

    @staticmethod
    def no_predictions() -> MetricData:
        return MetricData(np.linspace(0, 1, NUM_BINS), np.zeros(NUM_BINS), np.zeros(NUM_BINS),
                          {m: np.ones(NUM_BINS) for m in TP_METRICS}, matched=False)  # fmt: skip

    @property
    def max_recall_index(self) -> int:
        nonzero = np.nonzero(self.confidence)[0]
        return int(nonzero[-1]) if len(nonzero) else 0


def angle_diff(a: np.ndarray, b: np.ndarray, period: float) -> np.ndarray:
    """a - b wrapped into [-period/2, period/2), then (pi, 2pi] shifted by -2pi (the devkit's `angle_diff`)."""
    d = (a - b + period / 2) % period - period / 2
    return np.where(d > np.pi, d - 2 * np.pi, d)


def scale_iou(size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """IoU of boxes of sizes (..., 3) sharing centre and orientation."""
    inter = np.prod(np.minimum(size_a, size_b), axis=-1)
    return inter / (np.prod(size_a, axis=-1) + np.prod(size_b, axis=-1) - inter)


def cummean(x: np.ndarray) -> np.ndarray:
    """Running mean ignoring nans (0 before the first finite value); all ones if every value is nan."""
    if np.isnan(x).all():
        return np.ones(len(x))
    sums = np.nancumsum(x)
    counts = np.cumsum(~np.isnan(x))
    return np.divide(sums, counts, out=np.zeros_like(sums), where=counts != 0)


def accumulate(gt: Mapping[str, Boxes], preds: Mapping[str, Boxes], label: int, dist_th: float) -> MetricData:
    """The devkit's `accumulate` for class `label` at threshold `dist_th` metres (see the module docstring)."""
    name = DETECTION_CLASSES[label]
    gt_idx = {t: np.nonzero(b.labels == label)[0] for t, b in gt.items()}
    npos = sum(len(i) for i in gt_idx.values())
    if npos == 0:
        return MetricData.no_predictions()
    # All predictions of the class in results order; the devkit sorts (score, position) pairs and reverses.
    cands = [(t, i) for t, b in preds.items() for i in np.nonzero(b.labels == label)[0]]
    scores = np.array([preds[t].scores[i] for t, i in cands])
    order = sorted(range(len(cands)), key=lambda j: (scores[j], j), reverse=True)
    taken = {t: np.zeros(len(i), bool) for t, i in gt_idx.items()}
    tp, conf, errs = [], [], {m: [] for m in TP_METRICS}
    period = np.pi if name == "barrier" else 2 * np.pi
    for j in order:
        token, i = cands[j]
        p, g, idx = preds[token], gt.get(token), gt_idx.get(token, np.zeros(0, np.int64))
        hit = None
        if len(idx):
            dist = np.linalg.norm(g.translation[idx, :2] - p.translation[i, :2], axis=1)
            dist[taken[token]] = np.inf
            best = int(np.argmin(dist))  # first of equal minima, as the devkit's strict '<' scan
            if dist[best] < dist_th:
                hit = best
        tp.append(hit is not None)
        conf.append(p.scores[i])
        if hit is None:
            continue
        taken[token][hit] = True
        k = idx[hit]
        errs["trans_err"].append(np.linalg.norm(g.translation[k, :2] - p.translation[i, :2]))
        errs["vel_err"].append(np.linalg.norm(g.velocity[k] - p.velocity[i]))
        errs["scale_err"].append(1 - scale_iou(g.size[k], p.size[i]))
        errs["orient_err"].append(abs(angle_diff(g.yaw[k], p.yaw[i], period)))
        errs["attr_err"].append(np.nan if g.attributes[k] == "" else float(g.attributes[k] != p.attributes[i]))
    if not errs["trans_err"]:
        return MetricData.no_predictions()
    tp = np.asarray(tp, float)
    tp_cum, fp_cum = np.cumsum(tp), np.cumsum(1 - tp)
    precision = tp_cum / (tp_cum + fp_cum)
    recall = tp_cum / npos
    bins = np.linspace(0, 1, NUM_BINS)
    precision = np.interp(bins, recall, precision, right=0)
    confidence = np.interp(bins, recall, np.asarray(conf), right=0)
    match_conf = np.asarray(conf)[tp.astype(bool)]
    # Each error's running mean, read off at the confidence of every recall bin (np.interp wants ascending x).
    errors = {m: np.interp(confidence[::-1], match_conf[::-1], cummean(np.asarray(v, float))[::-1])[::-1]
              for m, v in errs.items()}  # fmt: skip
    return MetricData(bins, precision, confidence, errors)


def calc_ap(md: MetricData, min_recall: float, min_precision: float) -> float:
    """Mean of max(0, precision - min_precision) over the bins above min_recall, over (1 - min_precision)."""
    prec = md.precision[round(100 * min_recall) + 1 :] - min_precision
    return float(np.mean(np.clip(prec, 0, None))) / (1.0 - min_precision)


def calc_tp(md: MetricData, min_recall: float, metric: str) -> float:
    """Mean error over the bins from just above min_recall to the largest recall reached; 1 if there are none."""
    first, last = round(100 * min_recall) + 1, md.max_recall_index
    if last < first:
        return 1.0
    return float(np.mean(md.errors[metric][first : last + 1]))


def evaluate(predictions: Mapping[str, Boxes] | Mapping[str, list[dict]], gt: GroundTruth,
             cfg: DetectionConfig = DetectionConfig()) -> dict:  # fmt: skip
    """mAP, the five mTP errors and NDS of `predictions` (Boxes per token, or the `results` of a results JSON)
    against `gt`; both are filtered first. Their sample tokens must be the same set (as the devkit asserts).

    Returns {"mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "mAP_present" (over the classes with ground
    truth), "per_class": {name: {"AP": {threshold: AP}, "mAP", "num_gt", "num_pred", TP errors (nan where
    undefined)}}, "num_samples"}.
    """
    if predictions and isinstance(next(iter(predictions.values())), list):
        predictions = boxes_from_results(predictions)
    if set(predictions) != set(gt.boxes):
        lost, extra = set(gt.boxes) - set(predictions), set(predictions) - set(gt.boxes)
        raise ValueError(f"predictions cover other samples than the ground truth: {len(lost)} missing (e.g. "
                         f"{sorted(lost)[:3]}), {len(extra)} extra (e.g. {sorted(extra)[:3]})")  # fmt: skip
    too_many = [t for t, b in predictions.items() if len(b) > cfg.max_boxes_per_sample]
    if too_many:
        raise ValueError(f"samples {too_many[:3]}: more than {cfg.max_boxes_per_sample} predicted boxes")
    gt_boxes = filter_boxes(gt.boxes, gt, cfg)
    preds = filter_boxes(predictions, gt, cfg)
    per_class = {}
    for label, name in enumerate(DETECTION_CLASSES):
        data = {th: accumulate(gt_boxes, preds, label, th) for th in cfg.dist_ths}
        entry = {"AP": {th: calc_ap(md, cfg.min_recall, cfg.min_precision) for th, md in data.items()}}
        entry["mAP"] = float(np.mean(list(entry["AP"].values())))
        for metric in TP_METRICS:
            undefined = (name, metric) in UNDEFINED
            entry[metric] = np.nan if undefined else calc_tp(data[cfg.dist_th_tp], cfg.min_recall, metric)
        entry["num_gt"] = int(sum((b.labels == label).sum() for b in gt_boxes.values()))
        entry["num_pred"] = int(sum((b.labels == label).sum() for b in preds.values()))
        per_class[name] = entry
    mean_ap = float(np.mean([e["mAP"] for e in per_class.values()]))
    present = [e["mAP"] for e in per_class.values() if e["num_gt"] > 0]
    out = {"mAP": mean_ap, "mAP_present": float(np.mean(present)) if present else float("nan")}
    scores = []
    for metric in TP_METRICS:
        values = [e[metric] for e in per_class.values() if not np.isnan(e[metric])]
        err = float(np.mean(values)) if values else float("nan")
        out[TP_NAMES[metric]] = err
        scores.append(0.0 if np.isnan(err) else 1.0 - min(1.0, err))
    out["NDS"] = float((cfg.mean_ap_weight * mean_ap + sum(scores)) / (cfg.mean_ap_weight + len(TP_METRICS)))
    out["per_class"] = per_class
    out["num_samples"] = len(gt.boxes)
    return out



# ---------------------------------------------------------------------------------------------------- outputs


def to_jsonable(value):
    """Metrics -> JSON: keys as strings (thresholds "0.5"), nan as null, numpy scalars as Python numbers."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (float, np.floating)):
        return None if np.isnan(value) else float(value)
    return value


def write_csv(path: str | Path, metrics: Mapping) -> Path:
    """The per-class table of `evaluate`'s metrics as CSV: class, ground truth and prediction counts, AP at each
    threshold, mean AP, the five TP errors (empty where undefined); a last row "all" with mAP and the mTP errors."""
    import csv

    thresholds = list(next(iter(metrics["per_class"].values()))["AP"])
    header = ["class", "num_gt", "num_pred", *[f"AP@{t:g}m" for t in thresholds], "AP", "ATE", "ASE", "AOE", "AVE",
              "AAE"]  # fmt: skip

    def cell(x):
        if isinstance(x, float):
            return "" if np.isnan(x) else f"{x:.4f}"
        return x

    rows = [[name, c["num_gt"], c["num_pred"], *[c["AP"][t] for t in thresholds], c["mAP"],
             *[c[m] for m in TP_METRICS]] for name, c in metrics["per_class"].items()]  # fmt: skip
    rows.append(["all", sum(r[1] for r in rows), sum(r[2] for r in rows), *[""] * len(thresholds), metrics["mAP"],
                 *[metrics[TP_NAMES[m]] for m in TP_METRICS]])  # fmt: skip
    path = Path(path)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows([[cell(x) for x in row] for row in rows])
    return path
