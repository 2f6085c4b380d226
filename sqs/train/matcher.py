"""Hungarian matching between box queries and ground-truth boxes (SparseBEV's `HungarianAssigner3D`).

For one sample with Q queries and K ground-truth boxes the cost of pairing query q with box k is

    C[q, k] = 2.0 * focal_cost(logit[q, label_k]) + 0.25 * Σ_d w_d |pred[q, d] - target[k, d]|

- focal_cost (mmdet's `FocalLossCost`, α = 0.25, γ = 2): with p = sigmoid(logit),
  α (1 - p)^γ (-log p) - (1 - α) p^γ (-log(1 - p)), the focal loss of calling the query positive minus that of
  calling it negative;
- the L1 term (`BBox3DL1Cost`) over the 10 numbers of the metric box code (sqs/model/box_coder.py: centre in
  metres, log sizes, sin/cos, velocity), with SparseBEV's code weights w = (2, 2, 1, ..., 1).
`scipy.optimize.linear_sum_assignment` then picks the min(Q, K) pairs of least total cost.

Departure: a ground-truth number that is nan (a velocity nuScenes cannot derive) adds nothing to the L1 cost.
SparseBEV never sees one (mmdetection3d's loader sets such velocities to 0); zero would teach "standing still"
where the truth is unknown.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from sqs.model.box_coder import CODE_WEIGHTS


def focal_cost(logits: Tensor, labels: Tensor, alpha: float = 0.25, gamma: float = 2.0, eps: float = 1e-12) -> Tensor:
    """logits (Q, C), labels (K,) int64 -> (Q, K): positive minus negative focal loss of each query for each label."""
    p = logits.sigmoid()
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return pos[:, labels] - neg[:, labels]


def l1_cost(pred: Tensor, target: Tensor, code_weights: Tensor) -> Tensor:
    """pred (Q, 10), target (K, 10) with nan where unknown, code_weights (10,) -> (Q, K) weighted L1 distances."""
    known = torch.isfinite(target)
    diff = (pred[:, None] - torch.where(known, target, 0.0)[None]).abs() * code_weights
    return (diff * known[None]).sum(-1)


class HungarianMatcher:
    """Optimal one-to-one assignment of queries to ground-truth boxes, per sample.

    Args:
        cls_weight: weight of the focal classification cost (SparseBEV: 2.0).
        box_weight: weight of the L1 box cost (SparseBEV: 0.25).
        alpha, gamma: focal cost parameters (0.25, 2).
        code_weights: per-number weights of the box code (SparseBEV: 2 on x and y, 1 elsewhere).

    __call__(logits (Q, C), boxes (Q, 10) metric code, labels (K,) int64, target_boxes (K, 10)) ->
    (query indices, target indices), two int64 tensors of length min(Q, K) (on the logits' device).
    """

    def __init__(self, cls_weight: float = 2.0, box_weight: float = 0.25, alpha: float = 0.25, gamma: float = 2.0,
                 code_weights: Sequence[float] = CODE_WEIGHTS):  # fmt: skip
        self.cls_weight, self.box_weight, self.alpha, self.gamma = cls_weight, box_weight, alpha, gamma
        self.code_weights = torch.tensor(code_weights, dtype=torch.float32)

    @torch.no_grad()
    def cost(self, logits: Tensor, boxes: Tensor, labels: Tensor, target_boxes: Tensor) -> Tensor:
        """The (Q, K) cost matrix."""
        w = self.code_weights.to(boxes.device, boxes.dtype)
        cls = focal_cost(logits.float(), labels, self.alpha, self.gamma)
        return self.cls_weight * cls + self.box_weight * l1_cost(boxes.float(), target_boxes.float(), w.float())

    @torch.no_grad()
    def __call__(self, logits: Tensor, boxes: Tensor, labels: Tensor, target_boxes: Tensor) -> tuple[Tensor, Tensor]:
        device = logits.device
        if len(labels) == 0 or len(logits) == 0:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, empty
        cost = self.cost(logits, boxes, labels, target_boxes)
        # SparseBEV's guard: a non-finite cost (a diverged prediction) must not break the solver.
        cost = torch.nan_to_num(cost, nan=100.0, posinf=100.0, neginf=-100.0).cpu().numpy()
        rows, cols = linear_sum_assignment(cost)
        return (torch.as_tensor(rows, dtype=torch.long, device=device),
                torch.as_tensor(cols, dtype=torch.long, device=device))  # fmt: skip
