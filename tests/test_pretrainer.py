"""The SQS pre-training network end to end: Gaussian fields, gradients, presets, the loss, and an overfit run."""

import math
from dataclasses import replace

import pytest
import torch

from sqs.data.resize import scale_intrinsics
from sqs.model.gaussians import AnchorLayout, GaussianAnchors, Gaussians, decode_anchor
from sqs.model.pretrainer import SQSPretrainer
from sqs.model.pretrainer_config import PRESETS, ModelConfig
from sqs.model.splat import render
from sqs.train.reconstruction_loss import depth_abs_rel, downsample_depth, psnr, reconstruction_loss, render_views
from sqs.train.reconstruction_loss_config import LossConfig

OPTICAL_TO_LIDAR = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
PC_RANGE = (-8.0, -8.0, -2.0, 8.0, 8.0, 2.0)


def tiny_config(**changes) -> ModelConfig:
    base = replace(PRESETS["demo"], num_gaussians=128, embed_dims=32, ffn_dims=64, pc_range=PC_RANGE,
                   scale_range=(0.1, 1.5), unit_xyz=(1.0, 1.0, 0.5))  # fmt: skip
    return replace(base, **changes)


def two_cameras(height: int, width: int, batch: int = 1):
    """A forward (+x) and a backward (-x) camera at the LiDAR origin, focal 60 px at 64 x 176."""
    f = 60.0 * width / 176
    intrinsics = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]).repeat(batch, 2, 1, 1)
    cam2lidar = torch.eye(4).repeat(batch, 2, 1, 1)
    cam2lidar[:, 0, :3, :3] = OPTICAL_TO_LIDAR
    cam2lidar[:, 1, :3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0])) @ OPTICAL_TO_LIDAR
    return intrinsics, cam2lidar


def synthetic_scene(height: int = 64, width: int = 176):
    """A ground plane (checkerboard) and two walls made of Gaussians, rendered into two cameras.

    Returns images (1, 2, H, W, 3) uint8, LiDAR-like depth (1, 2, H, W) (every other row where the scene is
    opaque, 0 elsewhere), intrinsics and cam2lidar.
    """
    xs, ys = torch.meshgrid(torch.linspace(-7, 7, 15), torch.linspace(-7, 7, 15), indexing="ij")
    ground = torch.stack([xs.flatten(), ys.flatten(), torch.full((225,), -1.5)], -1)
    checker = ((xs.flatten().round() + ys.flatten().round()) % 2 == 0)[:, None]
    ground_rgb = torch.where(checker, torch.tensor([0.8, 0.7, 0.3]), torch.tensor([0.2, 0.3, 0.6]))
    wy, wz = (t.flatten() for t in torch.meshgrid(torch.linspace(-7, 7, 15), torch.linspace(-1.5, 1.5, 4),
                                                  indexing="ij"))  # fmt: skip
    walls = [torch.stack([torch.full_like(wy, x), wy, wz], -1) for x in (7.0, -7.0)]
    wall_rgb = torch.stack([0.5 + 0.4 * torch.sin(wy), 0.5 + 0.4 * torch.cos(0.7 * wy), (wz + 1.5) / 3], -1)
    means = torch.cat([ground, *walls])
    colors = torch.cat([ground_rgb, wall_rgb, wall_rgb.flip(-1)])
    n = means.shape[0]
    intrinsics, cam2lidar = two_cameras(height, width)
    quats = torch.tensor([1.0, 0, 0, 0]).expand(1, n, 4)
    scales, opacities = torch.full((1, n, 3), 0.6), torch.full((1, n), 0.95)
    out = render(means[None], quats, scales, opacities, colors[None], torch.linalg.inv(cam2lidar), intrinsics, width,
                 height)  # fmt: skip
    images = (out.rgb.clamp(0, 1) * 255).round().to(torch.uint8)
    lidar = (out.alpha > 0.5) & (torch.arange(height)[:, None] % 2 == 0)
    depth = torch.where(lidar, out.depth / out.alpha.clamp_min(1e-6), torch.zeros_like(out.depth))
    return images, depth, intrinsics, cam2lidar


