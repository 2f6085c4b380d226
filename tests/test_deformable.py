"""Deformable aggregation against a slow per-point loop, and its geometric pieces."""

import math

import torch

from sqs.model.deformable import DeformableAggregation, key_points, lidar_to_image, project, quat_to_rotmat
from sqs.model.gaussians import Gaussians

OPTICAL_TO_LIDAR = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)


def _rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """v rotated by unit quaternion q (w, x, y, z) as q (0, v) q*, a formula independent of quat_to_rotmat."""
    w, r = q[0], q[1:]
    t = 2 * torch.linalg.cross(r, v)
    return v + w * t + torch.linalg.cross(r, t)


def _bilinear(fmap: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """Sample (C, H, W) at continuous index coords (x, y) (pixel centres at integers); zeros outside."""
    _, h, w = fmap.shape
    x0, y0 = math.floor(x), math.floor(y)
    out = fmap.new_zeros(fmap.shape[0])
    for xi, yi in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
        if 0 <= xi < w and 0 <= yi < h:
            out = out + (1 - abs(x - xi)) * (1 - abs(y - yi)) * fmap[:, yi, xi]
    return out


def _cameras(batch: int):
    """Two cameras per sample: forward (+x) and left (+y), 40 x 64 pixels, slightly different intrinsics."""
    intrinsics = torch.tensor([[30.0, 0, 32], [0, 30, 20], [0, 0, 1]], dtype=torch.float64).repeat(batch, 2, 1, 1)
    intrinsics[:, 1, 0, 0] = 36.0
    yaw = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)  # +90 deg about z
    cam2lidar = torch.eye(4, dtype=torch.float64).repeat(batch, 2, 1, 1)
    cam2lidar[:, 0, :3, :3] = OPTICAL_TO_LIDAR
    cam2lidar[:, 1, :3, :3] = yaw @ OPTICAL_TO_LIDAR
    cam2lidar[:, :, :3, 3] = torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)
    return intrinsics, cam2lidar


def _reference(module, queries, anchor_embed, gaussians, fmaps, intrinsics, cam2lidar, image_hw):
    """The aggregation written as loops over samples, Gaussians, groups, points, cameras and levels."""
    b_size, k_size, d = queries.shape
    n_size, l_size, g_size, p_size = cam2lidar.shape[1], len(fmaps), module.num_groups, module.num_points
    height, width = image_hw
    cg = d // g_size
    out = torch.zeros_like(queries)
    for b in range(b_size):
        l2i = [intrinsics[b, n] @ torch.linalg.inv(cam2lidar[b, n])[:3] for n in range(n_size)]
        cam_embed = [module.camera_encoder(m.reshape(12)) for m in l2i]
        for k in range(k_size):
            q, mean = gaussians.quats[b, k], gaussians.means[b, k]
            learned = torch.sigmoid(module.learnable_fc(queries[b, k])).reshape(-1, 3) - 0.5
            offsets = torch.cat([module.fixed_points.to(queries.dtype), learned])
            points = [mean + _rotate(q, o * gaussians.scales[b, k]) for o in offsets]
            feature = queries[b, k] + anchor_embed[b, k]
            logits = [module.weights_fc(feature + cam_embed[n]).reshape(l_size, p_size, g_size) for n in range(n_size)]
            for g in range(g_size):
                entries = []  # (logit, sampled group features)
                for p in range(p_size):
                    for n in range(n_size):
                        x = l2i[n] @ torch.cat([points[p], points[p].new_ones(1)])
                        if x[2] <= 1e-5:
                            continue
                        u, v = (x[0] / x[2]).item(), (x[1] / x[2]).item()
                        if not (0 < u < width and 0 < v < height):
                            continue
                        for lvl, fmap in enumerate(fmaps):
                            s = module.strides[lvl]
                            feat = _bilinear(fmap[b, n], u / s - 0.5, v / s - 0.5)[g * cg : (g + 1) * cg]
                            entries.append((logits[n][lvl, p, g], feat))
                if entries:
                    weights = torch.softmax(torch.stack([e[0] for e in entries]), 0)
                    out[b, k, g * cg : (g + 1) * cg] = sum(w * e[1] for w, e in zip(weights, entries))
    return torch.cat([module.output_proj(out), queries], dim=-1)


