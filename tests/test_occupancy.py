"""Occupancy fine-tuning: Gaussian-to-voxel splatting, the loss, the metrics, the model, the export store, and a
short fine-tune that learns."""

import csv
import json
import math
from dataclasses import asdict, replace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import zarr

from sqs.data.dataset import ShardDataset
from sqs.data.ingest import SAMPLES_SCHEMA
from sqs.data.surroundocc import GRID
from sqs.data.shard import write_shard
from sqs.eval.occupancy_metric import OccupancyMetric
from sqs.model.gaussian_to_voxel import GaussianToVoxel, _chunks, inverse_covariance, splat_semantics, voxel_radius
from sqs.model.gaussians import AnchorLayout, Gaussians, decode_anchor
from sqs.model.interaction import PretrainedQueries
from sqs.model.interaction_config import InteractionConfig
from sqs.model.occupancy_model import OCCUPANCY_PRESETS, OccupancyConfig, OccupancyModel
from sqs.model.pretrainer import SQSPretrainer
from sqs.model.pretrainer_config import PRESETS
from sqs.train.occupancy_loss import (GAUSSIANFORMER_CLASS_WEIGHTS, class_weights, descending_order, lovasz_grad,
                                      lovasz_softmax, occupancy_loss)  # fmt: skip
from sqs.train.occupancy_loss_config import OccupancyLossConfig

OPTICAL_TO_LIDAR = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
H, W = 32, 88
TINY_NET = dict(depth=18, num_gaussians=120, embed_dims=32, ffn_dims=64, scale_range=(0.08, 1.0))


def random_gaussians(g, extent, lo, scale_max, dtype=torch.float64, classes=3):
    means = torch.rand(g, 3, dtype=dtype) * torch.tensor(extent, dtype=dtype) + torch.tensor(lo, dtype=dtype)
    scales = 0.08 + torch.rand(g, 3, dtype=dtype) * (scale_max - 0.08)
    quats = torch.nn.functional.normalize(torch.randn(g, 4, dtype=dtype), dim=-1)
    return means, scales, quats, torch.rand(g, dtype=dtype), torch.rand(g, classes, dtype=dtype)


def brute_force_splat(means, scales, quats, opacities, semantics, pc_min, voxel_size, grid):
    """GaussianFormer's rule as a plain loop over Gaussians x voxels."""
    out = torch.zeros(math.prod(grid), semantics.shape[1], dtype=means.dtype)
    cov_inv = inverse_covariance(scales, quats)
    for g in range(means.shape[0]):
        r = max(1, math.ceil(3 * scales[g].max().item() / voxel_size))
        m = [min(max(math.floor((means[g, a].item() - pc_min[a]) / voxel_size), 0), grid[a] - 1) for a in range(3)]
        for x in range(grid[0]):
            for y in range(grid[1]):
                for z in range(grid[2]):
                    if max(abs(x - m[0]), abs(y - m[1]), abs(z - m[2])) > r:
                        continue
                    p = torch.tensor([pc_min[0] + (x + 0.5) * voxel_size, pc_min[1] + (y + 0.5) * voxel_size,
                                      pc_min[2] + (z + 0.5) * voxel_size], dtype=means.dtype)  # fmt: skip
                    d = p - means[g]
                    weight = opacities[g] * torch.exp(-0.5 * d @ cov_inv[g] @ d)
                    out[(x * grid[1] + y) * grid[2] + z] += weight * semantics[g]
    return out


# -- splatting --------------------------------------------------------------------------------------------------


def test_splatting_equals_a_brute_force_sum_over_gaussians_and_voxels():
    torch.manual_seed(0)
    grid, pc_min, vs = (10, 8, 6), (-2.5, -2.0, -1.5), 0.5
    gaussians = random_gaussians(30, (5.0, 4.0, 3.0), pc_min, 0.9)
    means, scales = gaussians[0], gaussians[1]
    means[0] = torch.tensor([-2.5, -2.0, -1.5], dtype=torch.float64)  # on the grid's corner
    scales[1] = torch.tensor([3.0, 0.1, 0.2], dtype=torch.float64)  # a box wider than the grid
    ref = brute_force_splat(*gaussians, pc_min, vs, grid)
    for chunk in (1, 97, 1 << 20):  # one Gaussian per chunk, ragged chunks, one chunk
        out = splat_semantics(*gaussians, pc_min, vs, grid, pairs_per_chunk=chunk)
        torch.testing.assert_close(out, ref, atol=1e-12, rtol=0)


