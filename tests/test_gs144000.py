"""GaussianFormer-144000 as upstream builds it (config/nuscenes_gs144000.py, docs/reference-model.md §2.13): no
opacity, no empty Gaussian (18 class scores, the empty class among them), identity-activated scores, the sparse
conv without its output projection, the loss on every decoder layer; and the `paper_gs144000` preset set so."""

from dataclasses import replace

import pytest
import torch

from sqs.data.surroundocc import GRID
from sqs.model.decoder import SelfEncoding
from sqs.model.gaussian_to_voxel import GaussianToVoxel, splat_semantics
from sqs.model.gaussians import AnchorLayout, Gaussians, decode_anchor
from sqs.model.occupancy_model import OCCUPANCY_PRESETS, OccupancyConfig, OccupancyModel
from sqs.train.finetune_occupancy import OCCUPANCY
from sqs.train.finetune_occupancy_config import PRESETS, OccupancyFinetuneConfig
from sqs.train.occupancy_loss import (GAUSSIANFORMER_CLASS_WEIGHTS, class_weights, lovasz_softmax, occupancy_loss,
                                      occupancy_loss_over_layers)  # fmt: skip
from sqs.train.occupancy_loss_config import OccupancyLossConfig

torch.set_num_threads(1)

H, W = 32, 88
PC_RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
# gs144000's network choices, on a tiny demo-sized network (few Gaussians, ResNet-18, D = 32, 2 layers).
GS144000_NET = dict(has_opacity=False, semantics_activation="identity", self_encoding_proj=False)
TINY_NET = dict(depth=18, num_gaussians=60, embed_dims=32, ffn_dims=64, num_layers=2, scale_range=(0.08, 1.0))


def tiny_gs144000(**net) -> OccupancyConfig:
    return OccupancyConfig(net=replace(OCCUPANCY_PRESETS["demo"].net, **TINY_NET, **GS144000_NET, **net),
                           empty_gaussian=False)  # fmt: skip


def two_cameras():
    """Two cameras looking along +x and -x from 1.5 m up, (1, 2, 3, 3) intrinsics and (1, 2, 4, 4) cam2lidar."""
    optical_to_lidar = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    f = 60.0 * W / 176
    intrinsics = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]).repeat(1, 2, 1, 1)
    cam2lidar = torch.eye(4).repeat(1, 2, 1, 1)
    cam2lidar[:, 0, :3, :3] = optical_to_lidar
    cam2lidar[:, 1, :3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0])) @ optical_to_lidar
    cam2lidar[:, :, 2, 3] = 1.5
    return intrinsics, cam2lidar


# -- the layout ---------------------------------------------------------------------------------------------------


def test_the_gs144000_layout_has_no_opacity_and_18_class_scores():
    layout = tiny_gs144000().gaussian_net.layout
    assert list(layout.parts()) == ["xyz", "scale", "quat", "semantics"]
    assert layout.num_semantics == 18 and layout.semantics == slice(10, 28) and layout.dims == 28  # upstream's 10 + 18
    model = OccupancyModel(tiny_gs144000())
    assert model.net.anchors.anchor.shape == (60, 28)
    assert "opacity" not in model.net.decoder.anchor_encoder.part_fcs
    assert model.net.decoder.layers[0].head.layers[-1].out_features == 28
    # gs25600's layouts are as they were: opacity at 10, then the colour or the 16 scores.
    assert AnchorLayout().dims == 14 and AnchorLayout(3).dims == 59
    assert AnchorLayout(num_semantics=16, has_color=False).semantics == slice(11, 27)
    assert list(OccupancyConfig(net=replace(OCCUPANCY_PRESETS["demo"].net, **TINY_NET)).gaussian_net.layout.parts()) \
        == ["xyz", "scale", "quat", "opacity", "semantics"]


def test_gaussians_without_opacity_decode_to_opacity_one_and_splat_as_such():
    layout = AnchorLayout(num_semantics=18, has_color=False, has_opacity=False, semantics_activation="identity")
    torch.manual_seed(0)
    anchor = torch.randn(1, 5, layout.dims)
    g = decode_anchor(anchor, layout, PC_RANGE, (0.08, 0.32))
    assert torch.equal(g.opacities, torch.ones(1, 5)) and not g.opacities.requires_grad
    # The splatting with those ones is the splatting with opacity 1 written out.
    grid, pc_min = (6, 6, 4), (-1.5, -1.5, -1.0)
    means = torch.rand(5, 3) * 3 - 1.5
    head = GaussianToVoxel(pc_min, 0.5, grid, empty_gaussian=False)
    out = head(Gaussians(means[None], g.quats, g.scales, g.opacities, None, g.semantics))
    ref = splat_semantics(means, g.scales[0], g.quats[0], torch.ones(5), g.semantics[0], pc_min, 0.5, grid)
    torch.testing.assert_close(out.reshape(-1, 18), ref)