@pytest.mark.parametrize("sh_degree", [None, 2])
def test_gaussian_fields_have_their_shapes_and_ranges(sh_degree):
    torch.manual_seed(0)
    cfg = tiny_config(sh_degree=sh_degree, num_layers=3)
    model = SQSPretrainer(cfg).eval()
    images = torch.randint(0, 256, (2, 2, 32, 64, 3), dtype=torch.uint8)
    intrinsics, cam2lidar = two_cameras(32, 64, batch=2)
    out = model(images, intrinsics, cam2lidar)
    b, k = 2, cfg.num_gaussians
    assert len(out.layers) == 3 and out.gaussians is out.layers[-1]
    assert out.anchor.shape == (b, k, cfg.layout.dims) and out.queries.shape == (b, k, cfg.embed_dims)
    lo, hi = torch.tensor(PC_RANGE[:3]), torch.tensor(PC_RANGE[3:])
    for g in out.layers:
        assert g.means.shape == (b, k, 3) and g.quats.shape == (b, k, 4) and g.scales.shape == (b, k, 3)
        assert g.opacities.shape == (b, k)
        assert torch.all(g.means > lo) and torch.all(g.means < hi)
        assert torch.all(g.scales > 0.1) and torch.all(g.scales < 1.5)
        torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(b, k))
        assert torch.all(g.opacities > 0) and torch.all(g.opacities < 1)
        if sh_degree is None:
            assert g.colors.shape == (b, k, 3) and torch.all(g.colors > 0) and torch.all(g.colors < 1)
        else:
            assert g.colors.shape == (b, k, 9, 3) and g.sh_degree == 2
        assert torch.isfinite(g.colors).all()
    rendered = render_views(out.gaussians, intrinsics, cam2lidar, (32, 64), LossConfig(render_size=(8, 16)))
    assert rendered.rgb.shape == (b, 2, 8, 16, 3) and torch.isfinite(rendered.rgb).all()
    # Different images give different Gaussians (the decoder reads the images).
    other = model(torch.randint(0, 256, images.shape, dtype=torch.uint8), intrinsics, cam2lidar)
    assert not torch.allclose(other.gaussians.scales, out.gaussians.scales)


def test_anchors_start_uniform_in_the_range():
    torch.manual_seed(0)
    layout = AnchorLayout(sh_degree=1)
    anchors = GaussianAnchors(4000, 16, layout)
    anchor, features = anchors(batch_size=2)
    assert anchor.shape == (2, 4000, 11 + 12) and torch.equal(features, torch.zeros(2, 4000, 16))
    g = decode_anchor(anchor, layout, PC_RANGE, (0.08, 0.64))
    unit = (g.means[0] - torch.tensor(PC_RANGE[:3])) / (torch.tensor(PC_RANGE[3:]) - torch.tensor(PC_RANGE[:3]))
    assert (unit.mean(0) - 0.5).abs().max() < 0.03 and (unit.std(0) - math.sqrt(1 / 12)).abs().max() < 0.02
    assert torch.equal(g.quats[0], torch.tensor([1.0, 0, 0, 0]).expand(4000, 4))
    torch.testing.assert_close(g.opacities, torch.full((2, 4000), 0.5))
    assert g.colors.shape == (2, 4000, 4, 3)
    assert anchors.anchor.requires_grad and not features.requires_grad