def test_splatting_gradients_are_exact():
    torch.manual_seed(1)
    grid, pc_min = (6, 5, 4), (-1.5, -1.25, -1.0)
    inputs = [t.requires_grad_() for t in random_gaussians(8, (3.0, 2.5, 2.0), pc_min, 0.5)]
    assert torch.autograd.gradcheck(lambda *t: splat_semantics(*t, pc_min, 0.5, grid, pairs_per_chunk=40), inputs,
                                   fast_mode=True)


def autograd_splat(means, scales, quats, opacities, semantics, pc_min, voxel_size, grid, pairs_per_chunk):
    """The splatting's earlier formulation, restated: each chunk's (n x O, C) contributions built and summed with
    plain autograd (the hand-written backward of `_Splat` must equal its gradients)."""
    lo = means.new_tensor(pc_min)
    cov_inv = inverse_covariance(scales, quats)
    radius = voxel_radius(scales, voxel_size)
    centre = torch.minimum(torch.floor((means.detach() - lo) / voxel_size).long().clamp_min(0),
                           torch.tensor(grid) - 1)  # fmt: skip
    out = means.new_zeros(math.prod(grid), semantics.shape[1])
    for rows, offsets, flat, valid in _chunks(centre, radius, grid, voxel_size, pairs_per_chunk):
        a = cov_inv[rows]
        d0 = lo + (centre[rows].to(means.dtype) + 0.5) * voxel_size - means[rows]
        a_d0 = (a @ d0[:, :, None]).squeeze(-1)
        o = offsets.to(means.dtype)
        quad = torch.stack([o[:, 0] ** 2, o[:, 1] ** 2, o[:, 2] ** 2, 2 * o[:, 0] * o[:, 1], 2 * o[:, 1] * o[:, 2],
                            2 * o[:, 0] * o[:, 2]])  # fmt: skip
        a6 = torch.stack([a[:, 0, 0], a[:, 1, 1], a[:, 2, 2], a[:, 0, 1], a[:, 1, 2], a[:, 0, 2]], 1)
        maha = (d0 * a_d0).sum(-1, keepdim=True) + 2 * a_d0 @ o.T + a6 @ quad
        weight = opacities[rows][:, None] * torch.exp(-0.5 * maha) * valid
        out = out.index_add(0, flat.flatten(), (weight[..., None] * semantics[rows][:, None]).flatten(0, 1))
    return out


def test_the_hand_written_splatting_backward_equals_autograd_of_the_pair_sum():
    torch.manual_seed(4)
    grid, pc_min, vs = (10, 8, 6), (-2.5, -2.0, -1.5), 0.5
    gaussians = random_gaussians(40, (5.0, 4.0, 3.0), pc_min, 0.9, classes=5)
    gaussians[0][0] = torch.tensor([-2.5, -2.0, -1.5], dtype=torch.float64)  # pairs outside the grid
    upstream = torch.randn(math.prod(grid), 5, dtype=torch.float64)
    for chunk in (1, 97, 1 << 20):
        for wanted in ((True,) * 5, (True, False, False, False, False), (False, True, True, False, False),
                       (False, False, False, True, False), (False, False, False, False, True)):  # fmt: skip
            ours = [t.clone().requires_grad_(w) for t, w in zip(gaussians, wanted)]
            ref = [t.clone().requires_grad_(w) for t, w in zip(gaussians, wanted)]
            out = splat_semantics(*ours, pc_min, vs, grid, pairs_per_chunk=chunk)
            expected = autograd_splat(*ref, pc_min, vs, grid, chunk)
            torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)
            (out * upstream).sum().backward()
            (expected * upstream).sum().backward()
            for a, b, w in zip(ours, ref, wanted):
                assert (a.grad is None) == (not w)
                if w:
                    torch.testing.assert_close(a.grad, b.grad, atol=1e-10, rtol=1e-10)
    # With a lead channel (the head's empty logits) written as column 0: the concatenation, values and gradients.
    ours = [t.clone().requires_grad_() for t in (*gaussians, upstream[:, 0])]
    ref = [t.clone().requires_grad_() for t in (*gaussians, upstream[:, 0])]
    out = splat_semantics(*ours[:5], pc_min, vs, grid, pairs_per_chunk=97, lead=ours[5])
    expected = torch.cat([ref[5][:, None], autograd_splat(*ref[:5], pc_min, vs, grid, 97)], 1)
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)
    weights = torch.randn_like(out)
    (out * weights).sum().backward()
    (expected * weights).sum().backward()
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a.grad, b.grad, atol=1e-10, rtol=1e-10)


