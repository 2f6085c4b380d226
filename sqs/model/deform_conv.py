"""Modulated deformable convolution (DCNv2) with mmcv's semantics, in plain torch.

    conv = ModulatedDeformConv2dPack(256, 256, 3, stride=1, padding=1, deform_groups=1)
    y = conv(x)                     # x (B, C_in, H, W) -> y (B, C_out, H_out, W_out)

`ModulatedDeformConv2dPack` is mmcv's module of that name (`mmcv/ops/modulated_deform_conv.py`), the `DCNv2`
that mmdet's ResNet builds for `dcn=dict(type="DCNv2", ...)`: a 3x3 convolution `weight` (no bias in a ResNet)
plus `conv_offset`, an ordinary convolution of the same kernel, stride, padding and dilation that predicts, per
output pixel, 3 * deform_groups * k^2 channels. Those are split into three equal chunks (o1, o2, m): the
offsets are cat(o1, o2) and the mask is sigmoid(m). The state-dict keys are therefore `weight`, `bias` (only
with bias=True), `conv_offset.weight` and `conv_offset.bias`, as in the FCOS3D checkpoint
(`backbone.layer3.0.conv2.conv_offset.weight`).

Channel order (mmcv's `modulated_deformable_im2col` kernel, and torchvision's `deform_conv2d`, which agree):
the offset tensor has 2 * deform_groups * k^2 channels; channel 2 * (g * k^2 + i) is the row (y) offset and
2 * (g * k^2 + i) + 1 the column (x) offset of kernel point i (row-major over (kh, kw)) in deform group g. The
mask has deform_groups * k^2 channels, channel g * k^2 + i. Because offsets = cat(o1, o2), kernel point i's
(dy, dx) are conv_offset channels (2i, 2i + 1) of the first two thirds, not one chunk of dy and one of dx.

Sampling: output pixel (h, w), kernel point (i, j) reads the input at
    y = h * stride - padding + i * dilation + dy,   x = w * stride - padding + j * dilation + dx
by bilinear interpolation over the four neighbouring pixels, a neighbour outside the map counting as 0 (so a
point at y <= -1 or y >= H reads 0), times the mask. That is `grid_sample(align_corners=False,
padding_mode="zeros")` at the normalised coordinate (2x + 1) / W - 1, which is how it is computed here.

Two paths, one result (tests/test_deform_conv.py holds them equal):
- fused: torchvision's `deform_conv2d` kernel (the `cuda` extra), taken on CUDA where it runs. The import alone
  proves nothing (a CPU-only torchvision imports beside a CUDA torch and fails at the first CUDA call), so
  `fused_op(device)` runs the op once on a small input on that device, compares it with the plain convolution it
  must equal there, and caches the verdict per device; a failure is logged once, with the reason, and the torch
  path is used.
- torch: the deformable im2col (`sample_columns`, grid_sample) and a matrix product, as an autograd Function
  that saves only x, offset and mask (and the weight) and recomputes the columns in backward. Autograd
  through grid_sample would keep two im2col-sized tensors per block (the columns and the masked columns:
  C x 9 x Ho x Wo each, about 0.56 GiB in ResNet stage 3 at 6 x 864 x 1600); recomputing costs one im2col
  more per backward. It works inside torch.utils.checkpoint; `recompute=False` is plain autograd through the
  same sampling (the reference the Function is tested against, and what a double backward needs).

Precision. The sampling positions (regular grid + offsets) and the bilinear sampling run in float32 whatever
the autocast state (float64 stays float64): a bfloat16 normalised coordinate of a 1600-px-wide map steps by
several pixels, float16's by about 0.4 px. The matrix product follows autocast (half precision under it).
"""

from __future__ import annotations

import functools
import logging
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.modules.utils import _pair

from sqs.model.precision import autocast_off

log = logging.getLogger("sqs.model.deform_conv")