def test_gradients_reach_the_backbone_the_anchors_and_every_layer():
    torch.manual_seed(0)
    cfg = tiny_config(frozen_stages=0, num_layers=2)
    model = SQSPretrainer(cfg).train()
    images, depth, intrinsics, cam2lidar = synthetic_scene(32, 88)
    optimizer = torch.optim.SGD(model.parameters(), lr=1e-2)

    def backward():
        optimizer.zero_grad()
        out = model(images, intrinsics, cam2lidar)
        cfg = LossConfig(render_size=(16, 44))
        loss = reconstruction_loss(out.gaussians, images, depth, intrinsics, cam2lidar, cfg)
        loss.total.backward()
        for name, p in model.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
        return [name for name, p in model.named_parameters() if not p.grad.any()]

    # weights_fc starts at zero (uniform attention, as GaussianFormer), so at the very first step nothing
    # upstream of it, the camera encoders, gets a signal; one step later everything does, except the first
    # layer's learned key-point offsets, a Linear of the queries, which are all zero in the first layer: its
    # weight (not its bias) always gets a zero gradient.
    assert all(".camera_encoder." in n or n.endswith("0.deformable.learnable_fc.weight") for n in backward())
    optimizer.step()
    assert backward() == ["decoder.layers.0.deformable.learnable_fc.weight"]
    for module in (model.backbone.conv1, model.backbone.layer1, model.backbone.layer4, model.fpn, model.anchors,
                   model.decoder.anchor_encoder, model.decoder.layers[1].self_encoding):  # fmt: skip
        assert any(p.grad.any() for p in module.parameters())
    for layer in model.decoder.layers:
        for part in (layer.deformable, layer.ffn, layer.head):
            assert any(p.grad.any() for p in part.parameters())


def test_presets():
    paper, demo = PRESETS["paper"], PRESETS["demo"]
    assert (paper.depth, paper.num_gaussians, paper.embed_dims, paper.num_layers) == (101, 25_600, 128, 2)
    assert paper.fpn_strides == (8, 16, 32, 64) and paper.image_size == (864, 1600)  # GaussianFormer's FPN
    assert paper.backbone_norm == "frozen" and paper.frozen_stages == 1
    assert demo.depth == 18 and 2_000 <= demo.num_gaussians <= 4_000 and demo.image_size == (256, 704)
    model = SQSPretrainer(demo)
    assert model.anchors.anchor.shape == (3_000, 14)
    with pytest.raises(ValueError, match="sh_degree"):
        SQSPretrainer(replace(demo, sh_degree=4))


def test_depth_target_keeps_the_nearest_return():
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(2, 3, 10, 14, generator=g) * 60
    depth[torch.rand(depth.shape, generator=g) < 0.6] = 0
    for h, w in ((5, 7), (4, 6)):
        out = downsample_depth(depth, (h, w), (1.0, 50.0))
        ref = torch.zeros(2, 3, h, w)
        for y in range(10):
            for x in range(14):
                i, j = int((y + 0.5) * h / 10), int((x + 0.5) * w / 14)
                d = depth[..., y, x]
                use = (d >= 1) & (d < 50) & ((ref[..., i, j] == 0) | (d < ref[..., i, j]))
                ref[..., i, j] = torch.where(use, d, ref[..., i, j])
        torch.testing.assert_close(out, ref)


def test_render_uses_the_cameras_like_the_data():
    """A Gaussian 5 m ahead of the forward camera lands where the intrinsics put it, at any render size."""
    intrinsics, cam2lidar = two_cameras(64, 176)
    point = torch.tensor([5.0, 0.9, -0.1])
    f, cx, cy = intrinsics[0, 0, 0, 0], intrinsics[0, 0, 0, 2], intrinsics[0, 0, 1, 2]
    u, v = f * (-0.9 / 5.0) + cx, f * (0.1 / 5.0) + cy  # camera x = -lidar y, camera y = -lidar z
    for h, w in ((64, 176), (32, 88)):
        k = scale_intrinsics(intrinsics, (64, 176), (h, w))
        torch.testing.assert_close(k[0, 0, 0, 2], torch.tensor(w / 2))
        g = Gaussians(point.view(1, 1, 3), torch.tensor([[[1.0, 0, 0, 0]]]), torch.full((1, 1, 3), 0.05),
                      torch.full((1, 1), 0.9), torch.ones(1, 1, 3))  # fmt: skip
        out = render_views(g, intrinsics, cam2lidar, (64, 176), LossConfig(render_size=(h, w), backend="torch"))
        assert out.alpha.shape == (1, 2, h, w) and out.alpha[0, 1].max() == 0  # not seen by the back camera
        row, col = divmod(int(out.alpha[0, 0].argmax()), w)
        assert (row, col) == (int(v * h / 64), int(u * w / 176))  # the pixel containing the projection


