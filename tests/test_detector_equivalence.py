"""The detector's fast formulations equal the ones they replaced, in values and gradients (float64).

Each reference below restates the earlier implementation (git a0deeb6, sqs/model/sparsebev.py) so that a change
of the fast path that alters the maths fails here.
"""

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from sqs.model.deformable import lidar_to_image, project
from sqs.model.sparsebev import ScaleAdaptiveSelfAttention, sample_one_view

H, W = 64, 176


def ring_cameras(b: int, n: int, f: float = 60.0):
    """n pinhole cameras at the origin looking outwards every 360/n degrees: (intrinsics, cam2lidar), float64."""
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]], dtype=torch.float64).expand(b, n, 3, 3).clone()
    cam2lidar = torch.eye(4, dtype=torch.float64).repeat(b, n, 1, 1)
    for i in range(n):
        a = 2 * math.pi * i / n + 0.1 * torch.arange(b, dtype=torch.float64)
        cam2lidar[:, i, 0, 0], cam2lidar[:, i, 0, 2] = a.sin(), a.cos()
        cam2lidar[:, i, 1, 0], cam2lidar[:, i, 1, 2] = -a.cos(), a.sin()
        cam2lidar[:, i, 2, 1], cam2lidar[:, i, 1, 1], cam2lidar[:, i, 2, 2] = -1.0, 0.0, 0.0
    return K, cam2lidar


def grid_sample_one_view(feature_maps, strides, points, lidar2img, image_hw, level_weights, num_groups):
    """The earlier sample_one_view: the view as the depth axis of one 5-D grid_sample per level."""
    b, q, g, p, _ = points.shape
    n = lidar2img.shape[1]
    uv, valid = project(points.reshape(b, q, g * p, 3), lidar2img, image_hw)
    view = valid.to(torch.uint8).argmax(dim=1)
    seen = valid.any(dim=1)
    uv = uv.gather(1, view[:, None, :, :, None].expand(b, 1, q, g * p, 2))[:, 0]
    z = (2 * view.to(uv.dtype) + 1) / n - 1
    weights = level_weights * seen.reshape(b, q, g, p, 1).to(level_weights.dtype)
    out = 0
    for level, (fmap, stride) in enumerate(zip(feature_maps, strides)):
        c, h, w = fmap.shape[2:]
        grid = torch.stack([uv[..., 0] * (2.0 / (stride * w)) - 1, uv[..., 1] * (2.0 / (stride * h)) - 1, z], -1)
        grid = grid.reshape(b, q, g, p, 3).permute(0, 2, 1, 3, 4).reshape(b * g, q, p, 1, 3)
        volume = fmap.reshape(b, n, g, c // g, h, w).permute(0, 2, 3, 1, 4, 5).reshape(b * g, c // g, n, h, w)
        sampled = F.grid_sample(volume, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        out = out + sampled.reshape(b, g, c // g, q, p).permute(0, 3, 1, 4, 2) * weights[..., level, None]
    return out


def test_sampling_equals_the_grid_sample_formulation_in_values_and_gradients():
    torch.manual_seed(0)
    b, n, q, g, p, c, strides = 2, 6, 7, 4, 5, 16, (4, 8, 16)
    K, cam2lidar = ring_cameras(b, n)
    lidar2img = lidar_to_image(K, cam2lidar)
    # Points around the ring at ranges and heights that put some near image borders, some outside every camera.
    angle = torch.rand(b, q, g, p) * 2 * math.pi
    radius = torch.rand(b, q, g, p) * 30 + 1
    height = torch.randn(b, q, g, p) * 6
    points = torch.stack([radius * angle.cos(), radius * angle.sin(), height], -1).double().requires_grad_()
    fmaps = [torch.randn(b, n, c, H // s, W // s, dtype=torch.float64, requires_grad=True) for s in strides]
    level_weights = torch.rand(b, q, g, p, len(strides), dtype=torch.float64).softmax(-1).requires_grad_()
    inputs = [points, level_weights, *fmaps]

    uv, valid = project(points.detach().reshape(b, q, g * p, 3), lidar2img, (H, W))
    assert 0 < valid.any(1).float().mean() < 1  # both seen and unseen points
    assert (valid.sum(1) > 1).any()  # and points two cameras see
    got = sample_one_view(fmaps, strides, points, lidar2img, (H, W), level_weights, g)
    want = grid_sample_one_view(fmaps, strides, points, lidar2img, (H, W), level_weights, g)
    assert got.shape == want.shape == (b, q, g, p, c // g)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    upstream = torch.randn_like(want)
    grads_got = torch.autograd.grad((got * upstream).sum(), inputs)
    grads_want = torch.autograd.grad((want * upstream).sum(), inputs)
    for name, a, e in zip(["points", "level_weights", *[f"level {s}" for s in strides]], grads_got, grads_want):
        assert e.abs().sum() > 0, name
        torch.testing.assert_close(a, e, rtol=1e-9, atol=1e-9, msg=name)


def multihead_sasa(sasa: ScaleAdaptiveSelfAttention, queries, centers_xy, blocked=None):
    """The earlier ScaleAdaptiveSelfAttention.forward: nn.MultiheadAttention with a masked_fill-ed float mask."""
    dist = torch.cdist(centers_xy.float(), centers_xy.float()).to(queries.dtype).detach()
    tau = sasa.gen_tau(queries).transpose(1, 2)
    bias = -dist[:, None] * tau[..., None]
    if blocked is not None:
        bias = bias.masked_fill(blocked, float("-inf"))
    out, _ = sasa.attention(queries, queries, queries, attn_mask=bias.flatten(0, 1), need_weights=False)
    return queries + out


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-10), (torch.float32, 2e-5)])
def test_self_attention_equals_multihead_attention_with_the_same_dropout(dtype, tol):
    """Training mode, dropout on: the same seed gives the same draw, so values and gradients agree (float64:
    to rounding; float32, the training dtype: the draw is the same there too)."""
    torch.manual_seed(0)
    b, q, d = 2, 30, 32
    sasa = ScaleAdaptiveSelfAttention(d, num_heads=4, dropout=0.3).to(dtype).train()
    nn.init.normal_(sasa.gen_tau.weight, std=0.1)  # τ depends on the query (its start is a constant)
    x = torch.randn(b, q, d, dtype=dtype, requires_grad=True)
    centers = (torch.rand(b, q, 2, dtype=dtype) * 20).requires_grad_()
    blocked = torch.zeros(q, q, dtype=torch.bool)
    blocked[10:, :10] = True  # as the denoising mask: matching queries 10.. never see 0..9, groups see themselves
    blocked[:5, 5:10] = blocked[5:10, :5] = True
    for mask in (None, blocked):
        params = [x, *sasa.parameters()]
        torch.manual_seed(1)
        got = sasa(x, centers, mask)
        grads_got = torch.autograd.grad(got.square().sum(), params)
        torch.manual_seed(1)
        want = multihead_sasa(sasa, x, centers, mask)
        grads_want = torch.autograd.grad(want.square().sum(), params)
        torch.testing.assert_close(got, want, rtol=tol, atol=tol)
        for i, (a, e) in enumerate(zip(grads_got, grads_want)):
            torch.testing.assert_close(a, e, rtol=tol, atol=tol, msg=f"gradient {i}")
        assert torch.autograd.grad(got.sum(), centers, allow_unused=True)[0] is None  # distances carry no gradient
    torch.manual_seed(2)
    other = sasa(x, centers, blocked)
    assert (other - got).abs().max() > 1e-3  # another draw differs: the comparison above saw the dropout
