"""SparseBEV's training loss: Hungarian-matched sigmoid focal classification + L1 on the box code, every layer.

For each decoder layer (all weighted equally, as SparseBEV) and each sample, the matcher (sqs/train/matcher.py)
pairs queries with ground-truth boxes; then

    loss_cls  = 2.0  * Σ_{q, c} focal(logit[q, c], [c == label of q's box]) / N_pos   (unmatched queries: all 0)
    loss_bbox = 0.25 * Σ_{matched q} Σ_d w_d |pred[q, d] - target[d]| / N_pos

with focal(x, y) = α_y (1 - p_y)^γ BCE(x, y), α = 0.25, γ = 2 (mmdet's `FocalLoss(use_sigmoid=True)`), the code
weights w = (2, 2, 1, ..., 1), and N_pos the number of ground-truth boxes in the batch, averaged over the data-
parallel workers and at least 1 (SparseBEV's `avg_factor` with `sync_cls_avg_factor=True`).
Query denoising (when the detector ran denoising queries) adds the same two terms for the denoising queries,
each against the box it was made from, normalised by the number of such queries (SparseBEV's `dn_loss_single`,
weight 1).

Departure: nan target numbers (undefined velocities) are masked out of the L1 term alone, where SparseBEV drops
the whole box from it (and never meets one, since mmdetection3d zeroes them first).

Targets come from `make_targets`: SparseBEV's training filters (a detection class, at least one LiDAR point:
the `valid_flag` of its info files, inside the BEV range) and the metric box code.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

from sqs.model.box_coder import CODE_WEIGHTS, encode_boxes
from sqs.train.matcher import HungarianMatcher


def make_targets(boxes: dict, pc_range: Sequence[float], num_lidar_pts: Tensor | None = None) -> dict:
    """One sample's boxes (ShardDataset's `boxes`: centers, sizes, yaws, velocities, labels) -> training targets
    {"labels": (K,) int64, "boxes": (K, 10) float32 metric code}, keeping boxes of a detection class (label >= 0)
    whose centre lies inside pc_range's x/y and, when `num_lidar_pts` (all boxes, (K0,)) is given, with >= 1 point.
    """
    labels = torch.as_tensor(boxes["labels"]).long()
    centers = torch.as_tensor(boxes["centers"]).float().reshape(-1, 3)
    keep = labels >= 0
    keep &= (centers[:, 0] >= pc_range[0]) & (centers[:, 0] <= pc_range[3])
    keep &= (centers[:, 1] >= pc_range[1]) & (centers[:, 1] <= pc_range[4])
    if num_lidar_pts is not None:
        keep &= torch.as_tensor(num_lidar_pts).reshape(-1) > 0
    code = encode_boxes(centers[keep], torch.as_tensor(boxes["sizes"]).float().reshape(-1, 3)[keep],
                        torch.as_tensor(boxes["yaws"]).float().reshape(-1)[keep],
                        torch.as_tensor(boxes["velocities"]).float().reshape(-1, 2)[keep])  # fmt: skip
    return {"labels": labels[keep], "boxes": code}


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Elementwise focal loss of logits against 0/1 targets of the same shape (not reduced)."""
    p = logits.sigmoid()
    pt = (1 - p) * targets + p * (1 - targets)  # the probability of the wrong answer
    weight = (alpha * targets + (1 - alpha) * (1 - targets)) * pt.pow(gamma)
    return F.binary_cross_entropy_with_logits(logits, targets, reduction="none") * weight


def l1_box_loss(pred: Tensor, target: Tensor, code_weights: Tensor) -> Tensor:
    """Σ over pairs and numbers of w_d |pred - target|, nan targets masked. pred, target (M, 10)."""
    known = torch.isfinite(target)
    return ((pred - torch.where(known, target, 0.0)).abs() * code_weights * known).sum()


def mean_over_workers(value: float) -> float:
    """The mean of a number over the data-parallel workers (itself when not distributed)."""
    if not (dist.is_available() and dist.is_initialized()):
        return value
    nccl = dist.get_backend() == "nccl"  # NCCL reduces on the rank's GPU
    t = torch.tensor([value], dtype=torch.float32, device=torch.cuda.current_device() if nccl else "cpu")
    dist.all_reduce(t)
    return t.item() / dist.get_world_size()