def test_the_head_adds_a_learnable_empty_gaussian_to_channel_zero():
    torch.manual_seed(2)
    grid, pc_min = (8, 8, 4), (-2.0, -2.0, -1.0)
    head = GaussianToVoxel(pc_min, 0.5, grid)
    means, scales, quats, opacities, semantics = random_gaussians(5, (4.0, 4.0, 2.0), pc_min, 0.6, torch.float32, 16)
    g = Gaussians(means[None], quats[None], scales[None], opacities[None], None, semantics[None])
    logits = head(g)
    assert logits.shape == (1, *grid, 17)
    axes = [lo + 0.5 * (torch.arange(n) + 0.5) for lo, n in zip(pc_min, grid)]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
    z = (centres - torch.tensor([0.0, 0.0, -1.0])) / torch.tensor([100.0, 100.0, 8.0])
    empty = 10 * torch.exp(-0.5 * (z**2).sum(-1))
    torch.testing.assert_close(logits[0, ..., 0], empty)
    torch.testing.assert_close(logits[0, ..., 1:].reshape(-1, 16),
                               splat_semantics(means, scales, quats, opacities, semantics, pc_min, 0.5, grid))
    logits[..., 0].sum().backward()
    assert head.empty_scalar.grad is not None and head.empty_scalar.grad > 0


def test_semantic_anchors_decode_with_softplus_and_no_colour():
    layout = AnchorLayout(num_semantics=16, has_color=False)
    assert layout.dims == 11 + 16 and list(layout.parts()) == ["xyz", "scale", "quat", "opacity", "semantics"]
    anchor = torch.zeros(1, 2, layout.dims)
    anchor[..., layout.quat] = torch.tensor([1.0, 0, 0, 0])
    g = decode_anchor(anchor, layout, (-50, -50, -5, 50, 50, 3), (0.08, 0.64))
    assert g.colors is None and g.semantics.shape == (1, 2, 16)
    torch.testing.assert_close(g.semantics, torch.full((1, 2, 16), math.log(2.0)))
    assert AnchorLayout().dims == 14 and AnchorLayout(3).dims == 59  # the pre-training layouts are unchanged


# -- loss -------------------------------------------------------------------------------------------------------


def test_lovasz_of_hard_predictions_is_one_minus_the_mean_class_iou():
    labels = torch.tensor([1, 1, 2, 2, 2, 3, 0, 0, 255])
    pred = torch.tensor([1, 2, 2, 2, 1, 3, 1, 0, 2])
    probs = torch.nn.functional.one_hot(pred, 5).double()
    # Without empty (0) and noise (255) voxels: class 1: TP 1, FP 1, FN 1 -> IoU 1/3; class 2: TP 2, FP 1, FN 1
    # -> 1/2; class 3: 1. Classes absent from the labels (4) do not count.
    expected = 1 - (1 / 3 + 1 / 2 + 1) / 3
    assert lovasz_softmax(probs, labels).item() == pytest.approx(expected)


def jaccard_loss(errors_set: set, fg: set) -> float:
    """Δ_J of a set of mispredicted voxels: |M| / |fg ∪ M| (Berman et al. 2018, Eq. 5)."""
    return len(errors_set) / len(fg | errors_set) if errors_set or fg else 0.0


def test_lovasz_equals_the_lovasz_extension_computed_directly():
    torch.manual_seed(3)
    labels = torch.tensor([1, 2, 1, 3, 3, 1, 0, 2])
    probs = torch.randn(8, 4, dtype=torch.float64).softmax(-1)
    keep = labels != 0
    losses = []
    for c in labels[keep].unique().tolist():
        fg = (labels[keep] == c).double()
        errors = (fg - probs[keep, c]).abs()
        order = errors.argsort(descending=True).tolist()
        fg_set = {i for i in range(len(fg)) if fg[i] == 1}
        # Lovász extension: Σ_i e_(i) (Δ({1..i}) - Δ({1..i-1})), e sorted descending.
        steps = [jaccard_loss(set(order[:i + 1]), fg_set) - jaccard_loss(set(order[:i]), fg_set)
                 for i in range(len(order))]  # fmt: skip
        losses.append(sum(errors[order[i]].item() * steps[i] for i in range(len(order))))
    assert lovasz_softmax(probs, labels).item() == pytest.approx(sum(losses) / len(losses))