# -- the semantics, the head ------------------------------------------------------------------------------------


def test_identity_semantics_come_out_as_they_were_set():
    layout = AnchorLayout(num_semantics=18, has_color=False, has_opacity=False, semantics_activation="identity")
    anchor = torch.zeros(1, 2, layout.dims)
    anchor[..., layout.quat] = torch.tensor([1.0, 0, 0, 0])
    raw = torch.linspace(-3.0, 4.5, 36).reshape(1, 2, 18)
    anchor[..., layout.semantics] = raw
    assert torch.equal(decode_anchor(anchor, layout, PC_RANGE, (0.08, 0.32)).semantics, raw)  # negatives kept
    softplus = decode_anchor(anchor, replace(layout, semantics_activation="softplus"), PC_RANGE, (0.08, 0.32))
    torch.testing.assert_close(softplus.semantics, torch.nn.functional.softplus(raw))
    with pytest.raises(ValueError, match="semantics_activation"):
        AnchorLayout(num_semantics=18, semantics_activation="softmax")


def test_without_the_empty_gaussian_the_head_is_the_plain_splat_of_the_scores_and_has_no_parameters():
    torch.manual_seed(1)
    grid, pc_min = (8, 8, 4), (-2.0, -2.0, -1.0)
    head = GaussianToVoxel(pc_min, 0.5, grid, empty_gaussian=False)
    assert list(head.parameters()) == [] and list(head.buffers()) == []
    means = torch.rand(4, 3) * torch.tensor([4.0, 4.0, 2.0]) + torch.tensor(pc_min)
    scales, quats = 0.1 + 0.4 * torch.rand(4, 3), torch.nn.functional.normalize(torch.randn(4, 4), dim=-1)
    semantics = torch.randn(4, 18)  # identity scores: any sign
    logits = head(Gaussians(means[None], quats[None], scales[None], torch.ones(1, 4), None, semantics[None]))
    assert logits.shape == (1, *grid, 18)
    torch.testing.assert_close(logits.reshape(-1, 18),
                               splat_semantics(means, scales, quats, torch.ones(4), semantics, pc_min, 0.5, grid))


# -- the self-encoding --------------------------------------------------------------------------------------------


def test_the_gs144000_self_encoding_has_no_output_projection():
    model = OccupancyModel(tiny_gs144000())
    names = [n for n, _ in model.named_parameters() if ".self_encoding." in n]
    assert names == ["net.decoder.layers.1.self_encoding.conv.weight"]
    with_proj = OccupancyModel(OccupancyConfig(net=replace(OCCUPANCY_PRESETS["demo"].net, **TINY_NET)))
    assert "net.decoder.layers.1.self_encoding.output_proj.weight" in dict(with_proj.named_parameters())
    # Without it the self-encoding is the sparse conv itself.
    torch.manual_seed(2)
    plain = SelfEncoding(8, PC_RANGE, output_proj=False)
    queries, means = torch.randn(1, 6, 8), torch.rand(1, 6, 3) * 10 - 5
    from sqs.model.sparse_conv import voxelize

    coords, shape = voxelize(means, PC_RANGE, 0.5)
    torch.testing.assert_close(plain(queries, means), plain.conv(queries[0], coords, shape)[None])


# -- the loss on every layer --------------------------------------------------------------------------------------


def layer_loss_by_hand(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """GaussianFormer's OccupancyLoss of one layer in its own labels (0 noise, 1-16 classes, 17 empty) and channel
    order: noise voxels masked, CE with 18 L1-normalised manual weights x 10, Lovász over non-empty voxels."""
    ours = logits.reshape(-1, 18)
    gf_logits = torch.cat([ours[:, 17:], ours[:, 1:17], ours[:, :1]], 1)  # our 17 is its noise 0, our 0 its 17
    lab = labels.reshape(-1).long()
    gf_labels = torch.where(lab == 0, 17, torch.where(lab == 255, 0, lab))
    keep = gf_labels != 0
    w = torch.tensor(GAUSSIANFORMER_CLASS_WEIGHTS, dtype=logits.dtype)
    ce = torch.nn.functional.cross_entropy(gf_logits[keep], gf_labels[keep], weight=18 * w / w.sum())
    return 10 * ce + lovasz_softmax(gf_logits[keep].softmax(-1), gf_labels[keep], ignore=(17,))


def test_the_all_layer_loss_is_the_mean_of_gaussianformers_per_layer_losses():
    torch.manual_seed(3)
    labels = torch.randint(0, 17, (1, 4, 5, 3), dtype=torch.uint8)
    labels[0, 0, :2] = 255
    layers = [(torch.randn(1, 4, 5, 3, 18, dtype=torch.float64) * 3).requires_grad_() for _ in range(3)]
    terms = occupancy_loss_over_layers(layers, labels, OccupancyLossConfig(all_layers=True))
    by_hand = [layer_loss_by_hand(x, labels) for x in layers]
    # rtol 1e-7: the class weights are float32 (class_weights), the rest float64.
    torch.testing.assert_close(terms["loss"], sum(by_hand) / 3, atol=0, rtol=1e-7)
    torch.testing.assert_close(terms["loss_last"], by_hand[-1].detach(), atol=0, rtol=1e-7)
    assert terms["loss"].item() == pytest.approx(10 * terms["ce"].item() + terms["lovasz"].item())
    grads = torch.autograd.grad(terms["loss"], layers)
    ref = torch.autograd.grad(sum(by_hand) / 3, layers)
    for a, b in zip(grads, ref):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-7)
    # One layer: the last-layer loss itself.
    one = occupancy_loss_over_layers(layers[-1:], labels)
    torch.testing.assert_close(one["loss"], occupancy_loss(layers[-1], labels)["loss"])