class DetectionLoss(nn.Module):
    """forward(output: DetectorOutput, targets: B dicts from `make_targets`) -> dict of scalar tensors:
    "loss" (the sum to minimise), "loss_cls" and "loss_bbox" (last layer), "loss_cls_dn" and "loss_bbox_dn"
    (last layer; nan when no denoising ran), and "num_pos" (the normaliser)."""

    def __init__(self, num_classes: int = 10, cls_weight: float = 2.0, box_weight: float = 0.25,
                 alpha: float = 0.25, gamma: float = 2.0, code_weights: Sequence[float] = CODE_WEIGHTS,
                 matcher: HungarianMatcher | None = None, denoising_weight: float = 1.0):  # fmt: skip
        super().__init__()
        self.num_classes, self.cls_weight, self.box_weight = num_classes, cls_weight, box_weight
        self.alpha, self.gamma, self.denoising_weight = alpha, gamma, denoising_weight
        self.register_buffer("code_weights", torch.tensor(code_weights, dtype=torch.float32), persistent=False)
        self.matcher = matcher or HungarianMatcher(cls_weight, box_weight, alpha, gamma, code_weights)

    def _terms(self, logits: Tensor, boxes: Tensor, labels: Tensor, target_boxes: Tensor, norm: float):
        """Focal over all (query, class) entries with one-hot `labels` (num_classes = background), L1 over the rows
        with a label. logits (M, C), boxes (M, 10), labels (M,), target_boxes (M, 10)."""
        onehot = F.one_hot(labels, self.num_classes + 1)[:, : self.num_classes].to(logits.dtype)
        cls = sigmoid_focal_loss(logits, onehot, self.alpha, self.gamma).sum() / norm
        pos = labels < self.num_classes
        box = l1_box_loss(boxes[pos], target_boxes[pos], self.code_weights.to(boxes.dtype)) / norm
        return self.cls_weight * cls, self.box_weight * box

    def forward(self, output, targets: Sequence[dict]) -> dict:
        num_layers, b, q = output.logits.shape[:3]
        num_pos = max(mean_over_workers(float(sum(len(t["labels"]) for t in targets))), 1.0)
        losses = {"num_pos": torch.tensor(num_pos)}
        total = output.logits.new_zeros(())
        for layer in range(num_layers):
            logits, boxes = output.logits[layer], output.boxes[layer]
            labels = torch.full((b, q), self.num_classes, dtype=torch.long, device=logits.device)
            target_boxes = boxes.new_zeros(b, q, boxes.shape[-1])
            for i, t in enumerate(targets):
                qi, ki = self.matcher(logits[i].detach(), boxes[i].detach(), t["labels"], t["boxes"])
                labels[i, qi] = t["labels"][ki]
                target_boxes[i, qi] = t["boxes"][ki].to(boxes.dtype)
            cls, box = self._terms(logits.flatten(0, 1), boxes.flatten(0, 1), labels.flatten(),
                                   target_boxes.flatten(0, 1), num_pos)  # fmt: skip
            total = total + cls + box
            if layer == num_layers - 1:
                losses["loss_cls"], losses["loss_bbox"] = cls.detach(), box.detach()
        dn = output.denoising
        # Every rank joins this all_reduce, with or without denoising queries (a batch without boxes has none).
        num_dn = max(mean_over_workers(float(dn.valid.sum()) if dn is not None else 0.0), 1.0)
        if dn is not None:
            valid = dn.valid.flatten()
            labels, target_boxes = dn.labels.flatten()[valid], dn.boxes.flatten(0, 1)[valid]
            for layer in range(num_layers):
                logits = output.dn_logits[layer].flatten(0, 1)[valid]
                boxes = output.dn_boxes[layer].flatten(0, 1)[valid]
                cls, box = self._terms(logits, boxes, labels, target_boxes, num_dn)
                total = total + self.denoising_weight * (cls + box)
                if layer == num_layers - 1:
                    losses["loss_cls_dn"], losses["loss_bbox_dn"] = cls.detach(), box.detach()
        for key in ("loss_cls_dn", "loss_bbox_dn"):  # the same keys on every rank (nan: no denoising this step)
            losses.setdefault(key, torch.tensor(float("nan")))
        losses["loss"] = total
        return losses