def test_the_loss_is_gaussianformers_in_its_own_label_convention():
    """Our labels (0 empty, 255 noise) and channels equal GaussianFormer's (0 noise, 17 empty) after remapping:
    its noise channel never wins a softmax it is not in, so it is given -inf."""
    torch.manual_seed(4)
    labels = torch.randint(0, 17, (1, 4, 5, 3), dtype=torch.uint8)
    labels[0, 0, 0] = 255
    logits = torch.randn(1, 4, 5, 3, 17, dtype=torch.float64) * 3
    ours = occupancy_loss(logits, labels)
    gf_labels = torch.where(labels == 0, 17, torch.where(labels == 255, 0, labels)).long().flatten()
    gf_logits = torch.cat([torch.full((60, 1), -torch.inf, dtype=torch.float64), logits.reshape(-1, 17)[:, 1:],
                           logits.reshape(-1, 17)[:, :1]], 1)  # fmt: skip
    w = torch.tensor(GAUSSIANFORMER_CLASS_WEIGHTS, dtype=torch.float64)
    mask = gf_labels != 0  # GaussianFormer's occ_mask
    ce = torch.nn.functional.cross_entropy(gf_logits[mask], gf_labels[mask], weight=18 * w / w.sum())
    probs = gf_logits[mask].softmax(-1)
    lov = lovasz_softmax(probs, gf_labels[mask], ignore=(17,))
    assert ours["ce"].item() == pytest.approx(ce.item())
    assert ours["lovasz"].item() == pytest.approx(lov.item())
    assert ours["loss"].item() == pytest.approx(10 * ce.item() + lov.item())
    assert class_weights()[0].item() == pytest.approx(18 * 0.5 / sum(GAUSSIANFORMER_CLASS_WEIGHTS))


def sorted_lovasz(probs, labels, ignore=(0, 255)):
    """The earlier Lovász-softmax, restated: one float sort per class, the sorted errors dotted with lovasz_grad."""
    keep = torch.ones_like(labels, dtype=torch.bool)
    for value in ignore:
        keep &= labels != value
    probs, labels = probs[keep], labels[keep]
    losses = []
    for c in labels.unique().tolist():
        fg = (labels == c).to(probs.dtype)
        errors_sorted, perm = (fg - probs[:, c]).abs().sort(descending=True)
        losses.append(errors_sorted @ lovasz_grad(fg[perm]))
    return torch.stack(losses).mean()


def masked_loss(logits, labels, weighted=True):
    """The earlier occupancy loss, restated: CE over a copy of the non-noise rows, Lovász by `sorted_lovasz`."""
    flat, lab = logits.reshape(-1, 17), labels.reshape(-1).long()
    valid = lab != 255
    weight = class_weights().double() if weighted else None
    ce = torch.nn.functional.cross_entropy(flat[valid], lab[valid], weight=weight)
    keep = valid & (lab != 0)
    return 10 * ce + sorted_lovasz(flat[keep].softmax(-1), lab[keep])


