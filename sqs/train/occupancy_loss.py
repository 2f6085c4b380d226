"""The occupancy loss of GaussianFormer: class-weighted cross-entropy plus Lovász-softmax.

    L = 10 · CE_w(logits, labels) + 1 · Lovász-softmax(softmax(logits), labels)

(GaussianFormer's `OccupancyLoss`, docs/reference-model.md §2.8.) `logits` are the head's raw aggregated sums
(sqs/model/gaussian_to_voxel.py), fed to both terms unscaled.

Labels. The shards hold SurroundOcc's labels: 0 empty, 1-16 classes, 255 noise (sqs/data/surroundocc.py), and the
head's channel c is label c. GaussianFormer renumbers them (0 noise, 1-16 classes, 17 empty); its rules, in
this project's labels:
- noise voxels (its 0, our 255) are removed from both terms (its `occ_mask = label != 0`);
- CE covers every other voxel, empty included, with per-class weights;
- Lovász-softmax leaves out empty voxels (its `ignore=17`, our 0) and averages over the classes present among
  the rest (Berman et al.'s `classes="present"`).

Class weights are GaussianFormer's `manual_class_weight`, listed in its label order, normalised as it does
(18 · w / Σw over all 18 entries, the unused noise weight included, so loss values match its), then moved to
our channels: weight[0] = its empty weight (0.5), weight[c] = its weight of class c for c = 1..16, and, for an
18-channel head (no empty Gaussian, gs144000), weight[17] = its noise weight (never a target, so never used).
`nn.CrossEntropyLoss(weight=...)` divides by the summed weights of the counted voxels, and so does this.
Every channel, the noise channel of an 18-channel head included, is in both softmaxes, as in GaussianFormer.

Layers. GaussianFormer-25600 supervises the last layer only (`apply_loss_type='random_1'`); gs144000 every layer
(`'all'`), and its `OccupancyLoss` returns the plain mean over the layers of each layer's 10 CE + Lovász
(`tot_loss / len(pred_occ)`): `occupancy_loss_over_layers`, with `OccupancyLossConfig.all_layers`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sqs.train.occupancy_loss_config import OccupancyLossConfig

EMPTY = 0
NOISE = 255
# GaussianFormer's manual_class_weight, indexed by ITS labels: 0 noise, 1..16 classes, 17 empty.
GAUSSIANFORMER_CLASS_WEIGHTS = (1.0155, 1.0690, 1.3001, 1.0725, 0.9464, 1.1009, 1.2696, 1.0626, 1.1890, 1.0622,
                                1.0060, 0.8571, 1.0392, 0.9087, 0.8936, 0.8549, 0.8528, 0.5)  # fmt: skip


def class_weights(channels: int = 17) -> Tensor:
    """(channels,) CE weights in the shard's label order (0 empty, 1..16 classes, and 17 GaussianFormer's noise
    channel when `channels` = 18), GaussianFormer's normalisation."""
    if channels not in (17, 18):
        raise ValueError(f"class weights: expected 17 channels (0 empty + 16 classes) or 18 (+ the noise channel), "
                         f"got {channels}")  # fmt: skip
    w = torch.tensor(GAUSSIANFORMER_CLASS_WEIGHTS, dtype=torch.float64)
    w = len(w) * w / w.sum()
    return torch.cat([w[17:], w[1:17], w[:channels - 17]]).float()


def lovasz_grad(gt_sorted: Tensor) -> Tensor:
    """Gradient of the Lovász extension of the Jaccard loss at errors sorted descending (Berman et al. 2018,
    Alg. 1): gt_sorted (P,) float 0/1 in that order -> (P,) weights."""
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])


def _kept(labels: Tensor, ignore: tuple[int, ...]) -> Tensor:
    keep = torch.ones_like(labels, dtype=torch.bool)
    for value in ignore:
        keep &= labels != value
    return keep


def descending_order(errors: Tensor) -> Tensor:
    """(P,) int64 permutation sorting non-negative float errors (P,) descending, ties in index order.

    Non-negative IEEE floats order as their bit patterns read as integers, and an ascending stable sort of
    int64 keys is a radix sort on CPU (several times faster than a float sort, descending or not): so the keys
    are the negated bit patterns. Same order as `errors.sort(descending=True, stable=True)`.
    """
    bits = errors.detach().contiguous().view(torch.int64 if errors.dtype == torch.float64 else torch.int32)
    return (-bits.long()).sort(stable=True).indices