def test_matches_a_per_point_loop():
    torch.manual_seed(0)
    b, k, d, image_hw = 2, 7, 8, (40, 64)
    module = DeformableAggregation(d, strides=(4, 8), num_groups=2, num_learnable_points=2).double().eval()
    with torch.no_grad():  # non-trivial attention and learned offsets
        module.weights_fc.weight.normal_(0, 0.5)
        module.weights_fc.bias.normal_(0, 0.5)
        module.learnable_fc.weight.normal_(0, 1.0)
    means = torch.randn(b, k, 3, dtype=torch.float64) * 2
    means[..., 0] += 4.0  # mostly in front of the forward camera, partly in the left one
    means[:, 0] = torch.tensor([-20.0, -20.0, 1.0], dtype=torch.float64)  # seen by no camera: all-miss groups
    gaussians = Gaussians(
        means=means, quats=torch.nn.functional.normalize(torch.randn(b, k, 4, dtype=torch.float64), dim=-1),
        scales=torch.rand(b, k, 3, dtype=torch.float64) + 0.5, opacities=torch.rand(b, k, dtype=torch.float64),
        colors=torch.rand(b, k, 3, dtype=torch.float64),
    )  # fmt: skip
    queries = torch.randn(b, k, d, dtype=torch.float64)
    anchor_embed = torch.randn(b, k, d, dtype=torch.float64)
    fmaps = [torch.randn(b, 2, d, 10, 16, dtype=torch.float64), torch.randn(b, 2, d, 5, 8, dtype=torch.float64)]
    intrinsics, cam2lidar = _cameras(b)

    out = module(queries, anchor_embed, gaussians, fmaps, intrinsics, cam2lidar, image_hw)
    ref = _reference(module, queries, anchor_embed, gaussians, fmaps, intrinsics, cam2lidar, image_hw)
    assert out.shape == (b, k, 2 * d)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    assert torch.equal(out[:, 0, :d], module.output_proj(torch.zeros(b, d, dtype=torch.float64)))  # all missed


def test_rotation_and_key_points():
    q = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # +90 deg about z
    rot = quat_to_rotmat(q)
    torch.testing.assert_close(rot, torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), atol=1e-6, rtol=0)
    means, scales = torch.tensor([[[1.0, 2.0, 3.0]]]), torch.tensor([[[2.0, 1.0, 0.5]]])
    offsets = torch.tensor([[[[0.5, 0.0, 0.0], [0.0, 0.0, -1.0]]]])
    pts = key_points(means, q.expand(1, 1, 4), scales, offsets)
    # the local x axis (scaled by 2) turns into +y; the local z axis is unchanged
    torch.testing.assert_close(pts, torch.tensor([[[[1.0, 3.0, 3.0], [1.0, 2.0, 2.5]]]]), atol=1e-6, rtol=0)


def test_projection_masks_behind_and_outside():
    intrinsics, cam2lidar = _cameras(1)
    l2i = lidar_to_image(intrinsics, cam2lidar)
    # camera 0 sits at (0.3, -0.2, 1.0) looking along +x
    points = torch.tensor([[[[5.3, -0.2, 1.0], [-5.0, 0.0, 1.0], [5.3, -30.0, 1.0], [5.3, -1.2, 0.5]]]],
                          dtype=torch.float64)  # fmt: skip
    uv, valid = project(points, l2i, (40, 64))
    assert valid[0, 0, 0].tolist() == [True, False, False, True]
    torch.testing.assert_close(uv[0, 0, 0, 0], torch.tensor([32.0, 20.0], dtype=torch.float64))  # principal point
    torch.testing.assert_close(uv[0, 0, 0, 3], torch.tensor([32.0 + 30 / 5, 20.0 + 15 / 5], dtype=torch.float64))