@pytest.mark.parametrize("noise,weighted", [(0, True), (7, True), (7, False)])
def test_the_loss_equals_its_earlier_formulation_in_values_and_gradients(noise, weighted):
    torch.manual_seed(5)
    labels = torch.randint(0, 17, (1, 6, 5, 4), dtype=torch.uint8)
    labels.view(-1)[torch.randperm(labels.numel())[:noise]] = 255
    logits = (torch.randn(1, 6, 5, 4, 17, dtype=torch.float64) * 3).requires_grad_()
    ours = occupancy_loss(logits, labels, OccupancyLossConfig(class_weighted=weighted))["loss"]
    (grad,) = torch.autograd.grad(ours, logits)
    ref = masked_loss(logits, labels, weighted)
    (ref_grad,) = torch.autograd.grad(ref, logits)
    torch.testing.assert_close(ours, ref, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(grad, ref_grad, atol=1e-12, rtol=1e-12)
    # Lovász alone, over voxels it must drop itself (empty and noise passed in): values and gradients.
    probs = torch.randn(300, 17, dtype=torch.float64).softmax(-1).requires_grad_()
    lab = torch.randint(0, 17, (300,))
    lab[:noise] = 255
    ours, ref = lovasz_softmax(probs, lab), sorted_lovasz(probs, lab)
    torch.testing.assert_close(ours, ref, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(torch.autograd.grad(ours, probs)[0], torch.autograd.grad(ref, probs)[0], atol=1e-12,
                               rtol=1e-12)  # fmt: skip


def test_an_all_noise_batch_gives_a_zero_loss_with_zero_gradients():
    logits = torch.randn(1, 3, 2, 2, 17, dtype=torch.float64, requires_grad=True)
    terms = occupancy_loss(logits, torch.full((1, 3, 2, 2), 255, dtype=torch.uint8))
    assert terms["loss"].item() == 0.0
    terms["loss"].backward()
    assert torch.equal(logits.grad, torch.zeros_like(logits))


def test_the_descending_order_is_a_stable_descending_float_sort():
    for dtype in (torch.float32, torch.float64):
        errors = torch.rand(500, dtype=dtype).round(decimals=2)  # many ties
        errors[:4] = 0.0
        assert torch.equal(descending_order(errors), errors.sort(descending=True, stable=True).indices)


# -- metrics ----------------------------------------------------------------------------------------------------


def test_iou_and_miou_equal_hand_computed_values(tmp_path):
    # 12 voxels over two "samples"; 255 = noise, ignored whatever is predicted there.
    target = np.array([[0, 0, 4, 4, 4, 11], [11, 11, 0, 255, 255, 13]])
    pred = np.array([[0, 4, 4, 4, 0, 11], [11, 0, 13, 4, 0, 13]])
    metric = OccupancyMetric()
    metric.update(pred[0], target[0])
    metric.update(torch.from_numpy(pred[1]), torch.from_numpy(target[1]))
    result = metric.compute()
    # Occupied (label != 0) among the 10 non-noise voxels: gt {2,3,4,5,6,7,11}, pred {1,2,3,5,6,8,11} (indices in
    # the flattened 12) -> TP 5, FP 2, FN 2 -> IoU 5/9.
    assert result["iou"] == pytest.approx(100 * 5 / 9)
    # car (4): gt 3, pred 3, TP 2 -> 2/4; driveable_surface (11): gt 3, pred 2, TP 2 -> 2/3; sidewalk (13): gt 1,
    # pred 2, TP 1 -> 1/2; the 13 classes never in the ground truth count 1 (GaussianFormer's rule).
    per = result["per_class"]
    assert per["car"] == pytest.approx(50.0) and per["driveable_surface"] == pytest.approx(200 / 3)
    assert per["sidewalk"] == pytest.approx(50.0) and per["barrier"] == 100.0
    assert result["miou"] == pytest.approx(100 * (0.5 + 2 / 3 + 0.5 + 13) / 16)
    assert result["miou_present"] == pytest.approx(100 * (0.5 + 2 / 3 + 0.5) / 3)
    metric.write_csv(tmp_path / "per_class.csv")
    rows = list(csv.DictReader(open(tmp_path / "per_class.csv")))
    assert [r["class"] for r in rows][:2] == ["barrier", "bicycle"] and len(rows) == 18
    car = next(r for r in rows if r["class"] == "car")
    assert (car["tp"], car["gt"], car["pred"]) == ("2", "3", "3")
    assert float(rows[-2]["iou"]) == pytest.approx(100 * 5 / 9) and rows[-1]["class"] == "mean"


def test_an_absent_class_scores_100_even_where_predicted_as_gaussianformer_counts_it():
    # docs/reference-model.md 2.9: GaussianFormer's MeanIoU gives a class with no labelled voxel IoU 1, even where
    # it is predicted (SurroundOcc's cm_to_ious would give 0). 4 voxels: gt car car car empty; pred car truck
    # truck empty. car (4): TP 1, gt 3, pred 1 -> 1/3; truck (10): gt 0, pred 2 -> absent, 100; the other 14
    # classes are absent and unpredicted -> 100.
    metric = OccupancyMetric()
    metric.update(np.array([4, 10, 10, 0]), np.array([4, 4, 4, 0]))
    result = metric.compute()
    assert result["per_class"]["car"] == pytest.approx(100 / 3) and result["per_class"]["truck"] == 100.0
    assert result["miou"] == pytest.approx(100 * (1 / 3 + 15) / 16)
    assert result["miou_present"] == pytest.approx(100 / 3)
    assert "truck" in result["absent"] and "car" not in result["absent"] and len(result["absent"]) == 15


def test_a_noise_channel_prediction_is_occupied_and_of_no_class():
    # gs144000's 18th channel (17): GaussianFormer's MeanIoU counts it occupied (not empty) and as no class.
    # gt car car empty empty; pred 17 car 17 empty -> occupied TP 2, FP 1, FN 0: IoU 2/3; car TP 1, gt 2, pred 1.
    metric = OccupancyMetric()
    metric.update(np.array([17, 4, 17, 0]), np.array([4, 4, 0, 0]))
    result = metric.compute()
    assert result["iou"] == pytest.approx(100 * 2 / 3)
    assert result["per_class"]["car"] == pytest.approx(50.0)


# -- the model ----------------------------------------------------------------------------------------------------


def two_cameras(batch=1):
    f = 60.0 * W / 176
    intrinsics = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]).repeat(batch, 2, 1, 1)
    cam2lidar = torch.eye(4).repeat(batch, 2, 1, 1)
    cam2lidar[:, 0, :3, :3] = OPTICAL_TO_LIDAR
    cam2lidar[:, 1, :3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0])) @ OPTICAL_TO_LIDAR
    cam2lidar[:, :, 2, 3] = 1.5
    return intrinsics, cam2lidar