def probe_fused(op, device: torch.device) -> str | None:
    """Run `op` (torchvision.ops.deform_conv2d's signature) once on `device`: zero offsets and a unit mask on a
    1 x 2 x 5 x 5 input must give the plain 3 x 3 convolution. Returns None when it does, else why not (a line)."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(1, 2, 5, 5, generator=gen).to(device)
    weight = torch.randn(3, 2, 3, 3, generator=gen).to(device)
    offset, mask = torch.zeros(1, 18, 5, 5, device=device), torch.ones(1, 9, 5, 5, device=device)
    try:
        with autocast_off(device):
            got = op(x, offset, weight, None, stride=(1, 1), padding=(1, 1), dilation=(1, 1), mask=mask)
            want = F.conv2d(x, weight, padding=1)
            if got.shape != want.shape or not torch.allclose(got, want, rtol=1e-3, atol=1e-3):
                return f"it ran on {device} but does not equal the plain convolution (max |diff| " \
                       f"{(got - want).abs().max().item() if got.shape == want.shape else 'shape'})"
    except Exception as exc:  # noqa: BLE001 - a torchvision built without this device's kernels raises anything
        return f"it fails on {device}: {type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}"
    return None


@functools.cache
def _fused_op_on(device: str):
    try:
        from torchvision.ops import deform_conv2d
    except Exception as exc:  # noqa: BLE001 - a broken torchvision install must not break the model
        log.info("deform conv: torchvision's deform_conv2d does not import (%s: %s); using the torch path",
                 type(exc).__name__, exc)  # fmt: skip
        return None
    problem = probe_fused(deform_conv2d, torch.device(device))
    if problem is not None:
        log.warning("deform conv: torchvision's deform_conv2d is not used: %s; using the torch path (slower, "
                    "one im2col recomputed per backward)", problem)  # fmt: skip
        return None
    return deform_conv2d


def fused_op(device: torch.device | str = "cuda"):
    """torchvision.ops.deform_conv2d where it imports and runs correctly on `device`, else None; probed once per
    device and process (module docstring). Without CUDA, None for a CUDA device (nothing to probe)."""
    device = torch.device(device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return None
        device = torch.device("cuda", torch.cuda.current_device() if device.index is None else device.index)
    return _fused_op_on(str(device))


def _output_size(size: int, kernel: int, stride: int, padding: int, dilation: int) -> int:
    return (size + 2 * padding - dilation * (kernel - 1) - 1) // stride + 1


def sample_columns(x: Tensor, offset: Tensor, mask: Tensor, kernel_size: tuple[int, int], stride: tuple[int, int],
                   padding: tuple[int, int], dilation: tuple[int, int], deform_groups: int) -> Tensor:  # fmt: skip
    """The deformable im2col: (B, C, H, W) input -> (B, C, K, Ho, Wo) masked samples, K = kh * kw.

    offset: (B, 2 * deform_groups * K, Ho, Wo), pixels, (dy, dx) interleaved per kernel point (module docstring).
    mask: (B, deform_groups * K, Ho, Wo), the modulation (already through the sigmoid).
    """
    b, c, h, w = x.shape
    kh, kw = kernel_size
    k = kh * kw
    ho, wo = offset.shape[-2:]
    g = deform_groups
    if c % g:
        raise ValueError(f"deform conv: {c} input channels do not divide into {g} deform groups")
    if offset.shape[1] != 2 * g * k or mask.shape[1] != g * k:
        raise ValueError(f"deform conv: expected {2 * g * k} offset and {g * k} mask channels, got "
                         f"{offset.shape[1]} and {mask.shape[1]}")  # fmt: skip
    # Positions and sampling in float32 at least, whatever the autocast state (module docstring, Precision).
    dtype = torch.promote_types(torch.promote_types(x.dtype, offset.dtype), torch.float32)
    device = x.device
    with autocast_off(device):
        # The regular grid's sampling positions (K, Ho, Wo), in input pixels.
        ki = torch.arange(kh, device=device, dtype=dtype).repeat_interleave(kw) * dilation[0]
        kj = torch.arange(kw, device=device, dtype=dtype).repeat(kh) * dilation[1]
        rows = torch.arange(ho, device=device, dtype=dtype) * stride[0] - padding[0]
        cols_x = torch.arange(wo, device=device, dtype=dtype) * stride[1] - padding[1]
        base_y = ki[:, None, None] + rows[None, :, None]
        base_x = kj[:, None, None] + cols_x[None, None, :]
        offset = offset.to(dtype).view(b, g, k, 2, ho, wo)
        y = base_y + offset[:, :, :, 0]  # (B, G, K, Ho, Wo)
        x_pos = base_x + offset[:, :, :, 1]
        grid = torch.stack(((2 * x_pos + 1) / w - 1, (2 * y + 1) / h - 1), dim=-1)  # grid_sample wants (x, y)
        grid = grid.view(b * g, k * ho, wo, 2)
        feats = x.to(dtype).reshape(b * g, c // g, h, w)
        cols = F.grid_sample(feats, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        cols = cols.view(b, g, c // g, k, ho, wo) * mask.to(dtype).view(b, g, 1, k, ho, wo)
    return cols.view(b, c, k, ho, wo)


def _deform_conv_autograd(x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, bias: Tensor | None, stride,
                          padding, dilation, groups: int, deform_groups: int) -> Tensor:  # fmt: skip
    """The torch path's arithmetic, differentiable by plain autograd (saves the columns)."""
    c_out, c_per_group, kh, kw = weight.shape
    b = x.shape[0]
    ho, wo = offset.shape[-2:]
    cols = sample_columns(x, offset, mask, (kh, kw), stride, padding, dilation, deform_groups)
    cols = cols.view(b, groups, c_per_group * kh * kw, ho * wo)
    if not torch.is_autocast_enabled(x.device.type):
        cols = cols.to(weight.dtype)  # float32 columns of a float64 or half model: the weight's precision
    out = torch.matmul(weight.view(groups, c_out // groups, c_per_group * kh * kw), cols)  # (B, groups, ., L)
    out = out.view(b, c_out, ho, wo)
    return out if bias is None else out + bias.view(1, -1, 1, 1).to(out.dtype)


class DeformConv2dRecompute(torch.autograd.Function):
    """The torch path with the columns recomputed in backward: saves x, offset, mask and the weight only.

    The autocast state of the forward is restored for the recomputation, so both passes compute the same
    products. First-order only (a double backward needs `recompute=False`)."""

    @staticmethod
    def forward(ctx, x, offset, mask, weight, bias, stride, padding, dilation, groups, deform_groups):
        device_type = x.device.type
        ctx.autocast = (torch.is_autocast_enabled(device_type), torch.get_autocast_dtype(device_type))
        ctx.args = (stride, padding, dilation, groups, deform_groups)
        ctx.has_bias = bias is not None
        ctx.save_for_backward(x, offset, mask, weight, bias)
        return _deform_conv_autograd(x, offset, mask, weight, bias, *ctx.args)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        x, offset, mask, weight, bias = ctx.saved_tensors
        leaves = [t.detach().requires_grad_(need) if t is not None else None
                  for t, need in zip((x, offset, mask, weight, bias), ctx.needs_input_grad[:5])]  # fmt: skip
        enabled, dtype = ctx.autocast
        with torch.enable_grad(), torch.autocast(x.device.type, dtype=dtype, enabled=enabled):
            out = _deform_conv_autograd(*leaves, *ctx.args)
        wanted = [t for t in leaves if t is not None and t.requires_grad]
        grads = iter(torch.autograd.grad(out, wanted, grad_out, allow_unused=True)) if wanted else iter(())
        result = [next(grads) if t is not None and t.requires_grad else None for t in leaves]
        return (*result, None, None, None, None, None)


def modulated_deform_conv2d(x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, bias: Tensor | None = None,
                            stride=1, padding=0, dilation=1, groups: int = 1, deform_groups: int = 1,
                            use_fused: bool = True, recompute: bool = True) -> Tensor:  # fmt: skip
    """DCNv2: y[b, o, h, w] = bias[o] + sum_{c, i} weight[o, c, i] * mask[b, g(c) i, h, w] * x[b, c](p_hw + p_i + d).

    x (B, C_in, H, W); offset (B, 2 * deform_groups * K, Ho, Wo); mask (B, deform_groups * K, Ho, Wo);
    weight (C_out, C_in / groups, kh, kw); bias (C_out,) or None -> (B, C_out, Ho, Wo). Offsets in input pixels.
    `use_fused` takes torchvision's fused kernel on CUDA where it runs (`fused_op`); the torch path recomputes
    its columns in backward unless `recompute` is False (module docstring).
    """
    stride, padding, dilation = _pair(stride), _pair(padding), _pair(dilation)
    c_out, c_per_group, kh, kw = weight.shape
    b, c_in, h, w = x.shape
    if c_in != c_per_group * groups or c_out % groups:
        raise ValueError(f"deform conv: weight {tuple(weight.shape)} does not fit {c_in} input channels in "
                         f"{groups} groups")  # fmt: skip
    ho = _output_size(h, kh, stride[0], padding[0], dilation[0])
    wo = _output_size(w, kw, stride[1], padding[1], dilation[1])
    if tuple(offset.shape[-2:]) != (ho, wo) or tuple(mask.shape[-2:]) != (ho, wo):
        raise ValueError(f"deform conv: offset {tuple(offset.shape)} / mask {tuple(mask.shape)} must be "
                         f"(B, *, {ho}, {wo}) for input {tuple(x.shape)}")  # fmt: skip
    if c_in % deform_groups:
        raise ValueError(f"deform conv: {c_in} input channels do not divide into {deform_groups} deform groups")
    fused = fused_op(x.device) if use_fused and x.is_cuda else None
    if fused is not None:
        return fused(x, offset, weight, bias, stride=stride, padding=padding, dilation=dilation, mask=mask)
    args = (stride, padding, dilation, groups, deform_groups)
    if recompute and torch.is_grad_enabled() and any(t.requires_grad for t in (x, offset, mask, weight)):
        return DeformConv2dRecompute.apply(x, offset, mask, weight, bias, *args)
    return _deform_conv_autograd(x, offset, mask, weight, bias, *args)


class ModulatedDeformConv2dPack(nn.Module):
    """mmcv's DCNv2 module: a k x k convolution whose sampling points and their weights come from `conv_offset`.

    Args as nn.Conv2d's, plus deform_groups. Parameters: weight (C_out, C_in / groups, k, k), bias (C_out,) or
    none, conv_offset (Conv2d C_in -> 3 * deform_groups * k^2, same kernel/stride/padding/dilation, with bias).
    conv_offset starts at zero, so a fresh module is the plain convolution times sigmoid(0) = 0.5, as mmcv's
    `init_weights` leaves it; a checkpoint overwrites both.

    forward(x (B, C_in, H, W)) -> (B, C_out, Ho, Wo).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size=3, stride=1, padding=0, dilation=1,
                 groups: int = 1, deform_groups: int = 1, bias: bool = False):  # fmt: skip
        super().__init__()
        self.kernel_size, self.stride = _pair(kernel_size), _pair(stride)
        self.padding, self.dilation = _pair(padding), _pair(dilation)
        self.groups, self.deform_groups = groups, deform_groups
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, *self.kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        k = self.kernel_size[0] * self.kernel_size[1]
        self.conv_offset = nn.Conv2d(in_channels, 3 * deform_groups * k, self.kernel_size, self.stride,
                                     self.padding, self.dilation, bias=True)  # fmt: skip
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def offsets_and_mask(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 2 G K, Ho, Wo) offsets in pixels and (B, G K, Ho, Wo) mask in (0, 1), in mmcv's order."""
        o1, o2, m = torch.chunk(self.conv_offset(x), 3, dim=1)
        return torch.cat((o1, o2), dim=1), torch.sigmoid(m)

    def forward(self, x: Tensor) -> Tensor:
        offset, mask = self.offsets_and_mask(x)
        return modulated_deform_conv2d(x, offset, mask, self.weight, self.bias, self.stride, self.padding,
                                       self.dilation, self.groups, self.deform_groups)  # fmt: skip

    def extra_repr(self) -> str:
        c_out, c_in = self.weight.shape[:2]
        return (f"{c_in * self.groups}, {c_out}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, dilation={self.dilation}, groups={self.groups}, "
                f"deform_groups={self.deform_groups}, bias={self.bias is not None}")