def test_loss_objectives_and_metrics():
    torch.manual_seed(0)
    images, depth, intrinsics, cam2lidar = synthetic_scene(32, 88)
    model = SQSPretrainer(tiny_config()).eval()
    with torch.no_grad():
        g = model(images, intrinsics, cam2lidar).gaussians
        terms = {}
        for obj in ("rgb", "depth", "both"):
            cfg = LossConfig(objective=obj, render_size=(16, 44))
            terms[obj] = reconstruction_loss(g, images, depth, intrinsics, cam2lidar, cfg)
    both = terms["both"]
    assert both.rgb > 0 and both.depth > 0
    torch.testing.assert_close(terms["rgb"].total, both.rgb)
    torch.testing.assert_close(terms["depth"].total, 0.05 * both.depth)
    torch.testing.assert_close(both.total, both.rgb + 0.05 * both.depth)
    assert both.target_rgb.shape == (1, 2, 16, 44, 3) and both.target_depth.shape == (1, 2, 16, 44)
    with torch.no_grad():
        sparse = reconstruction_loss(g, images, depth, intrinsics, cam2lidar,
                                     LossConfig(render_size=(16, 44), opacity_weight=0.1))  # fmt: skip
    torch.testing.assert_close(sparse.total, both.total + 0.1 * g.opacities.mean())
    with torch.no_grad():
        covered = reconstruction_loss(g, images, depth, intrinsics, cam2lidar,
                                      LossConfig(render_size=(16, 44), coverage_weight=0.2))  # fmt: skip
    lidar = both.target_depth > 0
    assert 0 < lidar.sum() < lidar.numel()  # the term reads the pixels with a return only
    torch.testing.assert_close(covered.total, both.total + 0.2 * (1 - both.render.alpha[lidar]).mean())
    with torch.no_grad():
        expected = reconstruction_loss(g, images, depth, intrinsics, cam2lidar,
                                       LossConfig(render_size=(16, 44), depth_mode="expected"))  # fmt: skip
    torch.testing.assert_close(expected.render.depth, both.render.depth / both.render.alpha.clamp_min(1e-2))
    torch.testing.assert_close(expected.rgb, both.rgb)
    with pytest.raises(ValueError, match="objective"):
        LossConfig(objective="normals")
    x = torch.rand(2, 8, 8, 3)
    assert psnr(x, x) > 90
    torch.testing.assert_close(psnr(torch.zeros(4, 4), torch.full((4, 4), 0.1)), torch.tensor(20.0))
    target = torch.tensor([0.0, 2.0, 4.0])
    torch.testing.assert_close(depth_abs_rel(torch.tensor([9.0, 1.0, 5.0]), target), torch.tensor(0.375))


def test_overfits_one_sample():
    """On one synthetic two-camera sample the loss falls and the PSNR rises by at least 5 dB in 40 CPU steps.

    The backbone is frozen (frozen_stages=4) to keep this fast; gradients into it are checked above.
    """
    torch.manual_seed(0)
    images, depth, intrinsics, cam2lidar = synthetic_scene(64, 176)
    model = SQSPretrainer(tiny_config(frozen_stages=4, attn_drop=0.0, ffn_drop=0.0)).train()
    cfg = LossConfig(render_size=(32, 88))
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    history = []
    for _ in range(40):
        out = model(images, intrinsics, cam2lidar)
        loss = reconstruction_loss(out.gaussians, images, depth, intrinsics, cam2lidar, cfg)
        optimizer.zero_grad()
        loss.total.backward()
        optimizer.step()
        history.append((loss.total.item(), psnr(loss.render.rgb, loss.target_rgb).item()))
    (loss0, psnr0), (loss1, psnr1) = history[0], history[-1]
    assert loss1 < 0.5 * loss0, history
    assert psnr1 > psnr0 + 5.0, history