def test_sampling_uses_pixel_centres():
    """A map holding each pixel's column index, sampled at a projected pixel centre, returns that index."""
    module = DeformableAggregation(4, strides=(4,), num_groups=1, fixed_points=((0.0, 0.0, 0.0),),
                                   num_learnable_points=0).double().eval()  # fmt: skip
    intrinsics, cam2lidar = _cameras(1)
    fmap = torch.arange(16, dtype=torch.float64).expand(1, 2, 4, 10, 16).clone()
    # a point that projects to u = 4 * 5 + 2 (the centre of level pixel 5), v = 20, in camera 0 only
    point = torch.tensor([0.3 + 5.0, -0.2 - (22 - 32) / 30 * 5.0, 1.0], dtype=torch.float64)
    g = Gaussians(point.view(1, 1, 3), torch.tensor([[[1.0, 0, 0, 0]]], dtype=torch.float64),
                  torch.ones(1, 1, 3, dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64),
                  torch.ones(1, 1, 3, dtype=torch.float64))  # fmt: skip
    queries = torch.zeros(1, 1, 4, dtype=torch.float64)
    out = module(queries, queries, g, [fmap], intrinsics, cam2lidar, (40, 64))
    sampled = torch.linalg.solve(module.output_proj.weight, out[0, 0, :4] - module.output_proj.bias)
    torch.testing.assert_close(sampled, torch.full((4,), 5.0, dtype=torch.float64))


def _dense_attention(module, queries, anchor_embed, lidar2img, valid):
    """The dense formulation: (B, K, P, N, L, G) logits, invalid and dropped entries -inf, softmax over P N L."""
    b, k = queries.shape[:2]
    n, num_levels = lidar2img.shape[1], len(module.strides)
    cam_embed = module.camera_encoder(lidar2img.flatten(-2))
    logits = module.weights_fc((queries + anchor_embed)[:, :, None] + cam_embed[:, None])
    logits = logits.reshape(b, k, n, num_levels, module.num_points, module.num_groups).permute(0, 1, 4, 2, 3, 5)
    keep = valid.permute(0, 2, 3, 1)[..., None, None].expand_as(logits)
    if module.training and module.attn_drop > 0:
        keep = keep & (torch.rand_like(logits) > module.attn_drop)
    missing = ~keep.flatten(2, 4).any(dim=2)
    logits = logits.masked_fill(~keep, float("-inf")).masked_fill(missing[:, :, None, None, None], 0.0)
    weights = logits.flatten(2, 4).softmax(dim=2).reshape(logits.shape)
    return weights * (~missing)[:, :, None, None, None].to(weights.dtype)


def test_attention_over_the_valid_entries_equals_the_dense_softmax_with_the_same_dropout():
    """The entry weights are the dense (B, K, P, N, L, G) softmax's at the valid entries (the same dropout draws,
    the same values and gradients); they sum to 1 per Gaussian and group unless every entry was dropped."""
    from sqs.model.deformable import Entries

    torch.manual_seed(0)
    module = DeformableAggregation(8, strides=(4, 8), num_groups=2, attn_drop=0.5).double().train()
    with torch.no_grad():
        module.weights_fc.weight.normal_(0, 0.5)
    valid = torch.rand(1, 2, 6, module.num_points) > 0.7  # (B, N, K, P)
    valid[0, :, 5] = False  # a Gaussian no camera sees
    intrinsics, cam2lidar = _cameras(1)
    l2i = lidar_to_image(intrinsics, cam2lidar)
    queries = torch.randn(1, 6, 8, dtype=torch.float64, requires_grad=True)
    anchor = torch.randn(1, 6, 8, dtype=torch.float64)
    torch.manual_seed(5)
    got = module.attention_weights(queries, anchor, l2i, valid)
    torch.manual_seed(5)
    dense = _dense_attention(module, queries, anchor, l2i, valid)
    e = Entries.of(valid)
    want = dense[e.b, e.k, e.p, e.n]
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(dense.sum(), want.sum())  # the dense weights outside the entries are all zero
    sums = torch.zeros(6, 2, dtype=torch.float64).index_add_(0, e.k, got.sum(1))
    assert ((sums - 1).abs() < 1e-9).sum() >= 6 and (sums[5] == 0).all() and (got == 0).any()  # dropout dropped
    upstream = torch.randn_like(got)
    (g_got,) = torch.autograd.grad(got, queries, upstream)
    (g_want,) = torch.autograd.grad(want, queries, upstream)
    torch.testing.assert_close(g_got, g_want, rtol=1e-10, atol=1e-12)


