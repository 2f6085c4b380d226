"""Resizing multi-camera images, with their intrinsics, to the size a network or a render target takes.

    images, intrinsics = network_inputs(images, intrinsics, (128, 352))   # what every model here reads

Shared by pre-training, the fine-tuning heads, the export and the evaluations (a sample is resized the same way
wherever a network sees it), and by the reconstruction loss's targets.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor


def resize_images(images: Tensor, size: Sequence[int]) -> Tensor:
    """(B, N, H, W, 3) uint8 (0..255) or float ([0, 1]) -> (B, N, h, w, 3) float32 in [0, 1]."""
    b, n, h_in, w_in = images.shape[:4]
    x = images.flatten(0, 1).permute(0, 3, 1, 2).float()
    if images.dtype == torch.uint8:
        x = x / 255.0
    if (h_in, w_in) != tuple(size):
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)
    return x.permute(0, 2, 3, 1).unflatten(0, (b, n))


def scale_intrinsics(intrinsics: Tensor, from_hw: Sequence[int], to_hw: Sequence[int]) -> Tensor:
    """(..., 3, 3) pixels of a from_hw image -> the same cameras in pixels of a to_hw image (K[0] *= w'/w,
    K[1] *= h'/h)."""
    scale = intrinsics.new_tensor([to_hw[1] / from_hw[1], to_hw[0] / from_hw[0], 1.0])
    return intrinsics * scale[:, None]


def network_inputs(images: Tensor, intrinsics: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """(B,N,H,W,3) uint8 images and their (B,N,3,3) intrinsics at `size` (H', W'): as stored when the sizes
    match, else antialiased bilinear resizes in [0, 1] with the intrinsics scaled to them."""
    hw = tuple(images.shape[2:4])
    if hw == tuple(size):
        return images, intrinsics
    return resize_images(images, size), scale_intrinsics(intrinsics, hw, size)