def test_the_model_predicts_the_grid_and_its_gradients_reach_interaction_head_and_backbone():
    torch.manual_seed(5)
    net = replace(OCCUPANCY_PRESETS["demo"].net, **TINY_NET)
    cfg = OccupancyConfig(net=net, interaction=InteractionConfig(enabled=True, k=4, num_heads=4, layers=(1,),
                                                                 gaussian_dims=16, param_dims=14))  # fmt: skip
    model = OccupancyModel(cfg)
    assert model.placement == (1,) and list(model.interactions) == ["1"]
    images = torch.randint(0, 255, (1, 2, H, W, 3), dtype=torch.uint8)
    intrinsics, cam2lidar = two_cameras()
    g = 40
    pretrained = PretrainedQueries(torch.randn(1, g, 16).half(), torch.rand(1, g, 14), torch.rand(1, g, 3) * 40 - 20,
                                   torch.ones(1, g, dtype=torch.bool))  # fmt: skip
    out = model(images, intrinsics, cam2lidar, pretrained)
    assert out.logits.shape == (1, *GRID, 17) and out.gaussians.semantics.shape == (1, 120, 16)
    labels = torch.zeros(1, *GRID, dtype=torch.uint8)
    labels[0, 90:110, 90:110, 3:5] = 11
    occupancy_loss(out.logits, labels)["loss"].backward()
    for name in ("interactions.1.pos_mlp.0.weight", "interactions.1.k_proj.weight", "head.empty_scalar",
                 "net.anchors.anchor", "net.backbone.layer4.0.conv1.weight", "net.fpn.lateral.0.weight"):
        p = dict(model.named_parameters()).get(name)
        if p is None:  # FPN parameter names are the FPN's business: take any of its weights
            p = next(q for n, q in model.named_parameters() if n.startswith(name.rsplit(".", 3)[0]))
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    with pytest.raises(ValueError, match="pretrained"):
        model(images, intrinsics, cam2lidar)
    plain = OccupancyModel(replace(cfg, interaction=InteractionConfig()))
    assert not plain.interactions and plain(images, intrinsics, cam2lidar).logits.shape == (1, *GRID, 17)


def test_the_backbone_loads_from_a_pretrained_state_and_a_mismatch_is_named():
    net = replace(OCCUPANCY_PRESETS["demo"].net, **TINY_NET)
    model = OccupancyModel(OccupancyConfig(net=net))
    pre = SQSPretrainer(replace(PRESETS["demo"], depth=18, embed_dims=32, num_gaussians=50, ffn_dims=64))
    model.load_backbone(pre.state_dict())
    for k, v in pre.backbone.state_dict().items():
        torch.testing.assert_close(model.net.backbone.state_dict()[k], v)
    wide = SQSPretrainer(replace(PRESETS["demo"], depth=18, embed_dims=64, num_gaussians=50))
    with pytest.raises(ValueError, match="fpn weights do not fit"):
        model.load_backbone(wide.state_dict(), "wide.pt")


# -- data, export, fine-tuning -------------------------------------------------------------------------------------


def write_dataset(root, samples=4, seed=0):
    """An ingest-like folder: 2 shards, 2 cameras of H x W, occupancy with ground, a car and noise; the last
    sample is `val`."""
    rng = np.random.default_rng(seed)
    intrinsics, cam2lidar = (t[0].double().numpy() for t in two_cameras())
    names = ["shard_00000_test.zarr", "shard_00001_test.zarr"]
    rows = []
    (root / "shards").mkdir(parents=True)
    for si, name in enumerate(names):
        idx = [i for i in range(samples) if i % 2 == si]
        occ = np.zeros((len(idx), *GRID), np.uint8)
        occ[:, :, :, 3] = 11  # driveable surface everywhere
        occ[:, 40:80, :, 3:5] = 13  # a sidewalk
        occ[:, 110:114, 96:100, 5:8] = 4  # a car
        occ[:, 70:72, 70:72, 5] = 255  # noise
        tokens = [f"tok{i}" for i in idx]
        arrays = {
            "images": rng.integers(0, 255, (len(idx), 2, H, W, 3), dtype=np.uint8),
            "depth": np.zeros((len(idx), 2, H, W), np.float16),
            "intrinsics": np.repeat(intrinsics[None], len(idx), 0),
            "cam2lidar": np.repeat(cam2lidar[None], len(idx), 0),
            "lidar2ego": np.repeat(np.eye(4)[None], len(idx), 0),
            "ego2global": np.repeat(np.eye(4)[None], len(idx), 0),
            "timestamps": np.arange(len(idx), dtype=np.int64), "occupancy": occ,
        }  # fmt: skip
        write_shard(root / "shards" / name, arrays, {"tokens": tokens, "cameras": ["CAM_FRONT", "CAM_BACK"]})
        for r, i in enumerate(idx):
            split = "val" if i == samples - 1 else "train"
            no_boxes = {col: [] for col in SAMPLES_SCHEMA.names if col.startswith("box_")}
            rows.append({"token": f"tok{i}", "scene": "s", "timestamp": i, "split": split, "shard": name, "row": r,
                         **no_boxes})
    pq.write_table(pa.Table.from_pylist(rows, schema=SAMPLES_SCHEMA), root / "samples.parquet")
    return root