def _grid_sample_aggregate(fmaps, strides, uv, weights):
    """The dense formulation: every level sampled at every (camera, Gaussian, point) with F.grid_sample."""
    b, k, p, n, _, g = weights.shape
    out = 0
    for level, (fmap, stride) in enumerate(zip(fmaps, strides)):
        c, h, w = fmap.shape[2:]
        grid = torch.stack([uv[..., 0] * (2.0 / (stride * w)) - 1, uv[..., 1] * (2.0 / (stride * h)) - 1], -1)
        sampled = torch.nn.functional.grid_sample(fmap.flatten(0, 1), grid.reshape(b * n, k, p, 2),
                                                  align_corners=False)  # fmt: skip
        sampled = sampled.reshape(b, n, g, c // g, k, p)
        out = out + torch.einsum("bngckp,bkpng->bkgc", sampled, weights[:, :, :, :, level])
    return out.flatten(2)


def test_sparse_sampling_equals_grid_sample_in_values_and_gradients():
    """`aggregate` samples only the valid entries through an embedding bag; with the weights zero elsewhere it
    equals grid_sample over every entry, in value and in the gradients of the maps, uv and the valid weights.
    Points reach past every edge (zeros padding) and sit exactly on pixel centres."""
    from sqs.model.deformable import aggregate

    torch.manual_seed(3)
    b, n, c, k, p, g, strides = 2, 3, 8, 13, 4, 2, (4, 8)
    fmaps = [torch.randn(b, n, c, 40 // s, 64 // s, dtype=torch.float64, requires_grad=True) for s in strides]
    uv = torch.rand(b, n, k, p, 2, dtype=torch.float64) * torch.tensor([72.0, 48.0], dtype=torch.float64) - 4
    uv[0, 0, 0, 0] = torch.tensor([6.0, 10.0], dtype=torch.float64)  # a level-0 pixel centre: (1, 2)
    uv.requires_grad_()
    valid = torch.rand(b, n, k, p) > 0.4
    weights = torch.rand(b, k, p, n, len(strides), g, dtype=torch.float64) * valid.permute(0, 2, 3, 1)[..., None, None]
    weights.requires_grad_()
    want = _grid_sample_aggregate(fmaps, strides, uv, weights)
    got = aggregate(fmaps, strides, uv, weights, valid=valid)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert want.abs().sum() > 1
    upstream = torch.randn_like(want)
    for grad_got, grad_want, name in zip(torch.autograd.grad(got, [*fmaps, uv, weights], upstream),
                                         torch.autograd.grad(want, [*fmaps, uv, weights], upstream),
                                         ("level 0", "level 1", "uv", "weights")):  # fmt: skip
        if name == "uv":  # invalid entries weigh 0, so neither formulation moves them
            grad_got, grad_want = grad_got.permute(0, 1, 2, 3, 4)[valid], grad_want[valid]
        if name == "weights":  # skipped entries get no gradient (the masked softmax gives them none)
            keep = valid.permute(0, 2, 3, 1)
            grad_got, grad_want = grad_got[keep], grad_want[keep]
        torch.testing.assert_close(grad_got, grad_want, rtol=1e-10, atol=1e-12, msg=name)