def test_the_18_channel_class_weights_add_the_noise_weight_after_the_17():
    w = torch.tensor(GAUSSIANFORMER_CLASS_WEIGHTS, dtype=torch.float64)
    w = 18 * w / w.sum()
    assert torch.equal(class_weights(18)[:17], class_weights())
    assert class_weights(18)[17].item() == pytest.approx(w[0].item())
    with pytest.raises(ValueError, match="expected 17 channels"):
        class_weights(16)


# -- the model and the preset -------------------------------------------------------------------------------------


def test_a_tiny_gs144000_model_learns_a_fixed_batch_with_every_layer_supervised():
    torch.manual_seed(4)
    cfg = tiny_gs144000(frozen_stages=4, ffn_drop=0.0, attn_drop=0.0)
    model = OccupancyModel(cfg).train()
    images = torch.randint(0, 255, (1, 2, H, W, 3), dtype=torch.uint8)
    intrinsics, cam2lidar = two_cameras()
    labels = torch.zeros(1, *GRID, dtype=torch.uint8)
    labels[0, 90:110, 90:110, 3:5] = 11
    labels[0, 95:105, 95:100, 5:7] = 4
    out = model(images, intrinsics, cam2lidar, all_layers=True)
    assert len(out.layer_logits) == 2 and out.logits is out.layer_logits[-1]
    assert out.logits.shape == (1, *GRID, 18) and out.gaussians.semantics.shape == (1, 60, 18)
    assert torch.equal(out.gaussians.opacities, torch.ones(1, 60))
    terms = occupancy_loss_over_layers(out.layer_logits, labels)
    terms["loss"].backward()
    params = dict(model.named_parameters())
    assert "head.empty_scalar" not in params
    for name in ("net.anchors.anchor", "net.decoder.layers.0.head.out_scale",
                 "net.decoder.layers.1.self_encoding.conv.weight", "net.fpn"):
        p = next(q for n, q in params.items() if n.startswith(name))  # the FPN's names are its business: any
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    losses = []
    for _ in range(4):
        optimizer.zero_grad(set_to_none=True)
        out = model(images, intrinsics, cam2lidar, all_layers=True)
        loss = occupancy_loss_over_layers(out.layer_logits, labels)["loss"]
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert all(b < a for a, b in zip(losses, losses[1:])), losses  # frozen backbone, no dropout: falls each step


def test_the_paper_gs144000_preset_is_gaussianformer_144000_and_the_others_are_unchanged():
    cfg = OccupancyFinetuneConfig(preset="paper_gs144000", mode="scratch", backbone_weights="random")
    model_cfg = OCCUPANCY.model_config(cfg, None)
    net = model_cfg.gaussian_net
    assert (net.num_gaussians, net.scale_range, net.unit_xyz, net.num_layers) == (144_000, (0.08, 0.32),
                                                                                  (2.0, 2.0, 0.5), 4)  # fmt: skip
    assert not net.has_opacity and net.semantics_activation == "identity" and not net.self_encoding_proj
    assert net.num_semantics == 18 and not model_cfg.empty_gaussian and cfg.loss.all_layers
    for name in ("paper", "demo"):
        other = PRESETS[name]
        assert other.empty_gaussian and not other.loss.all_layers
        assert other.model.has_opacity and other.model.semantics_activation == "softplus"
        assert other.model.self_encoding_proj and other.model.num_semantics == 16
    # The layout follows the empty Gaussian: 16 scores with it, 18 without.
    with pytest.raises(ValueError, match="fixed by the occupancy layout"):
        OccupancyFinetuneConfig(preset="demo", empty_gaussian=False)
    OccupancyFinetuneConfig(preset="demo", empty_gaussian=False, model={"num_semantics": 18})