PRE_NET = replace(PRESETS["demo"], depth=18, embed_dims=32, ffn_dims=64, num_gaussians=60, scale_range=(0.1, 1.0))


@pytest.fixture(scope="module")
def exported(ray_session, tmp_path_factory):
    """(dataset folder, pretrain folder, export folder, export summary) with a random 'pre-trained' model."""
    from sqs.infer.export import export
    from sqs.infer.export_config import ExportConfig

    root = tmp_path_factory.mktemp("occupancy")
    data = write_dataset(root / "dataset")
    torch.manual_seed(6)
    model = SQSPretrainer(PRE_NET).eval()
    first = ShardDataset(data)[0]
    with torch.no_grad():  # a threshold inside the first sample's opacities keeps some Gaussians, drops others
        out = model(first["images"][None], first["intrinsics"][None].float(), first["cam2lidar"][None].float())
    opacities = out.gaussians.opacities[0].sort().values
    middle = opacities[15:45]
    gap = int((middle[1:] - middle[:-1]).argmax())  # the widest gap: no Gaussian sits near the threshold
    alpha = float(middle[gap] + middle[gap + 1]) / 2
    (root / "pre").mkdir()
    torch.save(model.state_dict(), root / "pre" / "model.pt")
    (root / "pre" / "config.json").write_text(json.dumps({"pretrain": {"model": asdict(PRE_NET),
                                                                        "input_size": [H, W]}}))  # fmt: skip
    summary = export(root / "pre", data, root / "export", ExportConfig(alpha_thresh=alpha, workers=1))
    return data, root / "pre", root / "export", summary


def test_the_export_store_is_aligned_with_the_shards_and_round_trips(exported):
    from sqs.data.dataset import flip_sample
    from sqs.model.exported_queries import ExportedQueries, read_config

    data, pre, out, summary = exported
    assert summary["samples"] == 4 and summary["shards"] == 2 and summary["views"] == 2
    assert sorted(p.name for p in (out / "queries").iterdir()) == sorted(p.name for p in (data / "shards").iterdir())
    config = read_config(out)
    assert config["alpha_thresh"] == summary["alpha_thresh"]
    assert config["feature_dims"] == 32 and config["param_dims"] == 14
    model = SQSPretrainer(PRE_NET)
    model.load_state_dict(torch.load(pre / "model.pt", weights_only=True))
    model.eval()
    backbone = torch.load(out / "backbone.pt", weights_only=True)
    assert set(backbone) == {k for k in model.state_dict() if k.startswith(("backbone.", "fpn."))}
    reader = ExportedQueries(out)
    dataset = ShardDataset(data)
    kept = []
    for position, row in enumerate(dataset.rows):
        group = zarr.open_group(str(out / "queries" / row["shard"]), mode="r")
        assert group.attrs["tokens"][row["row"]] == row["token"]
        item = dataset[position]
        for flipped in (False, True):
            sample = item if not flipped else {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v
                                               for k, v in flip_sample({k: v.numpy() if torch.is_tensor(v) else v
                                                                        for k, v in item.items()}).items()}  # fmt: skip
            with torch.no_grad():
                ref = model(sample["images"][None], sample["intrinsics"][None].float(),
                            sample["cam2lidar"][None].float())
            keep = (ref.gaussians.opacities[0] >= config["alpha_thresh"]).nonzero().squeeze(1)
            got = reader.sample(row["shard"], row["row"], flipped, row["token"])
            assert got["index"].tolist() == keep.tolist()
            # The export runs both views in one batch, this one at a time: equal up to float32 rounding; opacities,
            # features and colours are stored as float16 (11 significant bits).
            np.testing.assert_allclose(got["means"], ref.gaussians.means[0, keep].numpy(), atol=1e-4)
            np.testing.assert_allclose(got["opacities"], ref.gaussians.opacities[0, keep].numpy(), rtol=2**-11,
                                       atol=1e-5)  # fmt: skip
            np.testing.assert_allclose(got["feats"], ref.queries[0, keep].numpy(), atol=2e-3, rtol=2e-3)
            np.testing.assert_allclose(got["colors"], ref.gaussians.colors[0, keep].numpy(), atol=1e-3)
            kept.append(len(keep))
    assert 0 < min(kept) and max(kept) < PRE_NET.num_gaussians  # the threshold kept some and dropped some
    batch = reader.batch([reader.sample(r["shard"], r["row"]) for r in dataset.rows[:2]])
    counts = [reader.sample(r["shard"], r["row"])["opacities"].shape[0] for r in dataset.rows[:2]]
    assert batch.feats.shape == (2, max(counts), 32) and batch.mask.sum(1).tolist() == counts
    with pytest.raises(ValueError, match="another dataset"):
        reader.sample(dataset.rows[0]["shard"], dataset.rows[0]["row"], token="not-this-one")


