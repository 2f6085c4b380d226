"""The reconstruction loss of SQS pre-training (paper Eq. 6), its targets, and two metrics.

    L = ω₁ · L1(rendered RGB, image) + ω₂ · L1(rendered depth, LiDAR depth at pixels with a return)

ω₁ = 1.0 and ω₂ = 0.05 (paper; the SQS fork's PhotometricLoss and DepthLoss). An optional ω₃ · mean opacity
(LossConfig.opacity_weight, 0 in the paper's recipe) makes the Gaussians no camera needs transparent, and an
optional ω₄ · mean (1 - alpha) over the pixels with a LiDAR return (LossConfig.coverage_weight, 0 in the paper's)
makes them opaque where a surface is seen. `objective` picks the terms
("rgb", "depth" or "both", the paper's Table 3); both terms are always computed for logging.

The last layer's Gaussians are rendered into every camera at `render_size` with the renderer
`sqs.model.splat.render` (viewmats = inverse(cam2lidar), black background, near/far 0.1/64 m as in the fork's
GaussianReconHead). Targets at render size:
- RGB: the input image resized with bilinear, antialiased interpolation, in [0, 1] (the fork resizes with
  OpenCV's bilinear without antialiasing: a departure that avoids aliasing at 4x downsampling);
- depth: LiDAR depths outside `depth_range` are dropped (the fork keeps [1, 50) m), then each render pixel keeps
  the nearest (minimum) non-zero depth of the input pixels whose centres it covers; 0 = no return. The fork
  projects the points straight to the render grid and keeps the nearest, which this reproduces from the shard's
  depth map;
- intrinsics: scaled by the size ratio (K[0] *= w / W, K[1] *= h / H), exact under the pixel-centre convention
  (pixel (i, j) covers [j, j+1) x [i, i+1)).
The rendered depth is Σ z α T (not divided by alpha), compared as is, as in the fork; `depth_mode = "expected"`
divides it by the pixel's alpha, so that a depth error moves the Gaussians rather than their opacities.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from sqs.data.resize import resize_images, scale_intrinsics
from sqs.model.gaussians import Gaussians
from sqs.model.splat import RenderOutput, render
from sqs.train.reconstruction_loss_config import LossConfig

ALPHA_FLOOR = 1e-2  # the expected depth of a pixel nothing covers stays finite (and near 0)



@dataclass
class LossOutput:
    """total: the weighted loss of the chosen objective; rgb, depth: the two L1 terms (unweighted);
    render: what was rendered ((B, N, h, w, 3) rgb, (B, N, h, w) depth and alpha); target_rgb (B, N, h, w, 3)
    and target_depth (B, N, h, w) (0 = no return)."""

    total: Tensor
    rgb: Tensor
    depth: Tensor
    render: RenderOutput
    target_rgb: Tensor
    target_depth: Tensor


def downsample_depth(depth: Tensor, size: Sequence[int], depth_range: Sequence[float] = (0.0, float("inf"))) -> Tensor:
    """Sparse depth maps (..., H, W) metres, 0 = none -> (..., h, w): the nearest valid depth per output pixel.

    Input pixel (y, x) belongs to output pixel (floor((y + 0.5) h / H), floor((x + 0.5) w / W)), the one
    containing its centre; depths outside [depth_range[0], depth_range[1]) are ignored. Works for any sizes.
    """
    h_in, w_in = depth.shape[-2:]
    h, w = size
    lo, hi = depth_range
    rows = ((torch.arange(h_in, device=depth.device) + 0.5) * h / h_in).long().clamp_max(h - 1)
    cols = ((torch.arange(w_in, device=depth.device) + 0.5) * w / w_in).long().clamp_max(w - 1)
    target = (rows[:, None] * w + cols[None, :]).flatten()  # output pixel of each input pixel
    flat = depth.flatten(-2)
    usable = (flat > 0) & (flat >= lo) & (flat < hi)
    values = torch.where(usable, flat, torch.full_like(flat, float("inf")))
    out = torch.full((*flat.shape[:-1], h * w), float("inf"), dtype=depth.dtype, device=depth.device)
    out.scatter_reduce_(-1, target.expand_as(values), values, reduce="amin")
    out = torch.where(torch.isinf(out), torch.zeros_like(out), out)
    return out.unflatten(-1, (h, w))


def render_views(gaussians: Gaussians, intrinsics: Tensor, cam2lidar: Tensor, image_hw: Sequence[int],
                 cfg: LossConfig) -> RenderOutput:  # fmt: skip
    """Render (B, K) Gaussians into the (B, N) cameras at cfg.render_size.

    intrinsics (B, N, 3, 3) in pixels of the image_hw input images; cam2lidar (B, N, 4, 4).
    Returns rgb (B, N, h, w, 3), depth (B, N, h, w) = Σ z α T (cfg.depth_mode "accumulated") or
    Σ z α T / max(α, ALPHA_FLOOR) ("expected"), alpha (B, N, h, w).
    """
    dtype = torch.promote_types(gaussians.means.dtype, torch.float32)  # poses stay float32 under autocast
    h, w = cfg.render_size
    ks = scale_intrinsics(intrinsics.to(dtype), image_hw, (h, w))
    viewmats = torch.linalg.inv(cam2lidar.to(dtype))
    g = gaussians
    out = render(g.means, g.quats, g.scales, g.opacities, g.colors, viewmats, ks, w, h, near=cfg.near, far=cfg.far,
                 backend=cfg.backend)  # fmt: skip
    if cfg.depth_mode == "expected":
        out = dataclasses.replace(out, depth=out.depth / out.alpha.clamp_min(ALPHA_FLOOR))
    return out


def reconstruction_loss(gaussians: Gaussians, images: Tensor, depth: Tensor, intrinsics: Tensor, cam2lidar: Tensor,
                        cfg: LossConfig) -> LossOutput:  # fmt: skip
    """The pre-training loss for one batch.

    gaussians: (B, K) Gaussians (the model's last layer); images (B, N, H, W, 3) uint8 RGB; depth (B, N, H, W)
    metres, 0 = no return; intrinsics (B, N, 3, 3) pixels of H x W; cam2lidar (B, N, 4, 4).
    """
    image_hw = tuple(images.shape[2:4])
    rendered = render_views(gaussians, intrinsics, cam2lidar, image_hw, cfg)
    target_rgb = resize_images(images, cfg.render_size).to(rendered.rgb.dtype)
    target_depth = downsample_depth(depth.to(rendered.depth.dtype), cfg.render_size, cfg.depth_range)
    rgb = (rendered.rgb - target_rgb).abs().mean()
    depth_term = masked_l1(rendered.depth, target_depth)
    total = rendered.rgb.new_zeros(())
    if cfg.objective in ("rgb", "both"):
        total = total + cfg.rgb_weight * rgb
    if cfg.objective in ("depth", "both"):
        total = total + cfg.depth_weight * depth_term
    if cfg.opacity_weight > 0:
        total = total + cfg.opacity_weight * gaussians.opacities.mean()
    if cfg.coverage_weight > 0:
        total = total + cfg.coverage_weight * masked_mean(1 - rendered.alpha, target_depth > 0)
    return LossOutput(total=total, rgb=rgb, depth=depth_term, render=rendered, target_rgb=target_rgb,
                      target_depth=target_depth)  # fmt: skip


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of `values` where `mask` holds; 0 (still differentiable) where it holds nowhere."""
    if not bool(mask.any()):
        return (values * 0).sum()
    return values[mask].mean()


def masked_l1(pred: Tensor, target: Tensor) -> Tensor:
    """Mean |pred - target| over pixels with target > 0; 0 (still differentiable) when there are none."""
    return masked_mean((pred - target).abs(), target > 0)


def psnr(pred: Tensor, target: Tensor) -> Tensor:
    """Peak signal-to-noise ratio in dB of images in [0, 1] (pred is clamped to [0, 1] first): -10 log10(MSE)
    over all elements."""
    mse = (pred.detach().clamp(0, 1) - target).square().mean()
    return -10.0 * torch.log10(mse.clamp_min(1e-10))


def depth_abs_rel(pred: Tensor, target: Tensor) -> Tensor:
    """Mean |pred - target| / target over pixels with target > 0 (NaN when there are none). pred is the rendered
    depth as trained (Σ z α T)."""
    mask = target > 0
    return ((pred.detach()[mask] - target[mask]).abs() / target[mask]).mean()