def lovasz_softmax(probs: Tensor, labels: Tensor, ignore: tuple[int, ...] = (EMPTY, NOISE)) -> Tensor:
    """Lovász-softmax over the classes present: probs (P, C) (rows sum to 1), labels (P,) int64.

    Voxels whose label is in `ignore` are left out; for each class c present among the rest, the errors
    |[label = c] - p_c| are sorted descending and dotted with `lovasz_grad`; the result is the mean over those
    classes (0 when nothing is left). The dot product is taken in voxel order (the weights scattered back
    through the sort's permutation), so autograd sees only the (classes, P) errors, no sort or gather.
    """
    keep = _kept(labels, ignore)
    if not keep.all():  # the caller usually passes only kept voxels: no copy then
        probs, labels = probs[keep], labels[keep]
    classes = labels.unique()
    if classes.numel() == 0:
        return probs.sum() * 0.0  # keeps the graph (and DDP's gradient hooks) connected
    fg = (labels[None] == classes[:, None]).to(probs.dtype)  # (classes, P): one contiguous row per class
    errors = (fg - probs.T[classes]).abs()
    weights = torch.empty_like(fg)
    for row_errors, row_fg, row_weights in zip(errors.detach(), fg, weights):
        order = descending_order(row_errors)
        row_weights[order] = lovasz_grad(row_fg[order])
    return (errors * weights).sum(1).mean()


class _CrossEntropyAndRows(torch.autograd.Function):
    """The class-weighted CE over every voxel and a copy of some rows of the same logits (Lovász's voxels), with
    one backward for both: apart, each branch's backward zero-fills its own (P, C) gradient and autograd adds
    the two; here the CE gradient is written once and the rows' gradient added into it in place.

    forward(logits (P, C), labels (P,) int64 (NOISE rows ignored), weight (C,) or None, rows (R,) int64)
        -> (ce: Σ w_y (-log softmax(x)_y) / Σ w_y over the non-noise voxels, logits[rows] (R, C)).
    Same value as `F.cross_entropy(weight=..., ignore_index=NOISE)`; its gradient (softmax - onehot) w_y / Σ w_y.
    """

    @staticmethod
    def forward(ctx, logits, labels, weight, rows):
        counted = labels != NOISE
        target = labels.masked_fill(~counted, 0)
        w = counted.to(logits.dtype) if weight is None else weight[target] * counted
        log_probs = logits.log_softmax(-1)
        w = w / w.sum()
        ce = -(log_probs.gather(1, target[:, None]).squeeze(1) * w).sum()
        ctx.save_for_backward(log_probs, target, w, rows)
        return ce, logits.index_select(0, rows)

    @staticmethod
    def backward(ctx, grad_ce, grad_rows):
        log_probs, target, w, rows = ctx.saved_tensors
        scale = (grad_ce * w)[:, None]
        grad = log_probs.exp().mul_(scale).scatter_add_(1, target[:, None], -scale)
        if grad_rows is not None:
            grad.index_add_(0, rows, grad_rows)
        return grad, None, None, None


def occupancy_loss(logits: Tensor, labels: Tensor, cfg: OccupancyLossConfig = OccupancyLossConfig()) -> dict:
    """logits (B, X, Y, Z, C) raw head sums; labels (B, X, Y, Z) uint8/int in the shard's labels.

    Returns {"loss": weighted total, "ce": CE term, "lovasz": Lovász term} (unweighted terms, for logging).
    CE and the copy of the Lovász voxels' logits share one backward (`_CrossEntropyAndRows`).
    """
    if logits.shape[:-1] != labels.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and labels {tuple(labels.shape)}: expected (B, X, Y, Z, C) "
                         f"and (B, X, Y, Z)")  # fmt: skip
    flat_logits = logits.reshape(-1, logits.shape[-1])
    flat_labels = labels.reshape(-1).long()
    weight = class_weights(flat_logits.shape[1]).to(logits.device, logits.dtype) if cfg.class_weighted else None
    # Softmax only where Lovász looks (non-empty, non-noise voxels, a few percent of the grid): same value.
    rows = _kept(flat_labels, (EMPTY, NOISE)).nonzero().squeeze(1)
    if (flat_labels != NOISE).any():
        ce, kept_logits = _CrossEntropyAndRows.apply(flat_logits, flat_labels, weight, rows)
    else:
        ce, kept_logits = flat_logits.sum() * 0.0, flat_logits[rows]
    lovasz = lovasz_softmax(kept_logits.softmax(-1), flat_labels[rows])
    return {"loss": cfg.ce_weight * ce + cfg.lovasz_weight * lovasz, "ce": ce, "lovasz": lovasz}


def occupancy_loss_over_layers(layer_logits: list[Tensor], labels: Tensor,
                               cfg: OccupancyLossConfig = OccupancyLossConfig()) -> dict:  # fmt: skip
    """GaussianFormer's loss on several decoder layers: each term the plain mean over the layers.

    layer_logits: L tensors (B, X, Y, Z, C), first layer to last; labels (B, X, Y, Z) as in `occupancy_loss`.
    Returns {"loss", "ce", "lovasz"} averaged over the L layers (so "loss" is still ce_weight · ce + lovasz_weight ·
    lovasz), and "loss_last", the last layer's loss (the one a last-layer run reports, for comparison).
    """
    if not layer_logits:
        raise ValueError("occupancy_loss_over_layers: expected the logits of at least one layer, got none")
    per_layer = [occupancy_loss(logits, labels, cfg) for logits in layer_logits]
    mean = {k: sum(terms[k] for terms in per_layer) / len(per_layer) for k in ("loss", "ce", "lovasz")}
    return dict(mean, loss_last=per_layer[-1]["loss"].detach())
