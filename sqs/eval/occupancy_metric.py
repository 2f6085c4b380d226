"""Occupancy metrics as SurroundOcc and GaussianFormer report them: geometric IoU and semantic mIoU.

Labels are the shard's SurroundOcc labels (0 empty, 1-16 classes, 255 noise). Counts are accumulated over the
whole evaluation set (not averaged per sample), on the voxels whose ground truth is not noise:
- per class c in 1..16: TP_c = #(gt = c and pred = c), and IoU_c = TP_c / (#gt=c + #pred=c - TP_c);
- mIoU = the mean of IoU_c over the 16 semantic classes; a class with no ground-truth voxel in the whole set
  (an absent class) counts as IoU 1 even where it is predicted, as GaussianFormer's `misc/metric_util.py`
  `MeanIoU` does; SurroundOcc's `cm_to_ious` would score it 0. On nuScenes val every class occurs and the two
  agree; docs/reference-model.md section 2.9 says why sqs keeps GaussianFormer's;
- mIoU-present = the mean over the classes with ground truth only, which is what a small or synthetic set
  should be judged by (sqs/eval/report.py makes it the headline wherever a class is absent);
- geometric IoU: the same with "occupied" = label != 0 on both sides (GaussianFormer's `total_*[-1]`,
  SurroundOcc's class-0 row); 1 when neither side has an occupied voxel (GaussianFormer would give NaN).
Both are reported in percent, as in the papers' tables. Predictions are class indices in the same labels
(the argmax of the head's channels, channel c = label c); a prediction of 17 (the noise channel of a model
without the empty Gaussian, paper_gs144000) is occupied and of no class.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import torch

from sqs.data.surroundocc import CLASSES, NOISE

SEMANTIC = tuple(range(1, 17))


class OccupancyMetric:
    """Accumulates TP / ground truth / predicted voxel counts; `update` per batch, `compute` at the end."""

    def __init__(self):
        self.tp = np.zeros(17, dtype=np.int64)  # index 0: geometry (occupied), 1..16: classes
        self.gt = np.zeros(17, dtype=np.int64)
        self.pred = np.zeros(17, dtype=np.int64)
        self.samples = 0  # update calls (one per sample in sqs.train.finetune_occupancy.evaluate)

    def update(self, pred, target) -> None:
        """pred, target: integer arrays or tensors of the same shape (any), labels as above."""
        pred = pred.cpu().numpy() if isinstance(pred, torch.Tensor) else np.asarray(pred)
        target = target.cpu().numpy() if isinstance(target, torch.Tensor) else np.asarray(target)
        if pred.shape != target.shape:
            raise ValueError(f"pred {pred.shape} and target {target.shape}: expected the same shape")
        self.samples += 1
        keep = target != NOISE
        p, t = pred[keep].astype(np.int64), target[keep].astype(np.int64)
        # Confusion counts in one pass: bincount over (gt, pred) pairs, gt in the 17 labels, pred in 18 columns:
        # a prediction above 16 (GaussianFormer-144000's noise channel, 17) is occupied but of no class, as in
        # GaussianFormer's MeanIoU, where only the empty label counts as free.
        p = np.where(p > 16, 17, np.maximum(p, 0))
        hist = np.bincount(t * 18 + p, minlength=17 * 18).reshape(17, 18)
        diag = np.diag(hist[:, :17])
        self.tp[1:] += diag[1:]
        self.gt[1:] += hist.sum(1)[1:]
        self.pred[1:] += hist.sum(0)[1:17]
        self.tp[0] += hist[1:, 1:].sum()
        self.gt[0] += hist[1:].sum()
        self.pred[0] += hist[:, 1:].sum()

    def merge(self, other: OccupancyMetric) -> None:
        """Add another accumulator's counts (e.g. from another worker)."""
        self.tp += other.tp
        self.gt += other.gt
        self.pred += other.pred
        self.samples += other.samples

    def per_class(self) -> list[dict]:
        """One row per semantic class: class, iou (percent), tp, gt, pred voxel counts."""
        rows = []
        for c in SEMANTIC:
            union = self.gt[c] + self.pred[c] - self.tp[c]
            iou = 1.0 if self.gt[c] == 0 else self.tp[c] / union
            rows.append({"class": CLASSES[c], "iou": 100.0 * float(iou), "tp": int(self.tp[c]),
                         "gt": int(self.gt[c]), "pred": int(self.pred[c])})  # fmt: skip
        return rows

    def compute(self) -> dict:
        """{"iou": geometric IoU %, "miou": mIoU % over the 16 classes (absent ones at 100), "miou_present": the
        mean over the classes with ground truth only (NaN when none has), "per_class": {name: IoU %}, "absent":
        the names of the classes with no ground-truth voxel, in class order}."""
        union = self.gt[0] + self.pred[0] - self.tp[0]
        iou = 1.0 if union == 0 else self.tp[0] / union
        rows = self.per_class()
        present = [r["iou"] for r in rows if r["gt"] > 0]
        return {"iou": 100.0 * float(iou), "miou": float(np.mean([r["iou"] for r in rows])),
                "miou_present": float(np.mean(present)) if present else float("nan"),
                "per_class": {r["class"]: r["iou"] for r in rows},
                "absent": [r["class"] for r in rows if r["gt"] == 0]}  # fmt: skip

    def write_csv(self, path: str | Path) -> None:
        """per_class.csv: class, iou, tp, gt, pred; then the rows "geometry" (IoU) and "mean" (mIoU)."""
        result = self.compute()
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=["class", "iou", "tp", "gt", "pred"])
            writer.writeheader()
            writer.writerows(self.per_class())
            writer.writerow({"class": "geometry", "iou": result["iou"], "tp": int(self.tp[0]),
                             "gt": int(self.gt[0]), "pred": int(self.pred[0])})  # fmt: skip
            writer.writerow({"class": "mean", "iou": result["miou"], "tp": "", "gt": "", "pred": ""})