def test_each_mode_takes_what_it_should_from_pre_training(exported):
    from sqs.train.finetune_occupancy import OCCUPANCY
    from sqs.train.finetune_occupancy_config import OccupancyFinetuneConfig

    _, _, out, _ = exported
    pretrained = torch.load(out / "backbone.pt", weights_only=True)
    key = "backbone.layer1.0.conv1.weight"
    for mode, loads, interacts in (("scratch", False, False), ("backbone", True, False), ("queries", False, True),
                                   ("sqs", True, True)):  # fmt: skip
        torch.manual_seed(7)
        cfg = OccupancyFinetuneConfig(mode=mode, model=TINY_NET)
        model, _ = OCCUPANCY.build(cfg, out if mode != "scratch" else None)
        weight = model.net.backbone.state_dict()[key.split(".", 1)[1]]
        assert torch.equal(weight, pretrained[key]) == loads, mode
        assert bool(model.placement) == interacts, mode
    with pytest.raises(ValueError, match="needs an export input"):
        OCCUPANCY.build(OccupancyFinetuneConfig(mode="queries", model=TINY_NET), None)


def test_label_fractions_are_seeded_and_nested():
    from sqs.train.labels import label_subset

    subsets = [set(label_subset(1000, f, seed=3)) for f in (0.1, 0.25, 0.5, 1.0)]
    assert [len(s) for s in subsets] == [100, 250, 500, 1000]
    assert subsets[0] < subsets[1] < subsets[2] < subsets[3]
    assert label_subset(1000, 0.1, seed=3) == label_subset(1000, 0.1, seed=3) != label_subset(1000, 0.1, seed=4)
    assert label_subset(3, 0.1, seed=0) and len(label_subset(3, 0.1, seed=0)) == 1  # never empty


def test_a_short_finetune_lowers_the_loss_and_its_result_evaluates(exported, tmp_path):
    import shutil

    from sqs.infer.evaluate_occupancy import evaluate
    from sqs.train.checkpoint import read_checkpoint
    from sqs.train.finetune_occupancy import OCCUPANCY, read_finetuned
    from sqs.train.finetune_occupancy_config import OccupancyFinetuneConfig
    from sqs.train.loop import train, write_output
    from sqs.train.worker_env import WorkerEnv

    data, _, out, _ = exported
    # Frozen backbone (the FPN, decoder and head train) and no dropout: the loss of the one labelled sample must
    # then fall step after step.
    net = dict(TINY_NET, frozen_stages=4, ffn_drop=0.0, attn_drop=0.0)
    cfg = OccupancyFinetuneConfig(preset="demo", mode="sqs", model=net, interaction={"k": 4, "num_heads": 4},
                         input_size=(H, W), label_fraction=0.3, steps=12, lr=2e-2, warmup_steps=1, flip_prob=0.0,
                         checkpoint_every=12, log_every=1)  # fmt: skip
    keep = lambda metrics, folder: folder and shutil.copytree(folder, tmp_path / "checkpoint")  # noqa: E731
    summary = train(OCCUPANCY, cfg, data, out, tmp_path / "log", WorkerEnv(report=keep))
    losses = [json.loads(line)["loss"] for line in (tmp_path / "log" / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 12 and summary["labelled"] == 1  # one labelled sample, seen at every step
    assert losses[-1] < 0.985 * losses[0] and sum(b < a for a, b in zip(losses, losses[1:])) >= 9, losses
    subset = json.loads((tmp_path / "log" / "labelled_samples.json").read_text())
    assert subset["of"] == 3 and len(subset["tokens"]) == 1

    (tmp_path / "result").mkdir()
    write_output(OCCUPANCY, tmp_path / "result", read_checkpoint(tmp_path / "checkpoint")["model"], cfg, out)
    model, again = read_finetuned(tmp_path / "result")
    assert again == cfg and model.placement == (0, 1)  # the interaction in both decoder layers
    trained = ShardDataset(data).rows
    metric = evaluate(tmp_path / "result", data, out, split="train", device="cpu", max_samples=1)
    result = metric.compute()
    assert metric.gt[0] == 200 * 200 + 40 * 200 + 4 * 4 * 3  # one sample's occupied voxels (noise excluded)
    assert 0 <= result["iou"] <= 100 and len(result["per_class"]) == 16 and trained
    with pytest.raises(ValueError, match="export input"):
        evaluate(tmp_path / "result", data, None, split="val")
